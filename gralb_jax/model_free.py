"""The model-free baselines' training, one compiled iteration each, with the interface of Algorithm 1's
`Trainer` (init, iteration; a `SeedBatch` vmaps it over seeds), so the driver, checkpoints, resume,
metrics and the grid treat them as they treat the model-based algorithms.

- TRPO: num_envs rollouts of the stochastic policy, env i on training task i % num_tasks (each task drawn
  from the env's training distribution), the linear feature baseline, GAE, one TRPO step.
- MAML-RL: for each of num_tasks tasks, num_envs / num_tasks rollouts with theta, the inner
  policy-gradient step to theta'_i, as many rollouts with theta'_i; one TRPO step on theta of the
  post-update surrogate, through the inner step (second order), with the KL bound on the post-update
  policies. An iteration uses 2 x num_envs x T env steps.

Both fit the running observation normaliser to each iteration's observations after its step.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from gralb_jax import policy_gradient as pg
from gralb_jax import sharding as shd
from gralb_jax.configs import MODEL_FREE
from gralb_jax.models.policy import ObsNormalizer, entropy
from gralb_jax.numerics import all_finite


@struct.dataclass
class PolicyState:
    params: dict
    obs_norm: ObsNormalizer
    iteration: jax.Array  # int32, completed iterations
    env_steps: jax.Array  # float32, env steps used so far (float: 2^31 would not hold long runs' counts)
    key: jax.Array


@dataclasses.dataclass(frozen=True)
class PolicyTrainerConfig:
    algo: str = "trpo"
    num_iterations: int = 10
    episode_length: int = 100
    num_envs: int = 8
    num_tasks: int = 8
    policy: pg.PolicyConfig = pg.PolicyConfig()

    @property
    def steps_per_iteration(self) -> int:
        return (2 if self.algo == "maml" else 1) * self.num_envs * self.episode_length


class PolicyTrainer:
    """TRPO or MAML-RL (cfg.algo) on an env's training task distribution (or `sample_task`)."""

    checkpoint_extra: dict = {}
    splits = False  # one program per iteration: no collection / training split to time apart

    def __init__(self, env, cfg: PolicyTrainerConfig, mesh=None, sample_task=None):
        if cfg.algo not in MODEL_FREE:
            raise ValueError(f"unknown model-free algorithm {cfg.algo!r}")
        self.cfg, self.env = cfg, env
        self.policy = pg.Policy(cfg.policy, env.observation_size, env.action_size)
        self.learner = self.policy
        self.sample_task = sample_task if sample_task is not None else env.sample_train_task
        self.mesh = mesh if mesh is not None else shd.data_mesh()
        self.rollout = pg.make_policy_rollout(env, self.policy, cfg.episode_length)

    def init(self, key) -> PolicyState:
        key_params, key = jax.random.split(key)
        state = PolicyState(self.policy.init(key_params), ObsNormalizer.create(self.env.observation_size),
                            jnp.int32(0), jnp.float32(0.0), key)
        return shd.place(state, key, self.mesh)

    def _tasks(self, key):
        return jax.vmap(self.sample_task)(jax.random.split(key, self.cfg.num_tasks))

    def iteration(self, state: PolicyState):
        return (self._maml if self.cfg.algo == "maml" else self._trpo)(state)

    def _trpo(self, state: PolicyState):
        cfg, pcfg, policy = self.cfg, self.cfg.policy, self.policy
        key, key_task, key_roll = jax.random.split(state.key, 3)
        pool = self._tasks(key_task)
        tasks = jax.tree.map(lambda x: x[jnp.arange(cfg.num_envs) % cfg.num_tasks], pool)
        keys = jax.random.split(key_roll, cfg.num_envs)
        paths = jax.vmap(self.rollout, in_axes=(0, None, None, 0))(keys, state.params, state.obs_norm, tasks)
        adv = pg.centred(pg.linear_baseline_advantages(state.obs_norm, paths, pcfg.discount, pcfg.gae_lambda))
        surrogate, kl = pg.surrogate_and_kl(policy, state.obs_norm, paths, adv, state.params)
        params, info = pg.trpo_step(surrogate, kl, state.params, pcfg)
        metrics = {"return": jnp.mean(jnp.sum(paths.reward, -1)), **info}
        return self._finish(state, params, paths.obs, key, metrics)

    def _maml(self, state: PolicyState):
        cfg, pcfg, policy = self.cfg, self.cfg.policy, self.policy
        R = cfg.num_envs // cfg.num_tasks
        key, key_task, key_pre, key_post = jax.random.split(state.key, 4)
        tasks = self._tasks(key_task)
        # [N tasks, R rollouts]: the parameters per task (post-update) or shared (pre-update)
        per_task = lambda p_axis: jax.vmap(jax.vmap(self.rollout, in_axes=(0, None, None, None)),  # noqa: E731
                                           in_axes=(0, p_axis, None, 0))
        norm = state.obs_norm

        def adapted(p, pre):
            """theta'_i of every task i from its pre-update paths [N, R, T, ...]."""
            return jax.vmap(lambda paths: pg.adapt_on_paths(policy, p, norm, paths, pcfg))(pre)

        keys_pre = jax.random.split(key_pre, cfg.num_tasks * R).reshape(cfg.num_tasks, R, -1)
        pre = per_task(None)(keys_pre, state.params, norm, tasks)
        theta_i = adapted(state.params, pre)
        keys_post = jax.random.split(key_post, cfg.num_tasks * R).reshape(cfg.num_tasks, R, -1)
        post = per_task(0)(keys_post, theta_i, norm, tasks)
        adv = jax.vmap(lambda paths: pg.centred(pg.linear_baseline_advantages(norm, paths, pcfg.discount,
                                                                                 pcfg.gae_lambda)))(post)

        # The outer objective: the mean over tasks of each task's post-update surrogate and KL, each through
        # its own inner step; the behaviour policies theta_i are held fixed.
        old = jax.vmap(lambda paths, th: pg.behaviour(policy, norm, paths, th))(post, theta_i)

        per_task_terms = jax.vmap(lambda paths, a, o, th: pg.surrogate_terms(policy, norm, paths, a, o, th))

        def terms(p):
            surr, kl = per_task_terms(post, adv, old, adapted(p, pre))
            return jnp.mean(surr), jnp.mean(kl)

        surrogate, kl = (lambda p: terms(p)[0]), (lambda p: terms(p)[1])
        params, info = pg.trpo_step(surrogate, kl, state.params, pcfg)
        metrics = {"return": jnp.mean(jnp.sum(post.reward, -1)), "return_pre": jnp.mean(jnp.sum(pre.reward, -1)),
                   **info}
        obs = jnp.concatenate([pre.obs.reshape(-1, pre.obs.shape[-1]), post.obs.reshape(-1, post.obs.shape[-1])])
        return self._finish(state, params, obs, key, metrics)

    def _finish(self, state, params, obs, key, metrics):
        steps = state.env_steps + jnp.float32(self.cfg.steps_per_iteration)
        finite = all_finite(params)
        log_std = params["log_std"]
        metrics = {**metrics, "env_steps": steps, "policy_std_mean": jnp.mean(jnp.exp(log_std)),
                   "entropy": entropy(log_std), "params_finite": finite.astype(jnp.float32)}
        new = state.replace(params=params, obs_norm=state.obs_norm.update(obs), iteration=state.iteration + 1,
                            env_steps=steps, key=key)
        return new, metrics


__all__ = ["MODEL_FREE", "PolicyState", "PolicyTrainer", "PolicyTrainerConfig"]
