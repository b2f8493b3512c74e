"""A policy's evaluation on test tasks (the model-free baselines: TRPO, MAML-RL, PPO): every (seed, task,
episode) in one program, each episode acting with the policy's mean action, summarised per task."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from gralb_jax import dataset as ds_lib
from gralb_jax import envs
from gralb_jax import policy_gradient as pg
from gralb_jax.numerics import over_seeds, per_seed
from gralb_jax.programs import Program
from gralb_jax.test_tasks import task_table


def make_policy_evaluator(env: envs.Env, policy, letters, episodes: int, episode_length: int,
                          compiler_options: dict | None = None, detail: bool = False, prepare=None):
    """`evaluate_fn(keys, params, obs_norm)`: a policy's results on test tasks (or a `task_table`) for every
    seed (keys [S, 2], params and obs_norm with a leading [S] axis), in the form of `evaluate`'s, from one
    program compiled once. Each episode acts with the policy's mean action.

    prepare(key, params, obs_norm, task) -> (params, return_pre): what the algorithm does on the task before
    the episode (MAML-RL: rollouts and its inner step; "return_pre_mean" is their return); None acts with
    the trained params. `evaluate_fn.with_detail(d)` is the same evaluator with detail d, on the same compiled
    program."""
    T = episode_length
    table = letters if isinstance(letters, dict) else task_table(env, letters, T)
    tasks = [task for _, task in table.values() for _ in range(episodes)]
    batch = jax.tree.map(lambda *xs: jnp.stack(xs), *tasks)
    rollout = pg.make_batched_policy_rollout(env, policy, T, params_axis=None if prepare is None else 0)
    n = len(tasks)

    def program(key, params, obs_norm):
        pairs = jax.vmap(jax.random.split)(jax.random.split(key, n))  # [n, 2]: each episode's two keys
        key_adapt, key_eval = pairs[:, 0], pairs[:, 1]
        if prepare is None:
            ret_pre = jnp.full((n,), jnp.nan, jnp.float32)
        else:
            params, ret_pre = jax.vmap(prepare, in_axes=(0, None, None, 0))(key_adapt, params, obs_norm, batch)
        return rollout(key_eval, params, obs_norm, batch, True), ret_pre

    compiled = Program(over_seeds(program), compiler_options)

    def with_detail(detail: bool):
        """The evaluator with or without detail, on the same program (detail is what the host keeps)."""

        def evaluate_fn(keys, params, obs_norm):
            t0 = time.perf_counter()
            paths, ret_pre = jax.device_get(compiled(keys, params, obs_norm))
            seconds = time.perf_counter() - t0
            return [{**summarise_paths(env, per_seed(paths, s), ret_pre[s], table, episodes, T, detail),
                     "_seconds": seconds} for s in range(paths.reward.shape[0])]

        evaluate_fn.precompile = compiled.precompile
        evaluate_fn.with_detail = with_detail
        return evaluate_fn

    return with_detail(detail)


def policy_evaluate(fn):
    """`evaluate(keys, state, explore=False)` of a `make_policy_evaluator` fn on a policy state (params,
    obs_norm), with its `precompile(keys, state)`; a policy has no random-action anchor, explore is unused."""
    def evaluate(keys, state, explore=False):
        return fn(keys, state.params, state.obs_norm)

    evaluate.precompile = lambda keys, state, explore=False: fn.precompile(keys, state.params, state.obs_norm)
    evaluate.with_detail = lambda detail: policy_evaluate(fn.with_detail(detail))
    return evaluate


def summarise_paths(env: envs.Env, paths, ret_pre, tasks: dict, episodes: int, episode_length: int,
                    detail: bool = False) -> dict:
    """{name: stats} of host policy Paths [len(tasks) * episodes, T] in (task, episode) order."""
    out = {}
    for i, letter in enumerate(tasks):
        sl = slice(i * episodes, (i + 1) * episodes)
        ret = paths.reward[sl].sum(axis=-1)
        nxt = np.concatenate([paths.obs[sl][:, 1:], paths.obs[sl][:, -1:]], axis=1)
        out[letter] = {
            "return_mean": float(ret.mean()), "return_std": float(ret.std()), "episodes": episodes,
            "episode_length": episode_length, "description": tasks[letter][0],
            "failed_episodes": int(np.asarray(env.failed(paths.obs[sl])).any(axis=-1).sum()),
            "diverged_episodes": int((~np.asarray(ds_lib.finite_paths(
                paths.obs[sl], paths.act[sl], nxt, None if paths.diverged is None else paths.diverged[sl]))).sum()),
        }
        pre = np.asarray(ret_pre)[sl]
        if np.all(np.isfinite(pre)):
            out[letter]["return_pre_mean"] = float(pre.mean())
        if detail:
            out[letter]["returns"] = [float(r) for r in ret]
    return out


__all__ = ["make_policy_evaluator", "policy_evaluate", "summarise_paths"]
