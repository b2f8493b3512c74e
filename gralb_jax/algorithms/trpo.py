"""TRPO (Schulman et al. 2015), the model-free baseline of section 4: num_envs rollouts of the stochastic
policy, env i on training task i % num_tasks (each task drawn from the env's training distribution), GAE
with rllab's linear feature baseline as it runs there (its values predicted by the fit of the previous
iteration's paths, then refitted on these), one natural-gradient step with its KL-constrained line search,
then the running observation normaliser refitted on the iteration's observations.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from gralb_jax import policy_evaluation
from gralb_jax import policy_gradient as pg
from gralb_jax import sharding as shd
from gralb_jax.algorithms.base import Algorithm, nested, row_of
from gralb_jax.fields import Checked, setting


@dataclasses.dataclass(frozen=True)
class PolicyTrainerConfig(Checked):
    """A policy-gradient run's iterations and rollouts (TRPO; MAML-RL's subclasses it)."""

    num_iterations: int = setting(10, ("int", 1), "set from the run's budget unless overridden")
    episode_length: int = setting(100, ("int", 2), "T")
    num_envs: int = setting(8, ("int", 1), "rollouts per iteration")
    num_tasks: int = setting(8, ("int", 1), "tasks sampled per iteration; rollout i gets task i % num_tasks")

    @property
    def steps_per_iteration(self) -> int:
        return self.num_envs * self.episode_length


class TRPOTrainer:
    """TRPO on an env's training task distribution (or `sample_task`)."""

    checkpoint_extra: dict = {}

    def __init__(self, env, cfg: PolicyTrainerConfig, policy: pg.PolicyConfig, mesh=None, sample_task=None):
        self.cfg, self.env, self.pcfg = cfg, env, policy
        self.policy = pg.Policy(policy, env.observation_size, env.action_size)
        self.sample_task = sample_task if sample_task is not None else env.sample_train_task
        self.mesh = mesh if mesh is not None else shd.data_mesh()
        self.rollout = pg.make_policy_rollout(env, self.policy, cfg.episode_length)
        self.batched_rollout = pg.make_batched_policy_rollout(env, self.policy, cfg.episode_length)

    def init(self, key) -> pg.PolicyState:
        return shd.place(pg.init_state(self.policy, key), key, self.mesh)

    def iteration(self, state: pg.PolicyState):
        cfg, pcfg, policy = self.cfg, self.pcfg, self.policy
        key, key_task, key_roll = jax.random.split(state.key, 3)
        pool = jax.vmap(self.sample_task)(jax.random.split(key_task, cfg.num_tasks))
        tasks = jax.tree.map(lambda x: x[jnp.arange(cfg.num_envs) % cfg.num_tasks], pool)
        keys = jax.random.split(key_roll, cfg.num_envs)
        paths = self.batched_rollout(keys, state.params, state.obs_norm, tasks)
        # Predict, then fit: an iteration's paths are not scored by a baseline fitted to them.
        adv = pg.centred(pg.baseline_advantages(state.baseline_norm, paths, state.baseline, pcfg.discount,
                                                pcfg.gae_lambda))
        baseline = pg.fit_baseline(state.obs_norm, paths, pcfg.discount)
        surrogate, kl = pg.surrogate_and_kl(policy, state.obs_norm, paths, adv, state.params)
        params, info = pg.trpo_step(surrogate, kl, state.params, pcfg)
        metrics = {"return": jnp.mean(jnp.sum(paths.reward, -1)), **info}
        return pg.finish_iteration(state, params, paths.obs, key, cfg.steps_per_iteration, metrics, baseline)


# TRPO's and MAML-RL's presets. `paper`: Tables 3-5's TRPO rows (KL bound 0.05, 50000 steps and 50 tasks per
# iteration at the robot's T); `small`: the model-based runs' T with more rollouts per iteration.
SMALL = {"trainer.num_envs": 32, "trainer.num_tasks": 16}
PAPER_ROWS = {"half_cheetah": {"trainer.num_envs": 50, "trainer.num_tasks": 50},
              "ant": {"trainer.num_envs": 100, "trainer.num_tasks": 50},
              "arm": {"trainer.num_envs": 100, "trainer.num_tasks": 50}}
TINY = {"trainer.num_envs": 4, "trainer.num_tasks": 2, "policy.hidden_sizes": (16,), "policy.cg_iters": 4}


def policy_search_presets(facts, preset: str) -> list:
    """[(source, {section: {field: value}})] of TRPO's and MAML-RL's `preset` for an env of `facts`."""
    if preset == "paper":
        return [(f"{__name__}.PAPER_ROWS[{facts.robot}]", nested(row_of(PAPER_ROWS, facts.robot, "TRPO and MAML-RL")))]
    return [(f"{__name__}.{preset.upper()}", nested(SMALL if preset == "small" else TINY))]


def _build(env, sections, mesh=None, sample_task=None, **_):
    trainer = TRPOTrainer(env, sections["trainer"], sections["policy"], mesh=mesh, sample_task=sample_task)
    return trainer.policy, trainer


def _evaluator(env, policy, sections, letters, episodes, episode_length, compiler_options=None, detail=False):
    fn = policy_evaluation.make_policy_evaluator(env, policy, letters, episodes, episode_length, compiler_options, detail)
    return policy_evaluation.policy_evaluate(fn)


ALGORITHM = Algorithm("trpo", {"trainer": PolicyTrainerConfig, "policy": pg.PolicyConfig}, policy_search_presets,
                      _build, _evaluator, model_based=False, doc="TRPO (the model-free baseline)")

__all__ = ["ALGORITHM", "PolicyTrainerConfig", "TRPOTrainer", "policy_search_presets"]
