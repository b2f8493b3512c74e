"""Evaluation on the paper's test tasks: Algorithm 2 with the test-time planner (n_A, H of Tables 3-5)
on every (task, episode) pair in one vmapped program (and every seed of a seed batch in the same
program), summarised per task as the return and the K-step model error before and after adaptation."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from gralb_jax import envs, online, planners

# log10 bin edges of the K-step error histograms (Fig. 8): 1e-4 .. 1e4; values outside go to the ends.
HIST_EDGES = np.linspace(-4.0, 4.0, 41)


def resolve_tasks(env: envs.Env, spec: str, episode_length: int) -> list[str]:
    """Test task letters of `spec` ("b,c"; empty: every test task of the env), each checked."""
    available = env.test_tasks(episode_length)
    letters = [s.strip() for s in spec.split(",") if s.strip()] if spec else sorted(available)
    for letter in letters:
        envs.test_task(env, letter, episode_length)  # raises a clear error for unknown letters
    return letters


def make_rollouts(env: envs.Env, learner, planner_cfg: planners.PlannerConfig, M: int, K: int, tasks: list,
                  episode_length: int, seed_axis: bool = False, compiler_options: dict | None = None):
    """`run(key, params, norm, explore) -> Rollout` of Algorithm 2 on every task of `tasks` (one episode
    each), compiled on its first call and reused after: leaves [len(tasks), T, ...], or [S, len(tasks),
    T, ...] with `seed_axis` (params, norm and key then carry a leading [S] axis, and seed s's episodes
    use the keys a single-seed call with key[s] uses). explore: uniform random actions instead of the
    planner (the random-policy anchor)."""
    batch = jax.tree.map(lambda *xs: jnp.stack(xs), *tasks)
    one = online.make_batched_rollout(env, learner, planner_cfg, M, K, episode_length)
    n = len(tasks)
    if seed_axis:
        def program(keys, p, nm, b, e):
            return jax.vmap(lambda k, pp, nn: one(jax.random.split(k, n), pp, nn, b, e))(keys, p, nm)
    else:
        def program(k, p, nm, b, e):
            return one(jax.random.split(k, n), p, nm, b, e)
    compiled = {}

    def run(key, params, norm, explore: bool = False):
        args = (key, params, norm, batch, jnp.bool_(explore))
        if "fn" not in compiled:
            compiled["fn"] = jax.jit(program).lower(*args).compile(compiler_options=compiler_options or {})
        return jax.device_get(compiled["fn"](*args))

    return run


def rollouts(env: envs.Env, learner, planner_cfg: planners.PlannerConfig, M: int, K: int, params, norm, tasks: list,
             key, episode_length: int, compiler_options: dict | None = None, seed_axis: bool = False,
             explore: bool = False):
    """One call of `make_rollouts`' program: the host Rollout."""
    run = make_rollouts(env, learner, planner_cfg, M, K, tasks, episode_length, seed_axis, compiler_options)
    return run(key, params, norm, explore)


def make_evaluator(env: envs.Env, learner, planner_cfg: planners.PlannerConfig, M: int, K: int, letters: list[str],
                   episodes: int, episode_length: int, seed_axis: bool = False, compiler_options: dict | None = None,
                   detail: bool = False):
    """`evaluate_fn(key, params, norm, explore=False)`: the results of `evaluate` (or, with `seed_axis`, of
    `evaluate_seeds`) from one program compiled once, for evaluating a run after every iteration."""
    T = episode_length
    tasks = [envs.test_task(env, letter, T) for letter in letters for _ in range(episodes)]
    run = make_rollouts(env, learner, planner_cfg, M, K, tasks, T, seed_axis, compiler_options)

    def evaluate_fn(key, params, norm, explore: bool = False):
        t0 = time.perf_counter()
        roll = run(key, params, norm, explore)
        seconds = time.perf_counter() - t0
        if not seed_axis:
            return {**summarise(env, roll, letters, episodes, T, detail), "_seconds": seconds}
        return [{**summarise(env, jax.tree.map(lambda x, s=s: x[s], roll), letters, episodes, T, detail),
                 "_seconds": seconds} for s in range(roll.reward.shape[0])]

    return evaluate_fn


def run_tasks(env: envs.Env, learner, planner_cfg: planners.PlannerConfig, M: int, K: int, params, norm,
              tasks: list, key, episode_length: int, compiler_options: dict | None = None):
    """Algorithm 2 on every task of `tasks` (one episode each) in one vmapped call; the Rollout, on
    the host, with leaves [len(tasks), T, ...]."""
    return rollouts(env, learner, planner_cfg, M, K, params, norm, tasks, key, episode_length, compiler_options)


def _masked_per_step(e, w):
    """Mean over episodes of e [E, T] where w is set, per step: [T] (None where no episode is valid)."""
    n = w.sum(0)
    mean = np.where(n > 0, (np.where(w > 0, e, 0.0)).sum(0) / np.maximum(n, 1), np.nan)
    return [None if not np.isfinite(v) else float(v) for v in mean]


def _histogram(e, w):
    v = np.asarray(e)[np.asarray(w) > 0]
    v = v[np.isfinite(v) & (v > 0)]
    return np.histogram(np.clip(np.log10(v), HIST_EDGES[0], HIST_EDGES[-1]), HIST_EDGES)[0].astype(int).tolist()


def summarise(env: envs.Env, roll, letters: list[str], episodes: int, episode_length: int,
              detail: bool = False) -> dict:
    """{letter: stats} of a host Rollout [len(letters) * episodes, T] in (task, episode) order. detail adds
    the per-episode returns, the per-step errors (Fig. 9) and their histograms (Fig. 8)."""
    out = {}
    for i, letter in enumerate(letters):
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
            "description": env.test_tasks(episode_length)[letter][0],
        }
        if detail:
            e_pre, e_post, w = (np.asarray(x[sl], np.float64) for x in (roll.err_pre, roll.err_post, roll.err_valid))
            out[letter].update(returns=[float(r) for r in ret], err_pre_t=_masked_per_step(e_pre, w),
                               err_post_t=_masked_per_step(e_post, w), hist_pre=_histogram(e_pre, w),
                               hist_post=_histogram(e_post, w))
    return out


def evaluate(env: envs.Env, learner, planner_cfg: planners.PlannerConfig, M: int, K: int, params, norm,
             letters: list[str], episodes: int, key, episode_length: int, compiler_options: dict | None = None,
             detail: bool = False, explore: bool = False) -> dict:
    """Every (task, episode) pair in one vmapped call; {letter: stats} and "_seconds"."""
    return make_evaluator(env, learner, planner_cfg, M, K, letters, episodes, episode_length, False, compiler_options,
                          detail)(key, params, norm, explore)


def evaluate_seeds(env: envs.Env, learner, planner_cfg: planners.PlannerConfig, M: int, K: int, params, norm,
                   letters: list[str], episodes: int, keys, episode_length: int, compiler_options: dict | None = None,
                   detail: bool = False, explore: bool = False) -> list[dict]:
    """`evaluate` for every seed of a seed batch (params, norm, keys with a leading [S] axis) in one
    compiled program: a list of S {letter: stats} dicts, each with "_seconds" (the whole program's)."""
    return make_evaluator(env, learner, planner_cfg, M, K, letters, episodes, episode_length, True, compiler_options,
                          detail)(keys, params, norm, explore)


def format_table(title: str, results: dict) -> str:
    """The results of `evaluate` as a text table under `title`."""
    rows = [title, f"{'task':<5}{'return':>12}{'+-':>9}{'K-err pre':>12}{'K-err post':>12}  description"]
    for letter, r in results.items():
        if letter.startswith("_"):
            continue
        rows.append(
            f"({letter})  {r['return_mean']:12.2f}{r['return_std']:9.2f}{r['err_pre']:12.4f}{r['err_post']:12.4f}  {r['description']}"
        )
    return "\n".join(rows)


__all__ = ["HIST_EDGES", "evaluate", "evaluate_seeds", "format_table", "make_evaluator", "make_rollouts",
           "resolve_tasks", "rollouts", "run_tasks", "summarise"]
