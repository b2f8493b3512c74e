import os

# Compilation is half the suite's time on a 2-core CPU and the tiny programs run for milliseconds, so
# the tests (and the processes they start, which inherit this) compile at XLA's lowest backend
# optimisation level: it took MJX step compiles from 31.5 to 19.8 s (ant) and 14.2 to 6.1 s
# (half-cheetah) here. Set XLA_FLAGS naming the flag to test at another level.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()
# One compilation cache for this process and the CLI processes the tests start.
os.environ.setdefault("GRALB_JAX_CACHE", os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".jax_cache"))

# XLA's own thread count (one per core) rather than gralb_jax's one: with one thread the suite took 1178 s
# instead of about 900 here. The hang `runtime.configure_xla` avoids needs every pool thread inside a
# LAPACK kernel split over a large batch at once; the suite's tiny programs have run this way for many
# sessions without one.
os.environ.setdefault("PJRT_NPROC", str(os.cpu_count() or 1))

from gralb_jax import runtime  # noqa: E402

runtime.configure_xla()  # the XLA CPU flags, before jax starts a backend; inherited by the CLI processes

import jax  # noqa: E402
import pytest  # noqa: E402

# Tests share a persistent compilation cache so reruns skip XLA compilation.
jax.config.update("jax_compilation_cache_dir", os.environ["GRALB_JAX_CACHE"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

runtime.quiet()


@pytest.fixture(scope="session")
def hc():
    from gralb_jax import envs

    return envs.make("hc_disabled")


@pytest.fixture(scope="session")
def ant():
    from gralb_jax import envs

    return envs.make("ant_crippled")


# The files by their work, most first (CPU seconds of the test and the processes it starts, in a full run from a
# cold cache on the 2-core CPU: envs 330, distributed 310, grid 250, model_free 230, train 230, workers 160,
# faults 140, shifts 110, seeds 100, bench 85, brax_adapter 85, sharding 80, then 40 or less): xdist hands each
# worker the next file as it finishes one, so the last files to start are short and the workers finish together
# (`make test` keeps this order: --no-loadscope-reorder).
HEAVY_FIRST = ("test_envs.py", "test_distributed.py", "test_grid.py", "test_model_free.py", "test_train.py",
               "test_workers.py", "test_faults.py", "test_shifts.py", "test_seeds.py", "test_bench.py",
               "test_brax_adapter.py", "test_sharding.py", "test_online.py", "test_adaptation_options.py",
               "test_gpu_plan.py", "test_instruments.py", "test_planners.py", "test_robot.py",
               "test_meta_model_defaults.py", "test_architecture.py", "test_update_rules.py", "test_render.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    items[:] = sorted(items, key=lambda item: rank.get(item.path.name, len(HEAVY_FIRST)))


# GRALB_JAX_COMPILE_LOG=FILE: one JSON line per XLA compilation, trace and persistent-cache lookup in the test
# processes and the processes they start (`runtime.log_compiles`), labelled with the test, to find the programs
# the suite compiles most.
if os.environ.get("GRALB_JAX_COMPILE_LOG"):
    runtime.log_compiles(os.environ["GRALB_JAX_COMPILE_LOG"])

    @pytest.hookimpl(tryfirst=True)
    def pytest_runtest_setup(item):
        os.environ["GRALB_JAX_COMPILE_LABEL"] = item.nodeid  # inherited by the processes the test starts
