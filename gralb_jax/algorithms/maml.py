"""MAML-RL (Finn et al. 2017) with TRPO's outer step, the meta-RL baseline of section 4.

One iteration: for each of num_tasks tasks, num_envs / num_tasks rollouts with theta, the inner
policy-gradient step to theta'_i, as many rollouts with theta'_i; one TRPO step on theta of the mean
post-update surrogate, differentiated through the inner step (second order), with the KL bound on the
post-update policies. The meta-gradient leaves out how the pre-update paths' sampling distribution depends
on theta (the inner step's paths are data): the estimator of the MAML paper, which E-MAML and ProMP
complete with that term. An iteration uses 2 x num_envs x T env steps.

At test time each episode follows R = num_envs / num_tasks stochastic rollouts on its task and the inner step
on them, as in training. Both the episode before the step (theta) and the one after it (theta') act with the
policy's mean action, so their returns differ by the adaptation alone.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from gralb_jax import policy_evaluation
from gralb_jax import policy_gradient as pg
from gralb_jax.algorithms.base import Algorithm
from gralb_jax.algorithms.trpo import PolicyTrainerConfig, TRPOTrainer, policy_search_presets
from gralb_jax.fields import FieldError


@dataclasses.dataclass(frozen=True)
class MAMLConfig(PolicyTrainerConfig):
    """TRPO's settings; num_envs / num_tasks = R rollouts per task before and after the inner step."""

    @property
    def steps_per_iteration(self) -> int:
        return 2 * self.num_envs * self.episode_length

    @property
    def rollouts_per_task(self) -> int:
        return self.num_envs // self.num_tasks

    def check(self):
        if self.num_envs % self.num_tasks:
            raise FieldError("num_envs", f"config field num_envs={self.num_envs}: must be a multiple of num_tasks="
                                         f"{self.num_tasks} (the same rollouts per task before and after the inner step)")


class MAMLTrainer(TRPOTrainer):
    """MAML-RL on an env's training task distribution (or `sample_task`)."""

    def iteration(self, state: pg.PolicyState):
        cfg, pcfg, policy = self.cfg, self.pcfg, self.policy
        R = cfg.rollouts_per_task
        key, key_task, key_pre, key_post = jax.random.split(state.key, 4)
        tasks = jax.vmap(self.sample_task)(jax.random.split(key_task, cfg.num_tasks))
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
        return pg.finish_iteration(state, params, obs, key, cfg.steps_per_iteration, metrics)


def adapt_before_episode(policy: pg.Policy, rollout, R: int):
    """`prepare` of the policy evaluator: R rollouts of the stochastic policy on the task (its whole schedule,
    switches included) and the inner step on them; (adapted params, the return of an episode of the
    unadapted policy's mean action: "before the step" by the same action rule as the adapted episode)."""

    def prepare(key, params, obs_norm, task):
        key_adapt, key_before = jax.random.split(key)
        pre = jax.vmap(rollout, in_axes=(0, None, None, None))(jax.random.split(key_adapt, R), params, obs_norm,
                                                                task)
        before = rollout(key_before, params, obs_norm, task, True)
        return pg.adapt_on_paths(policy, params, obs_norm, pre, policy.cfg), jnp.sum(before.reward)

    return prepare


def _build(env, sections, mesh=None, sample_task=None, **_):
    trainer = MAMLTrainer(env, sections["trainer"], sections["policy"], mesh=mesh, sample_task=sample_task)
    return trainer.policy, trainer


def _evaluator(env, policy, sections, letters, episodes, episode_length, compiler_options=None, detail=False):
    rollout = pg.make_policy_rollout(env, policy, episode_length)
    prepare = adapt_before_episode(policy, rollout, sections["trainer"].rollouts_per_task)
    fn = policy_evaluation.make_policy_evaluator(env, policy, letters, episodes, episode_length, compiler_options, detail,
                                          prepare)
    return policy_evaluation.policy_evaluate(fn)


ALGORITHM = Algorithm("maml", {"trainer": MAMLConfig, "policy": pg.PolicyConfig}, policy_search_presets, _build,
                      _evaluator, model_based=False, doc="MAML-RL with TRPO's outer step (the meta-RL baseline)")

__all__ = ["ALGORITHM", "MAMLConfig", "MAMLTrainer", "adapt_before_episode"]
