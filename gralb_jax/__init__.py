"""gralb_jax: GrBAL and ReBAL (Nagabandi et al., 2019) in JAX on MJX."""
