"""The paper's experiments as one resumable grid of cells, each cell one (env, algorithm) with all its
seeds trained in one compiled program.

    python -m experiments.reproduce --preset small --seeds 3 [--envs a,b] [--algos grbal,mb] [--out DIR] [--jobs N]

Cells (one results file each, `DIR/<env>__<cell>.json`):
  random             uniform random actions on the test tasks: the 0 anchor of Fig. 4's normalisation
  grbal, rebal, mb   Algorithm 1 with the preset, evaluated on every test task after every iteration
                     (Fig. 3) and at the end (Figs. 4, 8, 9)
  mbde               MB+DE: the mb cell's models with the test-time gradient step, written by the mb cell
  mb_oracle_<task>   MB trained on that test task alone (its switching schedule included) with three times
                     MB's data per iteration (num_envs x 3): the 1 anchor of Fig. 4 for that task
  fig7_<range>       arm_force only: GrBAL with training forces g ~ U(range), the same amount of data
  trpo               TRPO with the model-based runs' data (budget=low_data: MB's env steps; Fig. 4's row)
  trpo_converged     TRPO with the converged budget (two days of experience at paper size; Fig. 3's dotted line)
  maml               MAML-RL with the converged budget (Fig. 3's dotted line); its test episodes follow the
                     inner step on one adaptation rollout per episode (evaluation.make_policy_evaluator)
  ppo                brax's PPO with the converged budget (Fig. 3's dotted line)

A cell whose results file exists is skipped; a cell whose training stopped resumes from its checkpoints
(`DIR/runs/<env>__<cell>/`), so a grid fills piece by piece, on different machines and days. Per-iteration
evaluations run from the driver's hook on the state just checkpointed, with `--iteration-episodes`
episodes per task and seed (0: none, no Fig. 3 curve); their time is counted apart from training. `--jobs N`
runs N cells at once, each in its own process (XLA uses one CPU core per process here).
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import time
from importlib import metadata

import jax

from experiments import workers
from gralb_jax import checkpoint as ckpt
from gralb_jax import envs, evaluation, experiment, runtime
from gralb_jax.configs import MODEL_FREE, PRESETS, get_config, steps_per_iteration
from gralb_jax.driver import train
from gralb_jax.errors import GralbError

GRID_ENVS = ("hc_disabled", "ant_crippled", "arm_force", "hc_pier", "hc_slope")
ALGO_CELLS = ("random", "mb", "mbde", "grbal", "rebal", "oracle", "fig7", "trpo", "trpo_converged", "maml", "ppo")
MODEL_FREE_CELLS = {"trpo": ("trpo", "low_data"), "trpo_converged": ("trpo", "converged"), "maml": ("maml", "converged"),
                    "ppo": ("ppo", "converged")}
# Model-free cells run many cheap iterations: their test return is measured at about this many points.
CURVE_POINTS = 10
# Fig. 7's training force ranges of g (the object's weight is m g): none, narrow, the training range, wide.
FIG7_RANGES = {"none": (0.0, 0.0), "narrow": (0.5, 1.0), "train": (0.1, 2.0), "wide": (0.0, 6.0)}
ORACLE_DATA = 3  # the oracle's data per iteration, in multiples of MB's
PACKAGES = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "flax", "optax", "orbax-checkpoint", "brax")


def cells_of(env_name: str, algos) -> list[str]:
    """The cells of an env, in the order they run: the anchors and baselines first."""
    env = envs.make(env_name)
    out = []
    for a in ALGO_CELLS:
        if a not in algos:
            continue
        if a == "oracle":
            out += [f"mb_oracle_{letter}" for letter in sorted(env.test_tasks(100))]
        elif a == "fig7":
            out += [f"fig7_{r}" for r in FIG7_RANGES] if env_name == "arm_force" else []
        elif a == "mbde":
            out += [] if "mb" in algos else ["mbde"]  # written by the mb cell
        else:
            out.append(a)
    return out


def cell_files(cell: str) -> list[str]:
    return ["mb", "mbde"] if cell in ("mb", "mbde") else [cell]


def cell_config(env_name: str, cell: str, preset: str, seeds: int, seed: int, eval_episodes: int | None):
    """The Config of a cell (the mbde and random cells train as mb)."""
    if cell in MODEL_FREE_CELLS:
        algo, budget = MODEL_FREE_CELLS[cell]
        over = dict(num_seeds=seeds, seed=seed, budget=budget, **({"eval_episodes": eval_episodes} if eval_episodes else {}))
        return get_config(env_name, algo, preset, **over)
    algo = "grbal" if cell.startswith("fig7_") else "mb" if cell in ("mbde", "random") or cell.startswith("mb_") \
        else cell
    over = dict(num_seeds=seeds, seed=seed, split_timing=True)
    if eval_episodes:
        over["eval_episodes"] = eval_episodes
    cfg = get_config(env_name, algo, preset, **over)
    if cell.startswith("mb_oracle_"):
        cfg = cfg.replace(train_task=cell[len("mb_oracle_"):], num_envs=ORACLE_DATA * cfg.num_envs)
    elif cell.startswith("fig7_"):
        cfg = cfg.replace(train_force_range=FIG7_RANGES[cell[len("fig7_"):]])
    return cfg


def _versions() -> dict:
    out = {"python": platform.python_version()}
    for p in PACKAGES:
        try:
            out[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            out[p] = None
    return out


def _per_seed(exp, results) -> list[dict]:
    return [{"seed": s, "tasks": {k: v for k, v in r.items() if not k.startswith("_")}}
            for s, r in zip(exp.seeds, results, strict=True)]


def _header(exp, cell: str) -> dict:
    cfg = exp.cfg
    return {"cell": cell, "env": cfg.env, "algo": cfg.algo if cell != "mbde" else "mbde", "preset": cfg.preset,
            "oracle_task": cfg.train_task or None, "train_force_range": list(cfg.train_force_range) or None,
            "seeds": list(exp.seeds), "config": cfg.to_dict(), "card": jax.devices()[0].device_kind,
            "devices": jax.device_count(), "versions": _versions(), "date": datetime.date.today().isoformat(),
            "dt": exp.env.dt, "env_steps_per_iteration": steps_per_iteration(cfg)}


def _write(path: str, obj: dict) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f)
    os.replace(tmp, path)  # a kill mid-write never leaves a half file under the real name


def _curve(history: list[dict], key: str, env_steps: int) -> list[dict]:
    keep = ("return", "train_loss_pre", "train_loss_post", "psi_mean", "collect_err_pre_median",
            "collect_err_post_median", "train_steps", "skipped_nonfinite", "dropped_paths", "return_pre", "kl")
    # model-free cells evaluate at CURVE_POINTS iterations only: the curve keeps those
    return [{"iteration": r["iteration"], "env_steps": (r["iteration"] + 1) * env_steps,
             **{k: r[k] for k in keep if k in r}, "test_return": r.get(key, {})} for r in history if key in r]


def _wall(history: list[dict]) -> dict:
    first = history[0] if history else {}
    return {"compile": first.get("compile_collect_s", 0.0) + first.get("compile_train_s", 0.0) + first.get("compile_s", 0.0),
            "collection": sum(r.get("collect_s", 0.0) for r in history),
            "meta_training": sum(r.get("train_s", 0.0) for r in history),
            # one program per iteration (the model-free cells): no collection / training split
            "training": sum(r.get("iteration_s", 0.0) for r in history if "collect_s" not in r),
            "per_iteration_eval": sum(r.get("hook_s", 0.0) for r in history)}


def _history(workdir: str) -> list[dict]:
    """Every iteration's row of a run, from its metrics file (earlier calls of a resumed run too)."""
    path = os.path.join(workdir, "metrics.jsonl")
    if not os.path.exists(path):
        return []
    rows = {}
    for line in open(path):
        if line.strip():
            row = json.loads(line)
            rows[row["iteration"]] = row  # a resumed iteration's row replaces the one of the stopped call
    return [rows[k] for k in sorted(rows)]


def run_random(env_name: str, preset: str, seeds: int, seed: int, eval_episodes: int | None, out: str, log=print):
    cfg = cell_config(env_name, "random", preset, seeds, seed, eval_episodes)
    exp = experiment.build(cfg)
    state = exp.trainer.init(experiment.init_keys(cfg))
    T = experiment.eval_episode_length(cfg)
    letters = evaluation.resolve_tasks(exp.env, "", T)
    t0 = time.perf_counter()
    res = experiment.evaluate(exp, state, letters, cfg.eval_episodes, experiment.init_keys(cfg, offset=1), T,
                              detail=True, explore=True)
    result = {**_header(exp, "random"), "algo": "random", "eval_episodes": cfg.eval_episodes,
              "wall_s": {"final_eval": time.perf_counter() - t0}, "curve": [], "per_seed": _per_seed(exp, res)}
    _write(os.path.join(out, f"{env_name}__random.json"), result)
    log(f"{env_name}__random: " + ", ".join(f"{k} {_mean_return(result, k):.1f}" for k in letters))


def _mean_return(result: dict, letter: str) -> float:
    vals = [s["tasks"][letter]["return_mean"] for s in result["per_seed"] if letter in s["tasks"]]
    return sum(vals) / max(len(vals), 1)


def run_trained(env_name: str, cell: str, preset: str, seeds: int, seed: int, eval_episodes: int | None,
                iteration_episodes: int, out: str, progress: bool, log=print):
    """Train a cell (resuming its checkpoints), evaluate it after every iteration and at the end, write its
    results file(s)."""
    cfg = cell_config(env_name, cell, preset, seeds, seed, eval_episodes)
    name = "mb" if cell == "mbde" else cell
    workdir = os.path.join(out, "runs", f"{env_name}__{name}")
    base = experiment.build(cfg)
    T = experiment.eval_episode_length(cfg)
    letters = [cfg.train_task] if cfg.train_task else evaluation.resolve_tasks(base.env, "", T)
    variants = {"": base}
    if cfg.algo == "mb" and not cfg.train_task:
        variants["mbde"] = experiment.for_test_time(base, "mbde")
    per_iter = {v: experiment.make_evaluator(e, letters, iteration_episodes, T) for v, e in variants.items()} \
        if iteration_episodes else {}
    every = max(1, cfg.num_iterations // CURVE_POINTS) if cfg.algo in MODEL_FREE else 1

    def hook(it, state, exp):
        row = {}
        if not per_iter or ((it + 1) % every and it + 1 != cfg.num_iterations):
            return row
        for v, fn in per_iter.items():
            res = fn(experiment.init_keys(cfg, offset=10_000 + it), state)
            row[f"test_return{'_' + v if v else ''}"] = {k: [r[k]["return_mean"] for r in res] for k in letters}
        return row

    done = bool(ckpt.all_steps(workdir))  # a run stopped before its first checkpoint starts again
    t0 = time.perf_counter()
    state, _, exp = train(cfg, workdir, resume=done, progress=progress, on_iteration=hook)
    train_s = time.perf_counter() - t0
    history = _history(workdir)
    written = []
    for v, e in variants.items():
        t1 = time.perf_counter()
        res = experiment.evaluate(e, state, letters, cfg.eval_episodes, experiment.init_keys(cfg, offset=1), T,
                                  detail=True)
        file_cell = v or ("mb" if cell == "mbde" else cell)
        key = f"test_return{'_' + v if v else ''}"
        result = {**_header(e, file_cell), "algo": e.cfg.algo, "eval_episodes": cfg.eval_episodes,
                  "iteration_episodes": iteration_episodes,
                  "wall_s": {**_wall(history), "final_eval": time.perf_counter() - t1, "process": train_s},
                  "curve": _curve(history, key, steps_per_iteration(cfg)), "per_seed": _per_seed(e, res)}
        if cfg.algo in MODEL_FREE:
            result["budget"] = cfg.budget
        if v == "mbde":
            result["trained_as"] = "mb (the mb cell's models, with the test-time step)"
        path = os.path.join(out, f"{env_name}__{file_cell}.json")
        _write(path, result)
        written.append(path)
        log(f"{env_name}__{file_cell}: " + ", ".join(f"{k} {_mean_return(result, k):.1f}" for k in letters) +
            f"  ({train_s:.0f} s training, {result['wall_s']['final_eval']:.0f} s evaluation)")
    return written


def run_cell(env_name: str, cell: str, preset: str, seeds: int, seed: int, eval_episodes: int | None,
             iteration_episodes: int, out: str, progress: bool, log=print) -> str:
    """One cell of the grid (trained, resumed or the random anchor); returns its name."""
    log(f"== {env_name}__{cell} ({seeds} seeds, {preset})")
    if cell == "random":
        run_random(env_name, preset, seeds, seed, eval_episodes, out, log)
    else:
        run_trained(env_name, cell, preset, seeds, seed, eval_episodes, iteration_episodes, out, progress, log)
    return f"{env_name}__{cell}"


def run_grid(preset: str, seeds: int, env_names, algos, out: str, seed: int = 0, eval_episodes: int | None = None,
             iteration_episodes: int = 1, progress: bool = True, log=print, jobs: int = 1) -> list[str]:
    """Every missing cell of the grid, in order (`jobs` at once, one process each); returns the cells run."""
    os.makedirs(out, exist_ok=True)
    todo = [(env_name, cell) for env_name in env_names for cell in cells_of(env_name, algos)
            if not all(os.path.exists(os.path.join(out, f"{env_name}__{f}.json")) for f in cell_files(cell))]
    progress = progress and jobs == 1  # bars of several processes would interleave
    results = workers.run_jobs([(f"{e}__{c}", run_cell, (e, c, preset, seeds, seed, eval_episodes, iteration_episodes,
                                                         out, progress), {"log": log} if jobs == 1 else {})
                               for e, c in todo], jobs, log)
    return [name for name in (f"{e}__{c}" for e, c in todo) if name in results]


def _names(spec: str, known, what: str) -> list[str]:
    names = [s.strip() for s in spec.split(",") if s.strip()]
    bad = [n for n in names if n not in known]
    if bad or not names:
        raise GralbError(f"unknown {what} {bad or spec!r}; choose from {list(known)}")
    return names


def main(argv=None):
    p = runtime.ArgumentParser(prog="python -m experiments.reproduce", description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="small", help=f"one of {list(PRESETS)}")
    p.add_argument("--seeds", type=int, default=3, help="seeds per cell, trained in one program")
    p.add_argument("--seed", type=int, default=0, help="first seed")
    p.add_argument("--envs", default=",".join(GRID_ENVS))
    p.add_argument("--algos", default=",".join(ALGO_CELLS), help=f"cells to run, of {list(ALGO_CELLS)}")
    p.add_argument("--out", default=None, help="results folder (default: results/<preset>)")
    p.add_argument("--eval-episodes", type=int, default=None, help="final episodes per task and seed (default: preset's)")
    p.add_argument("--iteration-episodes", type=int, default=1, help="episodes per task and seed after each iteration "
                   "(0: no per-iteration evaluation)")
    p.add_argument("--jobs", type=int, default=workers.default_jobs(), help="cells run at once, one process each "
                   "(default: one per core)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.preset not in PRESETS:
        raise GralbError(f"unknown preset {args.preset!r}; choose from {list(PRESETS)}")
    if args.seeds < 1 or args.iteration_episodes < 0 or (args.eval_episodes is not None and args.eval_episodes < 1):
        raise GralbError("--seeds and --eval-episodes must be at least 1 and --iteration-episodes at least 0")
    if args.jobs < 1:
        raise GralbError(f"--jobs must be at least 1, got {args.jobs}")
    env_names = _names(args.envs, envs.SIMULATED_ENVS, "env")
    algos = _names(args.algos, ALGO_CELLS, "cell kind")
    runtime.setup()
    out = args.out or os.path.join("results", args.preset)
    t0 = time.perf_counter()
    ran = run_grid(args.preset, args.seeds, env_names, algos, out, args.seed, args.eval_episodes,
                   args.iteration_episodes, not args.no_progress, jobs=args.jobs)
    print(f"ran {len(ran)} cells in {time.perf_counter() - t0:.0f} s with {args.jobs} job(s); results in {out}")


if __name__ == "__main__":
    runtime.run_cli(main)
