"""Set-up for entry points: compilation cache, matmul precision, warnings (process-level), and the XLA
compile options of the training and evaluation programs."""

from __future__ import annotations

import logging
import os
import sys
import warnings


def setup(matmul_precision: str = "default") -> None:
    import jax

    cache = os.environ.get("GRALB_JAX_CACHE", os.path.join(os.getcwd(), ".jax_cache"))
    if cache and cache != "0":
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    if matmul_precision != "default":
        jax.config.update("jax_default_matmul_precision", matmul_precision)
    quiet()


# XLA's command-buffer command types: kernels and library calls, plus loops and conditionals as CUDA graph
# conditional nodes (benchmarks.latency's `command_buffer_with_loops`). A per-executable option replaces
# the whole list; XLA_FLAGS' "+WHILE" form is not parsed there.
LOOP_COMMAND_BUFFER = "FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"


def compiler_options(cfg) -> dict:
    """XLA compile options of the training and evaluation programs for `cfg` (jax.jit's compiler_options).
    `cuda_graph_loops` puts while loops and conditionals inside the CUDA graph; CPU ignores GPU options."""
    return {"xla_gpu_enable_command_buffer": LOOP_COMMAND_BUFFER} if cfg.cuda_graph_loops else {}


def quiet() -> None:
    # MuJoCo warns on every brax asset compile; MJX logs its optional warp import.
    warnings.filterwarnings("ignore", message=".*settotalmass.*")
    warnings.filterwarnings("ignore", category=UserWarning, module="brax")
    logging.getLogger("absl").setLevel(logging.ERROR)
    for name in ("mujoco", "mujoco.mjx", "jax._src.xla_bridge"):
        logging.getLogger(name).setLevel(logging.ERROR)


def run_cli(main_fn) -> None:
    """Run main_fn(); user errors become one line on stderr and exit status 2."""
    from gralb_jax.errors import GralbError

    try:
        main_fn()
    except GralbError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print("interrupted; the last completed iteration's checkpoint is kept", file=sys.stderr)
        sys.exit(130)
