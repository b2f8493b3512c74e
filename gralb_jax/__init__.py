"""gralb_jax: GrBAL and ReBAL (Nagabandi et al., 2019) in JAX on MJX."""

import os as _os

# XLA's CPU fusion emitters (jax 0.10) make MJX kinematics of deep kinematic chains exponentially
# slow: the 7-DoF arm stepped at 4 steps/s under vmap on this CPU, 8.5k with them off (an 8-link
# chain's kinematics: 0.92 s -> 1.4 ms). The flag only concerns the CPU backend and must be set
# before jax starts one, hence here. Set XLA_FLAGS yourself (any value naming the flag) to override.
if "xla_cpu_use_fusion_emitters" not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = (_os.environ.get("XLA_FLAGS", "") + " --xla_cpu_use_fusion_emitters=false").strip()
