"""Expose a gralb_jax env with a fixed or per-episode-sampled task as a `brax.envs.Env`, so brax's
own agents (PPO, SAC) train on our tasks unchanged.

The task is data in the state, not baked into the compiled step: `pipeline_state` holds our whole
`EnvState` (physics and task). With `task=None`, each `reset(rng)` samples a task from the env's
training distribution. brax's AutoResetWrapper returns an env to its cached first state, so under
brax training each env keeps the task it drew at its first reset.
"""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State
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
        # Episodes never terminate early (reference convention); brax's EpisodeWrapper truncates.
        return state.replace(pipeline_state=s, obs=s.obs, reward=s.reward, done=jnp.float32(0.0))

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
