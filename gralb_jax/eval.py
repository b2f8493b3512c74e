"""Evaluation: Algorithm 2 on named test tasks with the test-time planner (n_A, H of Tables 3-4).

`python -m gralb_jax.eval --checkpoint DIR [--tasks b,c] [--episodes N]` prints a table of return
per task and the K-step model error before and after adaptation, and writes it as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp

from gralb_jax import envs, online, runtime
from gralb_jax.configs import apply_overrides, parse_overrides
from gralb_jax.errors import GralbError

# Fields that change only the test-time procedure (planner, adaptation window and step) or how it is
# compiled, not the model.
EVAL_FIELDS = {"planner", "test_num_samples", "test_horizon", "mppi_temperature", "mppi_temperature_scale", "mppi_noise_std", "mppi_iterations", "planner_unroll",
               "planner_rollout",
               "M", "K", "inner_lr", "eval_episodes", "eval_episode_length", "matmul_precision", "model_dtype",
               "cuda_graph_loops"}


def resolve_tasks(env, spec: str, episode_length: int) -> list[str]:
    available = env.test_tasks(episode_length)
    letters = [s.strip() for s in spec.split(",") if s.strip()] if spec else sorted(available)
    for letter in letters:
        envs.test_task(env, letter, episode_length)  # raises a clear error for unknown letters
    return letters


def run_tasks(cfg, env, learner, params, norm, tasks: list, key, episode_length: int, test_planner: bool = True):
    """Algorithm 2 on every task of `tasks` (one episode each) in one vmapped call; the Rollout, on
    the host, with leaves [len(tasks), T, ...]."""
    from gralb_jax.meta_train import planner_config

    batch = jax.tree.map(lambda *xs: jnp.stack(xs), *tasks)
    rollout = jax.jit(online.make_batched_rollout(env, learner, planner_config(cfg, test=test_planner), cfg.M, cfg.K,
                                                  episode_length))
    args = (jax.random.split(key, len(tasks)), params, norm, batch, jnp.bool_(False))
    compiled = rollout.lower(*args).compile(compiler_options=runtime.compiler_options(cfg))
    return jax.device_get(compiled(*args))


def evaluate(cfg, env, learner, params, norm, letters, episodes: int, key, episode_length: int | None = None):
    """Run every (task, episode) pair in one vmapped call; returns {letter: stats}."""
    T = episode_length or cfg.eval_episode_length or cfg.episode_length
    tasks = [envs.test_task(env, letter, T) for letter in letters for _ in range(episodes)]
    t0 = time.perf_counter()
    roll = run_tasks(cfg, env, learner, params, norm, tasks, key, T)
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


def format_table(cfg, results: dict) -> str:
    rows = [f"evaluation: env={cfg.env} algo={cfg.algo} preset={cfg.preset}",
            f"{'task':<5}{'return':>12}{'+-':>9}{'K-err pre':>12}{'K-err post':>12}  description"]
    for letter, r in results.items():
        if letter.startswith("_"):
            continue
        rows.append(
            f"({letter})  {r['return_mean']:12.2f}{r['return_std']:9.2f}{r['err_pre']:12.4f}{r['err_post']:12.4f}  {r['description']}"
        )
    return "\n".join(rows)


def load(checkpoint: str):
    """(cfg, env, learner, TrainState) from a workdir, its checkpoints/ folder or a step folder."""
    from gralb_jax import checkpoint as ckpt
    from gralb_jax.configs import Config
    path = os.path.abspath(checkpoint)
    step = None
    if os.path.basename(path).isdigit() and os.path.basename(os.path.dirname(path)) == "checkpoints":
        step, path = int(os.path.basename(path)), os.path.dirname(os.path.dirname(path))
    elif os.path.basename(path) == "checkpoints":
        path = os.path.dirname(path)
    if not os.path.exists(path):
        raise GralbError(f"checkpoint {checkpoint!r} does not exist")
    _, meta = ckpt.read_meta(path, step)
    try:
        cfg = Config.from_dict(meta["config"])
    except (TypeError, GralbError) as e:
        raise GralbError(f"corrupt checkpoint {checkpoint}: bad config ({e})") from None
    from gralb_jax.train import build

    env, learner, trainer = build(cfg, num_paths=meta.get("dataset_paths"))
    abstract = jax.eval_shape(trainer.init, jax.random.PRNGKey(0))
    _, state, _ = ckpt.restore(path, abstract, step)
    return cfg, env, learner, state


def main(argv=None):
    from gralb_jax import runtime

    p = argparse.ArgumentParser(prog="python -m gralb_jax.eval", description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True, help="training workdir (or its checkpoints/ or checkpoints/N)")
    p.add_argument("--tasks", default="", help="comma-separated test task letters (default: all of the env)")
    p.add_argument("--episodes", type=int, default=None, help="episodes per task (default: config's eval_episodes)")
    p.add_argument("--episode-length", type=int, default=None, help="steps per episode (default: training T)")
    p.add_argument("--algo", default=None, help="evaluate an MB checkpoint as MB+DE (mbde) or vice versa")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", default=None, help="JSON output path (default: <workdir>/eval.json)")
    p.add_argument("overrides", nargs="*", help=f"test-time config overrides, field=value, of {sorted(EVAL_FIELDS)}")
    args = p.parse_args(argv)
    runtime.setup()
    if args.episodes is not None and args.episodes < 1:
        raise GralbError("--episodes must be at least 1")
    cfg, env, learner, state = load(args.checkpoint)
    if not hasattr(env, "test_tasks"):
        raise GralbError(f"{cfg.env} is evaluated on its simulated robot: python -m gralb_jax.robot.evaluate "
                         f"--grbal {args.checkpoint} [--mb MB_CHECKPOINT]")
    overrides = parse_overrides(args.overrides)
    bad = sorted(set(overrides) - EVAL_FIELDS)
    if bad:
        raise GralbError(f"eval cannot override {bad}: only test-time fields {sorted(EVAL_FIELDS)}")
    cfg = apply_overrides(cfg, overrides)
    if cfg.matmul_precision != "default":  # the trained (or overridden) precision, before anything is traced
        jax.config.update("jax_default_matmul_precision", cfg.matmul_precision)
    if args.algo and args.algo != cfg.algo:
        # MB and MB+DE share training; they differ only in the test-time update.
        if {args.algo, cfg.algo} != {"mb", "mbde"}:
            raise GralbError(f"--algo {args.algo} cannot evaluate a {cfg.algo} checkpoint (only mb <-> mbde)")
        cfg = cfg.replace(algo=args.algo)
    if args.algo or "model_dtype" in overrides:
        from gralb_jax.update_rules import make_learner

        learner = make_learner(cfg, env.observation_size, env.action_size)
    T = args.episode_length or cfg.eval_episode_length or cfg.episode_length
    if T < cfg.M + cfg.K + 1:
        raise GralbError(f"--episode-length must exceed M + K = {cfg.M + cfg.K}")
    letters = resolve_tasks(env, args.tasks, T)
    episodes = args.episodes or cfg.eval_episodes
    res = evaluate(cfg, env, learner, state.params, state.norm, letters, episodes, jax.random.PRNGKey(args.seed), T)
    print(format_table(cfg, res))
    out = args.out or os.path.join(_workdir_of(args.checkpoint), f"eval_{cfg.algo}.json" if args.algo else "eval.json")
    with open(out, "w") as f:
        json.dump({"config": cfg.to_dict(), "results": res}, f, indent=1)
    print(f"wrote {out}")


def _workdir_of(checkpoint: str) -> str:
    path = os.path.abspath(checkpoint)
    while os.path.basename(path).isdigit() or os.path.basename(path) == "checkpoints":
        path = os.path.dirname(path)
    return path


__all__ = ["evaluate", "format_table", "load", "main"]

if __name__ == "__main__":
    from gralb_jax.runtime import run_cli

    run_cli(main)
