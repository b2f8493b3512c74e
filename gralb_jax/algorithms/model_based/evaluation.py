"""The model-based family's evaluation on test tasks: Algorithm 2 with the test-time planner (n_A, H of
Tables 3-5) on every (task, episode) pair in one vmapped program (and every seed of a seed batch in the
same program), summarised per task as the return and the K-step model error before and after adaptation."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from gralb_jax import dataset as ds_lib
from gralb_jax import planners
from gralb_jax.algorithms.model_based import online
from gralb_jax.envs import Env
from gralb_jax.numerics import over_seeds, per_seed
from gralb_jax.programs import Program
from gralb_jax.test_tasks import task_table

# log10 bin edges of the K-step error histograms (Fig. 8): 1e-4 .. 1e4; values outside go to the ends.
HIST_EDGES = np.linspace(-4.0, 4.0, 41)


def make_rollouts(env: Env, learner, planner_cfg: planners.PlannerConfig, M: int, K: int, tasks: list,
                  episode_length: int, compiler_options: dict | None = None):
    """`run(keys, params, norm, explore) -> Rollout` of Algorithm 2 on every task of `tasks` (one episode
    each) for every seed: keys [S, 2], params and norm with a leading [S] axis; leaves [S, len(tasks), T,
    ...], seed s's episodes from the split of keys[s]. Compiled on its first call and reused after.
    explore: uniform random actions instead of the planner (the random-policy anchor)."""
    batch = jax.tree.map(lambda *xs: jnp.stack(xs), *tasks)
    one = online.make_batched_rollout(env, learner, planner_cfg, M, K, episode_length)
    n = len(tasks)

    def program(keys, p, nm, b, e):
        return over_seeds(lambda k, pp, nn: one(jax.random.split(k, n), pp, nn, b, e))(keys, p, nm)

    compiled = Program(program, compiler_options)

    def run(keys, params, norm, explore: bool = False):
        return jax.device_get(compiled(keys, params, norm, batch, jnp.bool_(explore)))

    # Lower now, compile in the returned job (e.g. on a background thread while training runs).
    run.precompile = lambda keys, params, norm, explore=False: compiled.precompile(keys, params, norm, batch,
                                                                                    jnp.bool_(explore))
    return run


def rollouts(env: Env, learner, planner_cfg: planners.PlannerConfig, M: int, K: int, params, norm, tasks: list,
             keys, episode_length: int, compiler_options: dict | None = None, explore: bool = False):
    """One call of `make_rollouts`' program: the host Rollout, leaves [S, len(tasks), T, ...]."""
    run = make_rollouts(env, learner, planner_cfg, M, K, tasks, episode_length, compiler_options)
    return run(keys, params, norm, explore)


# What detail keeps of each evaluated episode (`_episodes`): enough to score a model on it afterwards.
EPISODE_FIELDS = ("obs", "act", "next_obs", "reward", "diverged")


def make_model_evaluator(env: Env, learner, planner_cfg: planners.PlannerConfig, M: int, K: int, letters: list[str],
                   episodes: int, episode_length: int, compiler_options: dict | None = None, detail: bool = False):
    """`evaluate_fn(keys, params, norm, explore=False)`: the results of `evaluate` from one program compiled
    once, for evaluating a run after every iteration. With detail, each seed's results also hold
    `_episodes`: {EPISODE_FIELDS: [len(letters) * episodes, T, ...]} host arrays of its episodes.
    `evaluate_fn.with_detail(d)` is the same evaluator with detail d, on the same compiled program."""
    T = episode_length
    table = letters if isinstance(letters, dict) else task_table(env, letters, T)
    tasks = [task for _, task in table.values() for _ in range(episodes)]
    run = make_rollouts(env, learner, planner_cfg, M, K, tasks, T, compiler_options)

    def with_detail(detail: bool):
        """The evaluator with or without detail, on the same program (detail is what the host keeps)."""

        def evaluate_fn(keys, params, norm, explore: bool = False):
            t0 = time.perf_counter()
            roll = run(keys, params, norm, explore)
            seconds = time.perf_counter() - t0
            out = [{**summarise(env, per_seed(roll, s), table, episodes, T, detail, M, K, planner_cfg.horizon),
                    "_seconds": seconds} for s in range(roll.reward.shape[0])]
            if detail:  # the episodes themselves, [len(table) * episodes, T, ...] in (task, episode) order
                for s, r in enumerate(out):
                    r["_episodes"] = {k: np.asarray(getattr(roll, k)[s]) for k in EPISODE_FIELDS}
            return out

        evaluate_fn.precompile = run.precompile
        evaluate_fn.with_detail = with_detail
        return evaluate_fn

    return with_detail(detail)


def _masked_per_step(e, w):
    """Mean over episodes of e [E, T] where w is set, per step: [T] (None where no episode is valid)."""
    n = w.sum(0)
    mean = np.where(n > 0, (np.where(w > 0, e, 0.0)).sum(0) / np.maximum(n, 1), np.nan)
    return [None if not np.isfinite(v) else float(v) for v in mean]


def _histogram(e, w):
    v = np.asarray(e)[np.asarray(w) > 0]
    v = v[np.isfinite(v) & (v > 0)]
    return np.histogram(np.clip(np.log10(v), HIST_EDGES[0], HIST_EDGES[-1]), HIST_EDGES)[0].astype(int).tolist()


def _plan_returns(pred, reward, horizon: int):
    """(predicted, obtained) over the planner's horizon from every step t <= T - H with a finite prediction:
    the top candidate's predicted return and the rewards the env then gave over the same H steps."""
    T = reward.shape[-1]
    if horizon is None or horizon > T:
        return np.zeros(0), np.zeros(0)
    csum = np.concatenate([np.zeros(reward.shape[:-1] + (1,)), np.cumsum(reward, axis=-1)], axis=-1)
    obtained = csum[..., horizon:] - csum[..., :-horizon]  # [E, T - H + 1]
    predicted = pred[..., : T - horizon + 1]
    ok = np.isfinite(predicted)
    return predicted[ok], obtained[ok]


def summarise(env: Env, roll, tasks: dict, episodes: int, episode_length: int,
              detail: bool = False, M: int | None = None, K: int | None = None, horizon: int | None = None) -> dict:
    """{name: stats} of a host Rollout [len(tasks) * episodes, T] in (task, episode) order; tasks is
    {name: (description, Task)} (`task_table`).

    With M and K: the K-step errors also where the adaptation window is partial (K < t < M + K: the
    model adapted on 1 to M - 1 transitions), which the full-window statistics leave out. With the
    planner's horizon: its top predicted return against the return then obtained over the same steps.
    Always: episodes in which the env reports the robot flipped or fallen (`Env.failed`). detail adds
    the per-episode returns, the per-step errors (Fig. 9) and their histograms (Fig. 8)."""
    out = {}
    for i, letter in enumerate(tasks):
        sl = slice(i * episodes, (i + 1) * episodes)
        ret = roll.reward[sl].sum(axis=-1)
        pre, pre_median = online.masked_mean_median(roll.err_pre[sl], roll.err_valid[sl])
        post, post_median = online.masked_mean_median(roll.err_post[sl], roll.err_valid[sl])
        out[letter] = {
            "return_mean": float(ret.mean()),
            "return_std": float(ret.std()),
            "err_pre": float(pre),
            "err_post": float(post),
            "err_pre_median": float(pre_median),
            "err_post_median": float(post_median),
            "episodes": episodes,
            "episode_length": episode_length,
            "description": tasks[letter][0],
            "failed_episodes": int(np.asarray(env.failed(roll.obs[sl])).any(axis=-1).sum()),
            # a simulation that diverged (the env's flag: reset mid-episode, or non-finite or beyond
            # dataset.MAX_ABS_OBS): its return is not that of one episode of the task
            "diverged_episodes": int((~np.asarray(ds_lib.finite_paths(roll.obs[sl], roll.act[sl], roll.next_obs[sl],
                                                                       roll.diverged[sl]))).sum()),
        }
        if M is not None and K is not None:
            T = roll.err_post.shape[-1]
            t = np.arange(T)[None, :]
            partial = np.broadcast_to(((t > K) & (t < M + K)).astype(np.float32), roll.err_post[sl].shape)
            pre_p, pre_pm = online.masked_mean_median(roll.err_pre[sl], partial)
            post_p, post_pm = online.masked_mean_median(roll.err_post[sl], partial)
            out[letter].update(err_pre_partial=float(pre_p), err_post_partial=float(post_p),
                               err_pre_partial_median=float(pre_pm), err_post_partial_median=float(post_pm))
        if horizon is not None:
            predicted, obtained = _plan_returns(np.asarray(roll.pred_return[sl], np.float64),
                                                np.asarray(roll.reward[sl], np.float64), horizon)
            if predicted.size:
                out[letter].update(plan_return_predicted=float(predicted.mean()),
                                   plan_return_obtained=float(obtained.mean()),
                                   plan_return_gap_median=float(np.median(predicted - obtained)))
        if detail:
            starts = np.asarray(tasks[letter][1].start_step)
            e_pre, e_post, w = (np.asarray(x[sl], np.float64) for x in (roll.err_pre, roll.err_post, roll.err_valid))
            out[letter].update(returns=[float(r) for r in ret], err_pre_t=_masked_per_step(e_pre, w),
                               err_post_t=_masked_per_step(e_post, w), hist_pre=_histogram(e_pre, w),
                               hist_post=_histogram(e_post, w),
                               switch_steps=[int(t) for t in starts if 0 < t < episode_length])
    return out


def evaluate_model(env: Env, learner, planner_cfg: planners.PlannerConfig, M: int, K: int, params, norm,
             letters, episodes: int, keys, episode_length: int, compiler_options: dict | None = None,
             detail: bool = False, explore: bool = False) -> list[dict]:
    """Every (seed, task, episode) in one compiled program: params, norm and keys carry a leading [S] axis;
    a list of S {letter: stats} dicts, each with "_seconds" (the whole program's). letters: test task
    letters, or a `task_table` (validation tasks, say)."""
    return make_model_evaluator(env, learner, planner_cfg, M, K, letters, episodes, episode_length, compiler_options,
                          detail)(keys, params, norm, explore)


__all__ = ["EPISODE_FIELDS", "HIST_EDGES", "evaluate_model", "make_model_evaluator", "make_rollouts", "rollouts",
           "summarise"]
