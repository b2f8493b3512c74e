"""brax compatibility: our env behind the brax Env interface, fixed or sampled tasks."""

import jax
import jax.numpy as jnp
import numpy as np

from gralb_jax.brax_adapter import BraxAdapter


def test_adapter_matches_env_and_samples_tasks(hc):
    fixed = BraxAdapter(hc, hc.constant_task(hc.disabled_joint(1)))
    s = jax.jit(fixed.reset)(jax.random.PRNGKey(0))
    s2 = jax.jit(fixed.step)(s, jnp.ones(6) * 0.3)
    ours = hc.step(s.pipeline_state, jnp.ones(6) * 0.3)
    np.testing.assert_allclose(np.asarray(s2.obs), np.asarray(jax.jit(lambda x: x.obs)(ours)), atol=1e-6)
    sampled = BraxAdapter(hc)
    masks = jax.jit(jax.vmap(lambda k: sampled.reset(k).pipeline_state.task.params.action_mask[0]))(
        jax.random.split(jax.random.PRNGKey(1), 16))
    disabled = set(np.argmin(np.asarray(masks), axis=1).tolist())
    assert disabled <= {1, 2, 3, 4, 5} and len(disabled) > 1
