import os

import jax  # noqa: E402
import pytest

import gralb_jax  # noqa: F401  (sets the XLA CPU flag before jax starts a backend)

# Tests share a persistent compilation cache so reruns skip XLA compilation.
jax.config.update("jax_compilation_cache_dir", os.environ.get("GRALB_JAX_CACHE", os.path.join(os.path.dirname(__file__), "..", ".jax_cache")))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

from gralb_jax import runtime  # noqa: E402

runtime.quiet()


@pytest.fixture(scope="session")
def hc():
    from gralb_jax import envs

    return envs.make("hc_disabled")


@pytest.fixture(scope="session")
def ant():
    from gralb_jax import envs

    return envs.make("ant_crippled")
