"""Expose a gralb_jax env with a fixed or per-episode-sampled task as a `brax.envs.Env`, so brax's
own agents (PPO, SAC) train on our tasks unchanged.

The task is data in the state, not baked into the compiled step: `pipeline_state` holds our whole
`EnvState` (physics and task). With `task=None`, each `reset(rng)` samples a task from the env's
training distribution. brax's AutoResetWrapper returns an env to its cached first state, so under it
each env keeps the task it drew at its first reset; `wrap_for_training` auto-resets to a fresh reset
instead (`RedrawAutoResetWrapper`), so every episode draws its own task, as TRPO's and MAML-RL's do.
"""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State, Wrapper
from brax.envs.wrappers import training as brax_wrappers
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from gralb_jax.envs.base import Task


def _device_put_replicated(x, devices):
    """What jax.device_put_replicated did: stack `x` once per device, sharded along the new axis 0."""
    sharding = NamedSharding(Mesh(np.array(devices), ("replica",)), PartitionSpec("replica"))
    return jax.tree.map(lambda a: jax.device_put(jnp.stack([jnp.asarray(a)] * len(devices)), sharding), x)


@contextlib.contextmanager
def brax_jax_compat():
    """Within the block, provide `jax.device_put_replicated` (removed from jax 0.10) that brax 0.14's
    PPO and SAC still call; the attribute is removed again on exit.

        with brax_jax_compat():
            ppo.train(environment=BraxAdapter(env), ...)
    """
    if hasattr(jax, "device_put_replicated"):
        yield
        return
    jax.device_put_replicated = _device_put_replicated
    try:
        yield
    finally:
        del jax.device_put_replicated


class BraxAdapter(Env):
    def __init__(self, env, task: Task | None = None):
        self._env = env
        self._task = task

    def reset(self, rng: jax.Array) -> State:
        key_task, key_reset = jax.random.split(rng)
        task = self._task if self._task is not None else self._env.sample_train_task(key_task)
        s = self._env.reset(key_reset, task)
        zero = jnp.float32(0.0)
        return State(pipeline_state=s, obs=s.obs, reward=zero, done=zero, metrics={}, info={})

    def step(self, state: State, action: jax.Array) -> State:
        s = self._env.step(state.pipeline_state, action)
        # Episodes never terminate early (reference convention; brax's EpisodeWrapper truncates) unless the
        # physics diverged: that ends the episode, and the auto-reset starts a new one.
        return state.replace(pipeline_state=s, obs=s.obs, reward=s.reward, done=s.diverged.astype(jnp.float32))

    @property
    def observation_size(self) -> int:
        return self._env.observation_size

    @property
    def action_size(self) -> int:
        return self._env.action_size

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def dt(self) -> float:
        return self._env.dt


class RedrawAutoResetWrapper(Wrapper):
    """brax's auto-reset with a fresh reset: a batched env that is done restarts from `reset` with a new key
    (a new task drawn), not from its first state. The keys [N, 2] ride in `info["reset_key"]`; the fresh
    reset runs only on the steps where some env is done (a `lax.cond`, outside the env vmap)."""

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
        state.info["reset_key"] = jax.vmap(lambda k: jax.random.fold_in(k, 1))(rng)
        return state

    def step(self, state: State, action: jax.Array) -> State:
        if "steps" in state.info:
            steps = state.info["steps"]
            state.info.update(steps=jnp.where(state.done, jnp.zeros_like(steps), steps))
        state = state.replace(done=jnp.zeros_like(state.done))
        state = self.env.step(state, action)

        def fresh(state):
            keys = jax.vmap(jax.random.split)(state.info["reset_key"])
            new = self.env.reset(keys[:, 0])

            def where_done(x, y):
                return jnp.where(jnp.reshape(state.done, (x.shape[0],) + (1,) * (x.ndim - 1)), x, y)

            info = {**state.info, "reset_key": keys[:, 1]}
            return state.replace(pipeline_state=jax.tree.map(where_done, new.pipeline_state, state.pipeline_state),
                                 obs=where_done(new.obs, state.obs), info=info)

        return jax.lax.cond(jnp.any(state.done > 0), fresh, lambda s: s, state)


def wrap_for_training(env: Env, episode_length: int) -> Wrapper:
    """brax's training wrappers (vmap, episode truncation at episode_length) with the redrawing auto-reset."""
    return RedrawAutoResetWrapper(brax_wrappers.EpisodeWrapper(brax_wrappers.VmapWrapper(env), episode_length, 1))

