"""gralb_jax: GrBAL and ReBAL (Nagabandi et al., 2019) in JAX on MJX.

Importing the package changes nothing in the process. Entry points call `gralb_jax.runtime.setup()`
(XLA flags, compilation cache, logging); a script of your own that runs MJX on the CPU should call
`runtime.configure_xla()` before its first JAX computation (docs/definitions.md, "Physics settings").
"""
