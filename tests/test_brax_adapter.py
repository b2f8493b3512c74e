"""brax compatibility: our env behind the brax Env interface, fixed or sampled tasks."""

import jax
import jax.numpy as jnp
import numpy as np

from gralb_jax.brax_adapter import BraxAdapter


def test_adapter_matches_env_and_samples_tasks(hc):
    fixed = BraxAdapter(hc, hc.constant_task(hc.disabled_joint(1)))
    s = jax.jit(fixed.reset)(jax.random.PRNGKey(0))
    s2 = jax.jit(fixed.step)(s, jnp.ones(6) * 0.3)
    ours = jax.jit(hc.step)(s.pipeline_state, jnp.ones(6) * 0.3)
    np.testing.assert_allclose(np.asarray(s2.obs), np.asarray(ours.obs), atol=1e-6)
    sampled = BraxAdapter(hc)
    masks = jax.jit(jax.vmap(lambda k: sampled.reset(k).pipeline_state.task.params.action_mask[0]))(
        jax.random.split(jax.random.PRNGKey(1), 16))
    disabled = set(np.argmin(np.asarray(masks), axis=1).tolist())
    assert disabled <= {1, 2, 3, 4, 5} and len(disabled) > 1


def test_brax_ppo_trains_on_our_env(hc):
    """brax's own PPO, unchanged, runs a few iterations on hc_disabled with per-episode tasks, then its one
    evaluation (num_evals=1: none before training)."""
    from brax.training.agents.ppo import train as ppo

    from gralb_jax.brax_adapter import brax_jax_compat

    progress = []
    had_attr = hasattr(jax, "device_put_replicated")
    with brax_jax_compat():
        make_policy, params, metrics = ppo.train(
            environment=BraxAdapter(hc), num_timesteps=640, episode_length=20, num_envs=4, batch_size=4,
            num_minibatches=2, unroll_length=10, num_updates_per_batch=1, num_evals=1, num_eval_envs=2,
            seed=0, progress_fn=lambda step, m: progress.append((step, dict(m))))
    assert hasattr(jax, "device_put_replicated") == had_attr  # the shim leaves jax as it found it
    assert progress[-1][0] >= 640  # PPO stepped our env at least num_timesteps times
    for key in ("eval/episode_reward", "training/policy_loss", "training/v_loss"):
        assert np.isfinite(float(metrics[key])), key
    policy = make_policy(params, deterministic=True)
    obs = jnp.zeros(hc.observation_size)
    action, _ = policy(obs, jax.random.PRNGKey(0))
    assert action.shape == (hc.action_size,) and bool(jnp.all(jnp.abs(action) <= 1.0))
