"""Training driver for Algorithm 1 (MB, MB+DE, GrBAL, ReBAL): a Python loop around one compiled
iteration, with a progress bar, an orbax checkpoint after every iteration, `--resume`, and metrics
as JSON lines and TensorBoard events. Ends by evaluating on the env's test tasks.

    python -m gralb_jax.train --env ant_crippled --algo grbal --preset small [field=value ...]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import numpy as np

from gralb_jax import checkpoint as ckpt
from gralb_jax import envs, runtime
from gralb_jax.configs import ALGOS, ENVS, EXECUTION_FIELDS, OFFLINE_ENVS, PRESETS, Config, get_config, parse_overrides
from gralb_jax.errors import GralbError
from gralb_jax.meta_train import Trainer, dataset_capacity
from gralb_jax.update_rules import make_learner


def _host(metrics) -> dict:
    return {k: float(np.asarray(v)) for k, v in jax.device_get(metrics).items()}


def _compile(fn, state, cfg: Config):
    t0 = time.perf_counter()
    compiled = jax.jit(fn, donate_argnums=0).lower(state).compile(compiler_options=runtime.compiler_options(cfg))
    return compiled, time.perf_counter() - t0


def build(cfg: Config, num_paths: int | None = None, collect_sim: bool = False):
    """(env, learner, trainer) for cfg. Offline envs (the millirobot) read cfg.dataset, or only take
    its size `num_paths` (to restore a checkpoint); collect_sim fills an empty dataset folder from the
    simulated robot first."""
    if cfg.env not in OFFLINE_ENVS:
        env = envs.make(cfg.env)
        learner = make_learner(cfg, env.observation_size, env.action_size)
        return env, learner, Trainer(cfg, env, learner)
    from gralb_jax.meta_train import OfflineTrainer
    from gralb_jax.robot import millirobot as mr

    env = mr.MillirobotSpec()
    learner = make_learner(cfg, env.observation_size, env.action_size)
    if num_paths is not None:
        return env, learner, OfflineTrainer(cfg, env, learner, num_paths=num_paths)
    if not cfg.dataset:
        raise GralbError(f"{cfg.env} trains from data: set dataset=FOLDER")
    if collect_sim and not os.path.exists(os.path.join(cfg.dataset, "schema.json")):
        from gralb_jax.robot.collect import collect_sim as collect

        print(f"no dataset in {cfg.dataset}: collecting {cfg.dataset_minutes:g} min per terrain from the simulated robot")
        collect(cfg.dataset, cfg.dataset_minutes)
    obs, act, nxt, info = mr.read_dataset(cfg.dataset, cfg.episode_length)
    print(f"dataset {cfg.dataset}: {info['minutes']:.1f} min, {info['chunks']} chunks of {cfg.episode_length}, "
          f"{info['per_condition']}")
    return env, learner, OfflineTrainer(cfg, env, learner, (obs, act, nxt))


def _restore_extended(workdir, step, saved: Config, state):
    """Restore checkpoint `step` onto this run's devices; a run resumed with more iterations than it was
    started with gets its dataset grown to the new capacity (num_iterations x num_envs paths)."""
    target = state
    old_cap = dataset_capacity(saved)
    grow = saved.env not in OFFLINE_ENVS and old_cap != state.data.capacity
    if grow:
        def saved_shape(x):
            return jax.ShapeDtypeStruct((old_cap, *x.shape[1:]), x.dtype, sharding=x.sharding)

        d = state.data
        target = state.replace(data=d.replace(obs=saved_shape(d.obs), act=saved_shape(d.act),
                                              next_obs=saved_shape(d.next_obs)))
    start, restored, _ = ckpt.restore(workdir, target, step)
    if grow:
        new, got = state.data, restored.data
        n = got.capacity
        data = new.replace(obs=new.obs.at[:n].set(got.obs), act=new.act.at[:n].set(got.act),
                           next_obs=new.next_obs.at[:n].set(got.next_obs), num_paths=got.num_paths)
        restored = restored.replace(data=data)
    return start, restored


def train(cfg: Config, workdir: str, resume: bool = False, progress: bool = True, log_fn=None, stop_after=None,
          time_budget_s: float | None = None, collect_sim: bool = False):
    """Run Algorithm 1 under cfg in workdir; returns (final TrainState, per-iteration metrics, (env, learner)).

    stop_after: end after this many iterations of this call (as if killed after a checkpoint).
    time_budget_s: start no iteration that would end past this many seconds of the loop (a shortened
      run; every finished iteration is checkpointed and `--resume` continues it).
    """
    from tensorboardX import SummaryWriter
    from tqdm import tqdm

    env, learner, trainer = build(cfg, collect_sim=collect_sim)
    os.makedirs(workdir, exist_ok=True)
    mngr = ckpt.manager(workdir)
    state = trainer.init(jax.random.PRNGKey(cfg.seed))
    start = 0
    if resume:
        step, meta = ckpt.read_meta(workdir)
        try:
            saved = Config.from_dict(meta["config"])
        except (TypeError, GralbError) as e:
            raise GralbError(f"corrupt checkpoint {workdir}: bad config ({e})") from None
        if saved.replace(num_iterations=cfg.num_iterations, **{f: getattr(cfg, f) for f in EXECUTION_FIELDS}) != cfg:
            diff = {k: (v, getattr(cfg, k)) for k, v in saved.to_dict().items() if cfg.to_dict()[k] != v}
            raise GralbError(f"--resume with a config that differs from the checkpoint's: {diff}")
        if cfg.num_iterations < step:
            raise GralbError(f"--resume with num_iterations={cfg.num_iterations}: the checkpoint in {workdir} has "
                             f"already run {step} iterations")
        start, state = _restore_extended(workdir, step, saved, state)
    elif mngr.all_steps():
        raise GralbError(f"{workdir} already holds checkpoints; pass --resume or choose another --workdir")

    # Offline envs have no collection to time apart.
    split = cfg.split_timing and cfg.env not in OFFLINE_ENVS
    if split:
        collect, c1 = _compile(trainer.collect, state, cfg)
        abstract = jax.eval_shape(trainer.collect, state)[0]
        meta_train, c2 = _compile(trainer.meta_train, abstract, cfg)
        compile_s = {"compile_collect_s": c1, "compile_train_s": c2}
    else:
        iteration, c = _compile(trainer.iteration, state, cfg)
        compile_s = {"compile_s": c}

    history = []
    writer = SummaryWriter(os.path.join(workdir, "tb"))
    end = cfg.num_iterations if stop_after is None else min(cfg.num_iterations, start + stop_after)
    bar = tqdm(range(start, end), initial=start, total=cfg.num_iterations, disable=not progress,
               desc=f"{cfg.env}/{cfg.algo}")
    loop_start = time.perf_counter()
    with open(os.path.join(workdir, "metrics.jsonl"), "a") as log:
        for it in bar:
            t0 = time.perf_counter()
            if time_budget_s is not None and history:
                if t0 - loop_start + history[-1]["iteration_s"] > time_budget_s:
                    print(f"time budget of {time_budget_s:.0f} s reached after {it} iterations")
                    break
            if split:
                state, m1 = collect(state)
                jax.block_until_ready(state)
                t1 = time.perf_counter()
                state, m2 = meta_train(state)
                metrics = _host({**m1, **m2})
                t2 = time.perf_counter()
                timing = {"collect_s": t1 - t0, "train_s": t2 - t1, "iteration_s": t2 - t0}
            else:
                state, metrics = iteration(state)
                metrics = _host(metrics)
                timing = {"iteration_s": time.perf_counter() - t0}
            row = {"iteration": it, **metrics, **timing, **(compile_s if it == start else {})}
            ckpt.save(mngr, it + 1, state, cfg.to_dict(), {"metrics": row, **trainer.checkpoint_extra})
            log.write(json.dumps(row) + "\n")
            log.flush()
            for k, v in row.items():
                writer.add_scalar(k, v, it)
            writer.flush()
            history.append(row)
            bar.set_postfix(ret=f"{metrics.get('return', float('nan')):.1f}", pre=f"{metrics['train_loss_pre']:.3f}",
                            post=f"{metrics['train_loss_post']:.3f}")
            if log_fn:
                log_fn(row)
    writer.close()
    return state, history, (env, learner)


def main(argv=None):
    from gralb_jax.eval import evaluate, format_table, resolve_tasks

    p = argparse.ArgumentParser(prog="python -m gralb_jax.train", description=__doc__.splitlines()[0])
    p.add_argument("--env", default="hc_disabled", help=f"one of {list(ENVS)}")
    p.add_argument("--algo", default="grbal", help=f"one of {list(ALGOS)}")
    p.add_argument("--preset", default="small", help=f"one of {list(PRESETS)}")
    p.add_argument("--workdir", default=None, help="default: runs/<env>_<algo>_<preset>_s<seed>")
    p.add_argument("--resume", action="store_true", help="continue from the latest checkpoint in --workdir")
    p.add_argument("--no-eval", action="store_true", help="skip the final evaluation")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--time-budget", type=float, default=None, help="seconds; stop starting new iterations after it")
    p.add_argument("--collect-sim", action="store_true",
                   help="offline envs: if the dataset folder is empty, collect it from the simulated robot first")
    p.add_argument("overrides", nargs="*", help="config overrides, field=value")
    args = p.parse_args(argv)
    cfg = get_config(args.env, args.algo, args.preset, **parse_overrides(args.overrides))
    runtime.setup(cfg.matmul_precision)
    workdir = args.workdir or os.path.join("runs", f"{cfg.env}_{cfg.algo}_{cfg.preset}_s{cfg.seed}")
    print(f"training {cfg.algo} on {cfg.env} ({cfg.preset}) in {workdir} on {jax.devices()[0].device_kind}")
    state, history, (env, learner) = train(cfg, workdir, resume=args.resume, progress=not args.no_progress,
                                           time_budget_s=args.time_budget, collect_sim=args.collect_sim)
    for row in history:
        print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()}))
    if args.no_eval:
        return
    if cfg.env in OFFLINE_ENVS:
        print(f"evaluate on the simulated robot: python -m gralb_jax.robot.evaluate --grbal {workdir} --mb MB_WORKDIR")
        return
    T = cfg.eval_episode_length or cfg.episode_length
    letters = resolve_tasks(env, cfg.eval_tasks, T)
    res = evaluate(cfg, env, learner, state.params, state.norm, letters, cfg.eval_episodes, jax.random.PRNGKey(cfg.seed + 1), T)
    print(format_table(cfg, res))
    with open(os.path.join(workdir, "eval.json"), "w") as f:
        json.dump({"config": cfg.to_dict(), "results": res}, f, indent=1)


if __name__ == "__main__":
    from gralb_jax.runtime import run_cli

    run_cli(main)
