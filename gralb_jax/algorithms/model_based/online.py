"""Algorithm 2: online model adaptation, one jitted `lax.scan` over time steps.

At every step t the model adapts on the last M transitions (the newest included), the planner
picks an action with the adapted model, and the env steps. A ring buffer holds the last M + K
transitions so that, per step, the K-step prediction error before and after adaptation is measured
exactly as the meta-objective (Eq. 1): adapt on tau(t-K-M, t-K-1), evaluate on tau(t-K, t-1).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from gralb_jax import planners
from gralb_jax.algorithms.model_based.update_rules import adapt_or_keep
from gralb_jax.envs import vmap_episodes
from gralb_jax.errors import GralbError
from gralb_jax.transitions import Transitions


@struct.dataclass
class History:
    """Ring buffer of the last W transitions: obs/next_obs [W, obs], act [W, A], step [W] (-1 empty)."""

    obs: jax.Array
    act: jax.Array
    next_obs: jax.Array
    step: jax.Array
    head: jax.Array

    @classmethod
    def create(cls, size: int, obs_size: int, action_size: int) -> "History":
        z = jnp.zeros((size, obs_size), jnp.float32)
        return cls(z, jnp.zeros((size, action_size), jnp.float32), z, -jnp.ones((size,), jnp.int32), jnp.int32(0))

    def push(self, obs, act, next_obs, step) -> "History":
        i = self.head
        return History(
            self.obs.at[i].set(obs),
            self.act.at[i].set(act),
            self.next_obs.at[i].set(next_obs),
            self.step.at[i].set(step),
            (i + 1) % self.step.shape[0],
        )

    def window(self, lo, hi) -> Transitions:
        """Chronological transitions with lo <= step < hi (others masked out)."""
        order = (self.head + jnp.arange(self.step.shape[0])) % self.step.shape[0]
        step = self.step[order]
        mask = (step >= jnp.maximum(lo, 0)) & (step < hi)
        return Transitions(self.obs[order], self.act[order], self.next_obs[order], mask.astype(jnp.float32))


@struct.dataclass
class Rollout:
    """One episode of Algorithm 2; every leaf [T, ...] (add a leading env axis when vmapped)."""

    obs: jax.Array
    act: jax.Array
    next_obs: jax.Array
    reward: jax.Array
    err_pre: jax.Array  # K-step error of the unadapted model
    err_post: jax.Array  # K-step error after adaptation on the M before
    err_valid: jax.Array  # 1 where a full M + K history existed
    pred_return: jax.Array  # the planner's top predicted return over its horizon (NaN under random actions)
    diverged: jax.Array  # True at a step whose physics diverged and was reset (`EnvState.diverged`)


def masked_mean_median(e, w):
    """Mean and median of the errors e [N, T] (a Rollout's err_pre / err_post) where the 0/1 mask w
    [N, T] is set; (0, nan) if none is. A NaN under the mask makes the mean NaN; the median skips it."""
    mean = jnp.sum(jnp.where(w > 0, e, 0.0) * w) / jnp.maximum(jnp.sum(w), 1.0)
    return mean, jnp.nanmedian(jnp.where(w > 0, e, jnp.nan))


def planner_rollout_fn(learner, planner_cfg: planners.PlannerConfig, theta, norm, reward_fn):
    """The `rollout_fn` that `planners.plan` takes for planner_cfg.rollout: None for the scan rollout,
    the fused kernel of the (adapted) MLP theta for 'fused'."""
    if planner_cfg.rollout == "scan":
        return None
    if learner.fused_rollout is None:
        raise GralbError(f"planner rollout {planner_cfg.rollout!r} needs an MLP model; {learner.name} has none")
    return learner.fused_rollout(theta, norm, reward_fn)


def make_control_step(learner, planner_cfg: planners.PlannerConfig):
    """The adapt-and-plan step of Algorithm 2, for the simulated envs and the robot alike:

    step(key, params, norm, window, obs, mean, reward_fn) -> (action [A], next warm-start mean [H, A],
                                                             predicted return of the top candidate over H)

    window: the newest M transitions (Transitions [M, ...], masked where fewer exist) the model adapts
    on (theta' = u_psi(window, theta), or the unadapted model where the step is not finite); obs [O]:
    the current observation; mean [H, A]: the planner's warm start; reward_fn(obs, act, next_obs): the
    reward the planner scores predicted steps with (a closure, e.g. over a desired path).
    """

    def step(key, params, norm, window, obs, mean, reward_fn):
        adapted = adapt_or_keep(learner, params, norm, window)

        def step_fn(c, o, a):
            return learner.predict(adapted.theta, norm, c, o, a)

        fused = planner_rollout_fn(learner, planner_cfg, adapted.theta, norm, reward_fn)
        return planners.plan(key, planner_cfg, step_fn, reward_fn, obs, adapted.carry, mean, rollout_fn=fused)

    return step


def _make_rollout_parts(env, learner, planner_cfg: planners.PlannerConfig, M: int, K: int, episode_length: int):
    """(start, run) of one env's rollout: start(key, task) -> (carry, step keys [T]), the carry the reset state, an
    empty history and the planner's warm start; run(start's output, params, norm, explore) -> Rollout."""
    A, O = env.action_size, env.observation_size
    W = M + K
    control_step = make_control_step(learner, planner_cfg)

    def start(key, task):
        key_reset, key_steps = jax.random.split(key)
        carry = (env.reset(key_reset, task), History.create(max(W, 1), O, A), planners.init_plan(planner_cfg, A))
        return carry, jax.random.split(key_steps, episode_length)

    def run(started, params, norm, explore) -> Rollout:
        carry, keys = started
        empty = History.create(max(W, 1), O, A)
        pre_model = learner.unadapted(params)

        def body(carry, key_t):
            state, hist, mean = carry
            t = state.step
            key_plan, key_rand = jax.random.split(key_t)

            def do_plan(mean):
                # Adapt on the newest M transitions and plan with the adapted model.
                return control_step(key_plan, params, norm, hist.window(t - M, t), state.obs, mean, env.reward)

            def do_random(mean):
                return jax.random.uniform(key_rand, (A,), minval=-1.0, maxval=1.0), mean, jnp.float32(jnp.nan)

            action, mean, pred = jax.lax.cond(explore, do_random, do_plan, mean)
            # K-step errors of the meta-objective on the most recent K transitions.
            future = hist.window(t - K, t)
            lagged = adapt_or_keep(learner, params, norm, hist.window(t - K - M, t - K))
            err_post = learner.loss(lagged, norm, future)
            err_pre = learner.loss(pre_model, norm, future)
            nxt = env.step(state, action)
            # After a reset of diverged physics the window restarts empty: its transitions, and this one (into
            # the reset state), are not the dynamics the model should adapt to.
            hist = jax.tree.map(lambda e, h: jnp.where(nxt.diverged, e, h), empty, hist.push(state.obs, action, nxt.obs, t))
            out = (state.obs, action, nxt.obs, nxt.reward, err_pre, err_post, (t >= W).astype(jnp.float32),
                   pred.astype(jnp.float32), nxt.diverged)
            return (nxt, hist, mean), out

        _, outs = jax.lax.scan(body, carry, keys)
        return Rollout(*outs)

    return start, run


def make_rollout(env, learner, planner_cfg: planners.PlannerConfig, M: int, K: int, episode_length: int):
    """Return `rollout(key, params, norm, task, explore) -> Rollout` for one env.

    explore (a traced bool) replaces the planner by uniform random actions (iteration 0 of Alg. 1)
    without changing the compiled program. vmap it over (key, task) to run many envs, or use
    `make_batched_rollout`.
    """
    start, run = _make_rollout_parts(env, learner, planner_cfg, M, K, episode_length)

    def rollout(key, params, norm, task, explore) -> Rollout:
        return run(start(key, task), params, norm, explore)

    return rollout


def make_batched_rollout(env, learner, planner_cfg, M: int, K: int, episode_length: int):
    """vmapped rollout: (keys [N], params, norm, tasks [N], explore) -> Rollout [N, T, ...]: `make_rollout`'s,
    its resets and episodes in two vmaps (`envs.vmap_episodes`: vmap then batches the episode's body once)."""
    episodes = vmap_episodes(*_make_rollout_parts(env, learner, planner_cfg, M, K, episode_length), (None, None, None))
    return lambda keys, params, norm, tasks, explore: episodes((keys, tasks), params, norm, explore)


__all__ = ["History", "Rollout", "make_batched_rollout", "make_control_step", "make_rollout", "masked_mean_median",
           "planner_rollout_fn"]
