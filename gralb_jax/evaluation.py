"""Evaluation on the paper's test tasks: Algorithm 2 with the test-time planner (n_A, H of Tables 3-5)
on every (task, episode) pair in one vmapped program, summarised per task as the return and the K-step
model error before and after adaptation."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp

from gralb_jax import envs, online, planners


def resolve_tasks(env: envs.Env, spec: str, episode_length: int) -> list[str]:
    """Test task letters of `spec` ("b,c"; empty: every test task of the env), each checked."""
    available = env.test_tasks(episode_length)
    letters = [s.strip() for s in spec.split(",") if s.strip()] if spec else sorted(available)
    for letter in letters:
        envs.test_task(env, letter, episode_length)  # raises a clear error for unknown letters
    return letters


def run_tasks(env: envs.Env, learner, planner_cfg: planners.PlannerConfig, M: int, K: int, params, norm,
              tasks: list, key, episode_length: int, compiler_options: dict | None = None):
    """Algorithm 2 on every task of `tasks` (one episode each) in one vmapped call; the Rollout, on
    the host, with leaves [len(tasks), T, ...]."""
    batch = jax.tree.map(lambda *xs: jnp.stack(xs), *tasks)
    rollout = jax.jit(online.make_batched_rollout(env, learner, planner_cfg, M, K, episode_length))
    args = (jax.random.split(key, len(tasks)), params, norm, batch, jnp.bool_(False))
    compiled = rollout.lower(*args).compile(compiler_options=compiler_options or {})
    return jax.device_get(compiled(*args))


def evaluate(env: envs.Env, learner, planner_cfg: planners.PlannerConfig, M: int, K: int, params, norm,
             letters: list[str], episodes: int, key, episode_length: int, compiler_options: dict | None = None) -> dict:
    """Every (task, episode) pair in one vmapped call; {letter: stats} and "_seconds"."""
    T = episode_length
    tasks = [envs.test_task(env, letter, T) for letter in letters for _ in range(episodes)]
    t0 = time.perf_counter()
    roll = run_tasks(env, learner, planner_cfg, M, K, params, norm, tasks, key, T, compiler_options)
    seconds = time.perf_counter() - t0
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
            "episode_length": T,
            "description": env.test_tasks(T)[letter][0],
        }
    out["_seconds"] = seconds
    return out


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


__all__ = ["evaluate", "format_table", "resolve_tasks", "run_tasks"]
