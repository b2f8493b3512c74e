"""gralb_jax: GrBAL and ReBAL (Nagabandi et al., 2019) in JAX on MJX."""

import os as _os

# XLA's CPU fusion emitters (jax 0.10) make MJX kinematics of deep kinematic chains exponentially
# slow: the 7-DoF arm stepped at 4 steps/s under vmap on this CPU, 8.5k with them off (an 8-link
# chain's kinematics: 0.92 s -> 1.4 ms). The flag only concerns the CPU backend and must be set
# before jax starts one, hence here. Set XLA_FLAGS yourself (any value naming the flag) to override.
# XLA aborts on flags it does not know, and XLA:CPU is retiring its legacy emitter paths, so the
# flag is only added for the jaxlib line it was measured on (0.10).


def _jaxlib_version() -> str:
    from importlib import metadata

    try:
        return metadata.version("jaxlib")
    except metadata.PackageNotFoundError:
        return ""


if "xla_cpu_use_fusion_emitters" not in _os.environ.get("XLA_FLAGS", "") and _jaxlib_version().startswith("0.10."):
    _os.environ["XLA_FLAGS"] = (_os.environ.get("XLA_FLAGS", "") + " --xla_cpu_use_fusion_emitters=false").strip()

# Opt-in: GRALB_JAX_CPU_DEVICES=N (or auto: one per core) splits the CPU into N host devices, so
# the data-parallel mesh (gralb_jax.sharding) spreads collection over the cores; one CPU device
# ran MJX collection on one core of two here (benchmarks/NOTES.md, weak scaling on the CPU).
_cpu_devices = _os.environ.get("GRALB_JAX_CPU_DEVICES", "").strip()
if _cpu_devices and "xla_force_host_platform_device_count" not in _os.environ.get("XLA_FLAGS", ""):
    if _cpu_devices == "auto":
        _n = _os.cpu_count() or 1
    elif _cpu_devices.isdigit() and int(_cpu_devices) >= 1:
        _n = int(_cpu_devices)
    else:
        raise ValueError(f"GRALB_JAX_CPU_DEVICES={_cpu_devices!r}: give a device count >= 1 or 'auto'")
    _os.environ["XLA_FLAGS"] = (_os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={_n}").strip()
