"""The paper's experiments as one resumable grid of cells, each cell one (env, algorithm) with all its
seeds trained in one compiled program.

    python -m experiments.reproduce --preset small --seeds 3 [--envs a,b] [--algos grbal,mb] [--out DIR] [--jobs N]

Cells (one results file each, `DIR/<env>__<cell>.json`): `experiments.cells` lists them.

A cell whose results file exists is skipped; a cell whose training stopped resumes from its checkpoints
(`DIR/runs/<env>__<cell>/`), so a grid fills piece by piece, on different machines and days. Per-iteration
evaluations run from the driver's hook on the state just checkpointed, with `--iteration-episodes`
episodes per task and seed (0: none, no Fig. 3 curve); their time is counted apart from training. `--jobs N`
runs N cells at once, each in its own process (XLA uses one CPU core per process here).

Over several processes (hosts, or GPUs of a node: `--distributed`, under SLURM's `srun` or
`python -m gralb_jax.launch`), the cells are split: process i of n runs the i-th, (i+n)-th, ... cell of the
grid as asked (done or not, so that processes that start at different times never share a cell), each on its
own devices, and writes only those cells' files.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import platform
import time
from importlib import metadata

import jax

from experiments import workers
from experiments.cells import GRID_ENVS, KINDS, Cell, cells_of, content_digest
from gralb_jax import checkpoint as ckpt
from gralb_jax import distributed, envs, experiment, runtime, test_tasks
from gralb_jax.algorithms.model_based import evaluation as model_evaluation
from gralb_jax.configs import MODEL_FREE, PRESETS, Config
from gralb_jax.driver import train
from gralb_jax.errors import GralbError

# Model-free cells run many cheap iterations: their test return is measured at about this many points.
CURVE_POINTS = 10
PACKAGES = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "flax", "optax", "orbax-checkpoint", "brax")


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


# The results file's format; a file is trusted only with this version and its config's digest (`usable`).
SCHEMA = 2


def config_digest(cfg) -> str:
    """SHA-256 of a config's canonical JSON: what a results file was computed under."""
    return hashlib.sha256(json.dumps(cfg.to_dict(), sort_keys=True).encode()).hexdigest()


def expected_config(cell: Cell, preset: str, seeds: int, seed: int, eval_episodes: int | None = None):
    """The config a results file of `cell` is computed under (MB+DE's: the mb run's, evaluated as mbde)."""
    cfg = cell.config(preset, seeds, seed, eval_episodes)
    return cfg.replace(algo="mbde") if cell.kind == "mbde" else cfg


def usable(path: str, want) -> str | None:
    """None where the results file at path can be trusted for config `want`, else why not. A file written before
    results carried a schema is trusted where its own config is `want` (and is stamped with the schema and
    digest then)."""
    if not os.path.exists(path):
        return "missing"
    try:
        with open(path) as f:
            r = json.load(f)
    except (OSError, ValueError) as e:
        return f"unreadable ({e.__class__.__name__})"
    if not isinstance(r, dict) or "config" not in r or "per_seed" not in r:
        return "not a results file"
    if r.get("schema") is None:
        try:
            same = Config.from_dict(r["config"]) == want
        except GralbError:
            same = False
        if not same:
            return "written before results carried a schema, under another config"
        write_results(path, {**r, "schema": SCHEMA, "config_digest": config_digest(want)})
        return None
    if r["schema"] != SCHEMA:
        return f"schema {r['schema']}, not {SCHEMA}"
    if "content_digest" in r and r["content_digest"] != content_digest(r):
        return "its content does not match its digest (edited after it was written)"
    if r.get("config_digest") != config_digest(want):
        return "computed under another config (preset, seeds or settings)"
    return None


def _header(exp, cell: Cell) -> dict:
    cfg = exp.cfg
    return {"schema": SCHEMA, "config_digest": config_digest(cfg), "cell": cell.name, "env": cfg.env, "algo": cell.algo if cell.kind == "mbde" else cfg.algo,
            "preset": cfg.preset, "oracle_task": (cfg.data.train_task or None) if cfg.data else None,
            "train_force_range": (list(cfg.data.train_force_range) or None) if cfg.data else None, "seeds": list(exp.seeds), "config": cfg.to_dict(),
            "card": jax.devices()[0].device_kind, "devices": jax.device_count(), "versions": _versions(),
            "date": datetime.date.today().isoformat(), "code": runtime.code_version(), "dt": exp.env.dt,
            "env_steps_per_iteration": cfg.steps_per_iteration, **task_levels(exp.env)}


def task_levels(env) -> dict:
    """{"task_levels": {name: shift level}} of a shift family's test tasks (`envs.ShiftFamily`), else {}."""
    if not isinstance(env, envs.ShiftFamily):
        return {}
    return {"task_levels": {name: env.task_level(name) for name in env.test_tasks(100)}}


def save_episodes(path: str, letters, episodes: int, results) -> None:
    """The evaluated episodes of every seed (`evaluation` detail's `_episodes`) as one npz: each field
    [S, len(letters) * episodes, T, ...] in (task, episode) order, with the task of each episode."""
    import numpy as np  # noqa: PLC0415

    arrays = {k: np.stack([r["_episodes"][k] for r in results]) for k in model_evaluation.EPISODE_FIELDS}
    tasks = np.asarray([k for k in letters for _ in range(episodes)])
    tmp = f"{path}.tmp{os.getpid()}.npz"
    np.savez_compressed(tmp, tasks=tasks, **arrays)
    os.replace(tmp, path)


def write_results(path: str, obj: dict) -> None:
    """The results file with its content's digest; a kill mid-write never leaves a half file under the real name."""
    runtime.write_json(path, {**obj, "content_digest": content_digest(obj)}, indent=None)


def _curve(history: list[dict], key: str, env_steps: int) -> list[dict]:
    keep = ("return", "train_loss_pre", "train_loss_post", "psi_mean", "collect_err_pre_median",
            "collect_err_post_median", "train_steps", "skipped_nonfinite", "dropped_paths", "return_pre", "kl")
    # model-free cells evaluate at CURVE_POINTS iterations only: the curve keeps those
    return [{"iteration": r["iteration"], "env_steps": (r["iteration"] + 1) * env_steps,
             **{k: r[k] for k in keep if k in r}, "test_return": r.get(key, {})} for r in history if key in r]


def _wall(history: list[dict]) -> dict:
    first = history[0] if history else {}
    return {"compile": first.get("compile_wall_s", first.get("compile_collect_s", 0.0) + first.get("compile_train_s", 0.0))
            + first.get("compile_s", 0.0),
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


def run_random(cell: Cell, preset: str, seeds: int, seed: int, eval_episodes: int | None, out: str, log=print):
    """The random-policy anchor: uniform random actions on every test task, every seed."""
    cfg = cell.config(preset, seeds, seed, eval_episodes)
    exp = experiment.build(cfg)
    state = exp.trainer.init(experiment.init_keys(cfg))
    T = experiment.eval_episode_length(cfg)
    letters = test_tasks.resolve_tasks(exp.env, "", T)
    t0 = time.perf_counter()
    res = experiment.evaluate(exp, state, letters, cfg.eval.episodes, experiment.init_keys(cfg, offset=1), T,
                              detail=True, explore=True)
    result = {**_header(exp, cell), "algo": "random", "eval_episodes": cfg.eval.episodes,
              "wall_s": {"final_eval": time.perf_counter() - t0}, "curve": [], "per_seed": _per_seed(exp, res)}
    write_results(os.path.join(out, cell.file), result)
    log(f"{cell.id}: " + ", ".join(f"{k} {_mean_return(result, k):.1f}" for k in letters))


def _mean_return(result: dict, letter: str) -> float:
    vals = [s["tasks"][letter]["return_mean"] for s in result["per_seed"] if letter in s["tasks"]]
    return sum(vals) / max(len(vals), 1)


def run_trained(cell: Cell, preset: str, seeds: int, seed: int, eval_episodes: int | None, iteration_episodes: int,
                out: str, progress: bool, log=print):
    """Train a cell (resuming its checkpoints), evaluate it after every iteration and at the end, write its
    results file(s)."""
    cfg = cell.config(preset, seeds, seed, eval_episodes)
    workdir = os.path.join(out, "runs", cell.workdir)
    base = experiment.build(cfg)
    T = experiment.eval_episode_length(cfg)
    oracle = cfg.data.train_task if cfg.data else ""
    letters = [oracle] if oracle else test_tasks.resolve_tasks(base.env, "", T)
    variants = {c: experiment.for_test_time(base, "mbde") if c.kind == "mbde" else base for c in cell.outputs}
    curve_key = {c: "test_return" + ("_mbde" if c.kind == "mbde" else "") for c in variants}
    per_iter = {c: experiment.make_evaluator(e, letters, iteration_episodes, T) for c, e in variants.items()} \
        if iteration_episodes else {}
    every = max(1, cfg.trainer.num_iterations // CURVE_POINTS) if cfg.algo in MODEL_FREE else 1

    def hook(it, state, exp):
        row = {}
        if not per_iter or ((it + 1) % every and it + 1 != cfg.trainer.num_iterations):
            return row
        for c, fn in per_iter.items():
            res = fn(experiment.init_keys(cfg, offset=10_000 + it), state)
            row[curve_key[c]] = {k: [r[k]["return_mean"] for r in res] for k in letters}
        return row

    final = {c: experiment.make_evaluator(e, letters, cfg.eval.episodes, T, detail=True) for c, e in variants.items()}
    keys = experiment.init_keys(cfg, offset=1)

    def precompile(exp, state):
        """The per-iteration evaluations (needed first), then the final ones: compiled beside training."""
        return [fn.precompile(keys, state) for fn in (*per_iter.values(), *final.values())]

    done = bool(ckpt.all_steps(workdir))  # a run stopped before its first checkpoint starts again
    t0 = time.perf_counter()
    state, _, exp = train(cfg, workdir, resume=done, progress=progress, on_iteration=hook, precompile=precompile)
    train_s = time.perf_counter() - t0
    history = _history(workdir)
    written = []
    for c, e in variants.items():
        t1 = time.perf_counter()
        with runtime.phase(f"{c.id}: evaluating on {len(letters)} tasks x {cfg.eval.episodes} episodes x {seeds} "
                           "seeds", progress):
            res = final[c](keys, state)
        result = {**_header(e, c), "algo": e.cfg.algo, "eval_episodes": cfg.eval.episodes,
                  "iteration_episodes": iteration_episodes,
                  "wall_s": {**_wall(history), "final_eval": time.perf_counter() - t1, "process": train_s},
                  "curve": _curve(history, curve_key[c], cfg.steps_per_iteration), "per_seed": _per_seed(e, res)}
        if cfg.algo in MODEL_FREE:
            result["budget"] = cfg.budget
        if c.kind == "mbde":
            result["trained_as"] = "mb (the mb cell's models, with the test-time step)"
        if all("_episodes" in r for r in res):  # the model-based evaluator's (a policy's has none)
            save_episodes(os.path.join(workdir, f"episodes_{c.name}.npz"), letters, cfg.eval.episodes, res)
        path = os.path.join(out, c.file)
        write_results(path, result)
        written.append(path)
        log(f"{c.id}: " + ", ".join(f"{k} {_mean_return(result, k):.1f}" for k in letters) +
            f"  ({train_s:.0f} s training, {result['wall_s']['final_eval']:.0f} s evaluation)")
    return written


def run_cell(cell: Cell, preset: str, seeds: int, seed: int, eval_episodes: int | None, iteration_episodes: int,
             out: str, progress: bool, log=print) -> str:
    """One cell of the grid (trained, resumed or the random anchor); returns its name."""
    log(f"== {cell.id} ({seeds} seeds, {preset})")
    if cell.kind == "random":
        run_random(cell, preset, seeds, seed, eval_episodes, out, log)
    else:
        run_trained(cell, preset, seeds, seed, eval_episodes, iteration_episodes, out, progress, log)
    return cell.id


def split(cells: list, part: tuple[int, int]) -> list:
    """Process i of n's share of `cells`: every n-th from the i-th."""
    i, n = part
    return cells[i::n]


def run_grid(preset: str, seeds: int, env_names, kinds, out: str, seed: int = 0, eval_episodes: int | None = None,
             iteration_episodes: int = 1, progress: bool = True, log=print, jobs: int = 1,
             cells: list[Cell] | None = None, part: tuple[int, int] = (0, 1)) -> list[str]:
    """Every missing cell of the kinds on the envs, in order, or of `cells` in their order (`jobs` at once, one
    process each); returns the cells run. part=(i, n): this is process i of n, which runs its `split` only."""
    os.makedirs(out, exist_ok=True)
    if cells is None:
        cells = [c for env_name in env_names for c in cells_of(env_name, kinds)]
    i, n = part
    cells = split(cells, part)
    # The lock covers the workers too (released last, after they have ended): no rerun while one lives. Each
    # process of a split holds its own, and none starts beside a grid split otherwise.
    others = _other_splits(out, n)
    if others:
        raise GralbError(f"{out} is in use by a grid split {others[0]}: run every process with the same process "
                         f"count (or wait for it to end)")
    name = runtime.FolderLock.NAME if n == 1 else f"{runtime.FolderLock.NAME}.{i}-of-{n}"
    with runtime.FolderLock(out, f"the {preset} grid" + (f", process {i} of {n}" if n > 1 else ""), name=name) as lock:
        return _run_grid(preset, seeds, cells, out, seed, eval_episodes, iteration_episodes, progress, log, jobs,
                         lock.cover)


def _other_splits(out: str, n: int) -> list[str]:
    """The live grid locks of `out` that belong to another split than one over n processes (the plain lock is a
    split over one)."""
    found = []
    for entry in sorted(os.listdir(out)):
        if not entry.startswith(runtime.FolderLock.NAME) or entry.endswith(".tmp"):
            continue
        tail = entry[len(runtime.FolderLock.NAME):]
        count = 1 if tail == "" else int(tail.rsplit("-of-", 1)[1]) if "-of-" in tail else None
        if count is not None and count != n and runtime.FolderLock(out, "", name=entry).held():
            found.append("over 1 process" if count == 1 else f"over {count} processes")
    return found


def parse_cells(spec: str) -> list[Cell]:
    """The cells of "env__name,env__name" (results files' stems), each checked."""
    out = []
    for item in (s.strip() for s in spec.split(",") if s.strip()):
        env, sep, name = item.partition("__")
        if not sep or env not in envs.SIMULATED_ENVS:
            raise GralbError(f"--cells: {item!r} is not <env>__<cell> with env one of {list(envs.SIMULATED_ENVS)}")
        cell = Cell.parse(env, name)
        if cell.kind == "mbde":
            raise GralbError(f"--cells: {item!r} is written by {env}__mb (the same models): name that cell")
        out.append(cell)
    if not out:
        raise GralbError(f"--cells: no cell in {spec!r}")
    return out


def _run_grid(preset, seeds, cells, out, seed, eval_episodes, iteration_episodes, progress, log, jobs,
              on_workers=None):
    todo = []
    for c in cells:
        why = {o.file: usable(os.path.join(out, o.file), expected_config(o, preset, seeds, seed, eval_episodes))
               for o in c.outputs}
        bad = {f: w for f, w in why.items() if w is not None}
        if bad:
            todo.append(c)
            for f, w in bad.items():
                if w != "missing":
                    log(f"{f}: {w}: running {c.id} again")
    # (several processes print their phases and iterations as lines: `runtime.Bar`)
    names = [c.id for c in todo]
    results = workers.run_jobs([(n, run_cell, (c, preset, seeds, seed, eval_episodes, iteration_episodes, out, progress),
                                 {"log": log} if jobs == 1 else {}) for n, c in zip(names, todo, strict=True)], jobs, log,
                                on_workers)
    return [n for n in names if n in results]


def _names(spec: str, known, what: str) -> list[str]:
    names = [s.strip() for s in spec.split(",") if s.strip()]
    bad = [n for n in names if n not in known]
    if bad or not names:
        raise GralbError(f"unknown {what} {bad or spec!r}; choose from {list(known)}")
    return names


def main(argv=None):
    p = runtime.ArgumentParser(prog="python -m experiments.reproduce", description=runtime.summary(__doc__))
    p.add_argument("--preset", default="small", help=f"one of {list(PRESETS)}")
    p.add_argument("--seeds", type=int, default=3, help="seeds per cell, trained in one program")
    p.add_argument("--seed", type=int, default=0, help="first seed")
    p.add_argument("--envs", default=",".join(GRID_ENVS))
    p.add_argument("--algos", default=",".join(KINDS), help=f"kinds of cell to run, of {list(KINDS)}")
    p.add_argument("--cells", default=None, help="cells to run, in this order, as <env>__<cell> (results files' "
                   "stems; instead of --envs and --algos)")
    p.add_argument("--out", default=None, help="results folder (default: results/<preset>)")
    p.add_argument("--eval-episodes", type=int, default=None, help="final episodes per task and seed (default: preset's)")
    p.add_argument("--iteration-episodes", type=int, default=1, help="episodes per task and seed after each iteration "
                   "(0: no per-iteration evaluation)")
    p.add_argument("--jobs", type=int, default=workers.default_jobs(), help="cells run at once, one process each "
                   "(default: one per core)")
    p.add_argument("--distributed", action="store_true", help="one of several processes that split the grid's "
                   "cells: this process's id and the count from --process-id/--num-processes, else from "
                   "GRALB_JAX_PROCESS_ID/GRALB_JAX_NUM_PROCESSES (python -m gralb_jax.launch), else from SLURM")
    p.add_argument("--process-id", type=int, default=None, help="with --distributed: this process's id, 0 first")
    p.add_argument("--num-processes", type=int, default=None, help="with --distributed: how many processes")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.preset not in PRESETS:
        raise GralbError(f"unknown preset {args.preset!r}; choose from {list(PRESETS)}")
    if args.seeds < 1 or args.iteration_episodes < 0 or (args.eval_episodes is not None and args.eval_episodes < 1):
        raise GralbError("--seeds and --eval-episodes must be at least 1 and --iteration-episodes at least 0")
    if args.jobs < 1:
        raise GralbError(f"--jobs must be at least 1, got {args.jobs}")
    env_names = _names(args.envs, envs.SIMULATED_ENVS, "env")
    algos = _names(args.algos, KINDS, "cell kind")
    cells = parse_cells(args.cells) if args.cells is not None else None
    part = process_part(args)
    runtime.setup()
    out = runtime.check_output_dir(args.out or os.path.join("results", args.preset), "--out")
    t0 = time.perf_counter()
    ran = run_grid(args.preset, args.seeds, env_names, algos, out, args.seed, args.eval_episodes,
                   args.iteration_episodes, not args.no_progress, jobs=args.jobs, cells=cells, part=part)
    who = f" (process {part[0]} of {part[1]})" if part[1] > 1 else ""
    print(f"ran {len(ran)} cells in {time.perf_counter() - t0:.0f} s with {args.jobs} job(s){who}; results in {out}")


def process_part(args) -> tuple[int, int]:
    """(this process's id, process count) of a split grid: the options, else the launcher's or SLURM's
    variables; (0, 1) without --distributed."""
    if not args.distributed:
        if args.process_id is not None or args.num_processes is not None:
            raise GralbError("--process-id and --num-processes need --distributed")
        return 0, 1

    i = args.process_id if args.process_id is not None else distributed.env_int(distributed.ENV_PROCESS_ID, "SLURM_PROCID")
    n = args.num_processes if args.num_processes is not None else distributed.env_int(distributed.ENV_NUM_PROCESSES,
                                                                                       "SLURM_NTASKS")
    if i is None or n is None:
        raise GralbError("--distributed needs this process's id and the process count: --process-id and "
                         "--num-processes, python -m gralb_jax.launch, or SLURM's srun")
    if not (n >= 1 and 0 <= i < n):
        raise GralbError(f"--distributed: process id {i} is not in [0, {n}) (the process count)")
    return i, n


if __name__ == "__main__":
    runtime.run_cli(main)
