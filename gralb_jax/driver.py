"""The training driver of Algorithm 1 (MB, MB+DE, GrBAL, ReBAL) and of the model-free baselines (TRPO,
MAML-RL): a Python loop around one compiled iteration, with an orbax checkpoint after every iteration, `resume`, a progress bar, and metrics as
JSON lines and TensorBoard events. `python -m gralb_jax.train` is its command line."""

from __future__ import annotations

import contextlib
import json
import math
import os
import sys
import time

import jax
import numpy as np
from tensorboardX import SummaryWriter

from gralb_jax import checkpoint as ckpt
from gralb_jax import distributed, experiment, runtime
from gralb_jax.configs import OFFLINE_ENVS, RESUME_FIELDS, Config, matches
from gralb_jax.errors import GralbError, WriteError
from gralb_jax.programs import Program, start_all
from gralb_jax.robot.collect import collect_sim as collect_sim_data


def _host(metrics) -> dict:
    """Per-seed metrics [S] as lists of floats (gathered where they span other processes' devices)."""
    return {k: [float(x) for x in np.ravel(v)] for k, v in distributed.host(metrics).items()}


def _mean(v) -> float:
    return float(np.mean(v))




# The points of an iteration's save at which `train` calls its `on_event(point, iteration, **context)`:
# before_save, after_commit (orbax committed, no checksums yet), after_save, before_row (context: the open
# metrics file `log` and the row's `line`, not yet written), after_row. The fault tests stop a real
# training process at each of them (tests/fault_train.py).
SAVE_POINTS = ("before_save", "after_commit", "after_save", "before_row", "after_row")


def _reconcile_metrics(path: str, start: int, restored_row: dict | None) -> None:
    """Make metrics.jsonl hold one row per checkpointed iteration before `start`: rows of later iterations
    (a run stopped after them but whose checkpoint did not survive) and a half-written last line go; the
    row of the restored checkpoint's iteration, if a stop lost it, comes back from the checkpoint."""
    rows, unreadable = {}, 0
    if os.path.exists(path):
        with open(path) as f:
            lines = f.read().splitlines()
        for i, line in enumerate(lines):
            try:
                row = json.loads(line)
            except ValueError:
                row = None
            if not (isinstance(row, dict) and isinstance(row.get("iteration"), int)):
                # the last line a stop cut short is expected; any other is not, and is reported
                unreadable += bool(line.strip()) and i < len(lines) - 1
                continue
            if row["iteration"] < start:
                rows[row["iteration"]] = row
        if unreadable:
            keep = f"{path}.unreadable"
            runtime.write_text(keep, "\n".join(lines) + "\n")
            print(f"warning: {path}: {unreadable} line(s) that are not metrics rows dropped; the file as it was is kept "
                  f"in {keep}", file=sys.stderr)
    if restored_row is not None and start - 1 not in rows:
        rows[start - 1] = restored_row
    runtime.write_text(path, "".join(json.dumps(rows[it]) + "\n" for it in sorted(rows)))


def _restore_extended(workdir, step, saved: Config, state):
    """Restore checkpoint `step` onto this run's devices; a run resumed with more iterations than it was
    started with gets its dataset grown to the new capacity (num_iterations x num_envs paths)."""
    target = state
    axis = 1  # the dataset's path axis, after the seed axis
    grow = saved.env not in OFFLINE_ENVS and hasattr(state, "data") and saved.trainer.capacity != state.data.obs.shape[axis]
    old_cap = saved.trainer.capacity if grow else None
    if grow:
        def saved_shape(x):
            shape = (*x.shape[:axis], old_cap, *x.shape[axis + 1:])
            return jax.ShapeDtypeStruct(shape, x.dtype, sharding=x.sharding)

        d = state.data
        target = state.replace(data=d.replace(obs=saved_shape(d.obs), act=saved_shape(d.act),
                                              next_obs=saved_shape(d.next_obs)))
    start, restored, meta = ckpt.restore(workdir, target, step)
    if grow:
        new, got = state.data, restored.data
        idx = (slice(None),) * axis + (slice(0, old_cap),)
        data = new.replace(obs=new.obs.at[idx].set(got.obs), act=new.act.at[idx].set(got.act),
                           next_obs=new.next_obs.at[idx].set(got.next_obs), num_paths=got.num_paths)
        restored = restored.replace(data=data)
    return start, restored, meta


def train(cfg: Config, workdir: str, resume: bool = False, progress: bool = True, log_fn=None, stop_after=None,
          time_budget_s: float | None = None, collect_sim: bool = False, on_iteration=None, on_event=None,
          precompile=None, compile_ahead: bool | None = None):
    """Run Algorithm 1 under cfg in workdir; returns (final TrainState, per-iteration metrics, Experiment).
    The workdir is locked while it runs (`runtime.FolderLock`): a second training there is refused.

    Every seed trains in the same program (a leading seed axis [S] on the state, S = num_seeds) and each
    metric of a row is a list over the seeds (row["seeds"]).
    stop_after: end after this many iterations of this call (as if killed after a checkpoint).
    time_budget_s: start no iteration that would end past this many seconds of the loop (a shortened
      run; every finished iteration is checkpointed and `resume` continues it).
    log_fn(row): called with each iteration's metrics row.
    on_iteration(iteration, state, exp) -> dict: called after each iteration's checkpoint (e.g. an
      evaluation on the test tasks); what it returns is added to the row, its time as "hook_s".
    on_event(point, iteration, **context): called at each of `SAVE_POINTS`.
    precompile(exp, state) -> [job]: `Program.precompile` jobs of programs to be run after training (its
      evaluation), compiled during training where compile_ahead is on (None: off the CPU only; see below).
    """
    # Several processes train one run (`distributed.join`): the same config on each, checked before anything
    # compiles; process 0 holds the lock and writes the files, every process takes part in each checkpoint.
    distributed.agree("config", json.dumps(cfg.to_dict(), sort_keys=True))
    progress = progress and distributed.is_primary()
    lock = runtime.FolderLock(workdir, f"training {cfg.env}/{cfg.algo}") if distributed.is_primary() else contextlib.nullcontext()
    with lock:
        return _train(cfg, workdir, resume, progress, log_fn, stop_after, time_budget_s, collect_sim, on_iteration,
                      on_event, precompile, compile_ahead)


def _train(cfg: Config, workdir: str, resume, progress, log_fn, stop_after, time_budget_s, collect_sim, on_iteration,
           on_event, precompile, compile_ahead):
    event = on_event or (lambda point, iteration, **context: None)
    exp, mngr, state, start, metrics_path = _open_run(cfg, workdir, resume, collect_sim, progress)
    step, compile_s = _compile_training(exp, state, precompile, compile_ahead, progress)
    # Every process has compiled before the first collective: gloo has timed out on peers ~30 s apart.
    distributed.barrier("compiled")
    history = []
    writer = SummaryWriter(os.path.join(workdir, "tb")) if distributed.is_primary() else _NoWriter()
    try:
        end = cfg.trainer.num_iterations if stop_after is None else min(cfg.trainer.num_iterations, start + stop_after)
        bar = runtime.Bar(range(start, end), cfg.trainer.num_iterations, f"{cfg.env}/{cfg.algo}", progress, initial=start)
        loop_start = time.perf_counter()
        with open(metrics_path if distributed.is_primary() else os.devnull, "a") as log:
            for it in bar:
                # Process 0's clock decides for every process: they must run the same iterations.
                if time_budget_s is not None and history and distributed.primary_decides(
                        "time-budget", time.perf_counter() - loop_start + history[-1]["iteration_s"] > time_budget_s):
                    print(f"time budget of {time_budget_s:.0f} s reached after {it} iterations")
                    break
                state, metrics, timing = step(state)
                row = {"iteration": it, "seeds": list(exp.seeds), **metrics, **timing, **(compile_s if it == start else {})}
                _check_finite(metrics, it, workdir)
                if on_iteration is not None:
                    t_hook = time.perf_counter()
                    row.update(on_iteration(it, state, exp) or {})
                    row["hook_s"] = time.perf_counter() - t_hook
                _save(mngr, event, it, state, cfg, row, exp.trainer.checkpoint_extra)
                _write_row(log, event, it, row, metrics_path)
                _add_scalars(writer, row, exp.seeds, it)
                history.append(row)
                bar.set_postfix(**_shown(metrics))
                if log_fn:
                    log_fn(row)
    except BaseException:
        # After a failure (a full disk fails the event file's flush and the manager's pending work too) the
        # closing must not replace the error being reported.
        for close in (writer.close, mngr.close):
            with contextlib.suppress(Exception):
                close()
        raise
    writer.close()
    mngr.close()  # an open manager's background threads otherwise fail at interpreter exit
    return state, history, exp


def _open_run(cfg: Config, workdir: str, resume: bool, collect_sim: bool, progress: bool):
    """(Experiment, checkpoint manager, state, first iteration, metrics path) of a new or resumed run in workdir."""
    with runtime.phase(f"building {cfg.env}/{cfg.algo}'s trainer", progress):
        exp = experiment.build(cfg, fill_dataset=collect_sim_data if collect_sim else None)
    os.makedirs(workdir, exist_ok=True)
    # What a save that failed (a full disk) or was killed left half-written; the checkpoints before it are whole.
    if distributed.is_primary():
        ckpt.discard_unfinished(os.path.join(workdir, "checkpoints"))
    distributed.barrier("open-run")
    mngr = ckpt.manager(workdir)
    state = exp.trainer.init(experiment.init_keys(cfg))
    start = 0
    metrics_path = os.path.join(workdir, "metrics.jsonl")
    if resume:
        start, state = _resume(cfg, workdir, mngr, state, metrics_path)
    elif mngr.all_steps():
        raise GralbError(f"{workdir} already holds checkpoints; pass --resume or choose another --workdir")
    elif distributed.is_primary():
        _reconcile_metrics(metrics_path, 0, None)  # rows a run stopped before its first checkpoint left
    return exp, mngr, state, start, metrics_path


def _compile_training(exp, state, precompile, compile_ahead, progress):
    """Compile the training programs (`training_programs`); returns (step(state) -> (state, host metrics, timing),
    compile seconds)."""
    cfg = exp.cfg
    programs = training_programs(exp, state)
    split = "collect" in programs
    # A program an earlier run of this trainer compiled (`SeedBatch.shared`) costs this run nothing.
    reused = {name for name, (program, _) in programs.items() if program.compile_s is not None}

    def spent(name):
        return 0.0 if name in reused else programs[name][0].compile_s
    # compile_ahead: the training programs side by side, then what `precompile` asks for while training runs. By
    # default only off the CPU: there XLA's compiler and the training programs already use every core (ant,
    # small, first run on 2 cores: 112 s with it, 103 s one program after the other; benchmarks/README.md).
    ahead = (jax.default_backend() != "cpu") if compile_ahead is None else compile_ahead
    what = (f"compiling {cfg.env}/{cfg.algo}'s training iteration{' (its evaluation compiles during training)' if ahead and precompile else ''} "
            "(the first run on a 2-core CPU takes a minute or more; the compilation cache keeps it for the next)")
    with runtime.phase(what, progress):
        t0 = time.perf_counter()
        jobs = [program.precompile(arg) for program, arg in programs.values()]
        started = start_all(jobs, workers=None if ahead else 1)
        # What runs after training is lowered here while the training programs compile, and compiled once they
        # have, during training: compiled beside them, MB's two evaluations had the paper MB iteration compile
        # in 253.8 s on an H100, against 126.9 s for GrBAL's training programs alone (benchmarks/README.md).
        later = list(precompile(exp, state)) if ahead and precompile else []
        for f in started:
            f.result()
        start_all(later)
    if not split:
        iteration = programs["iteration"][0]

        def one_program(state):
            t0 = time.perf_counter()
            state, metrics = iteration(state)
            metrics = _host(metrics)
            return state, metrics, {"iteration_s": time.perf_counter() - t0}

        return one_program, {"compile_s": spent("iteration")}

    collect, meta_train = programs["collect"][0], programs["meta_train"][0]

    def two_programs(state):
        t0 = time.perf_counter()
        state, m1 = collect(state)
        jax.block_until_ready(state)
        t1 = time.perf_counter()
        state, m2 = meta_train(state)
        metrics = _host({**m1, **m2})
        t2 = time.perf_counter()
        return state, metrics, {"collect_s": t1 - t0, "train_s": t2 - t1, "iteration_s": t2 - t0}

    return two_programs, {"compile_collect_s": spent("collect"), "compile_train_s": spent("meta_train"),
                  "compile_wall_s": time.perf_counter() - t0}


def training_programs(exp, state) -> dict:
    """{name: (Program, its argument)} of exp's training iteration, state given as arrays or shapes: collection
    and meta-training apart where cfg.execution.split_timing asks (offline envs have no collection, the
    model-free baselines one program per iteration), else the whole iteration."""
    cfg, trainer = exp.cfg, exp.trainer
    options = experiment.compiler_options(cfg)
    split = bool(cfg.execution.split_timing and not exp.env.offline and not exp.model_free)

    def make():
        if split:
            return {"collect": (Program(trainer.collect, options, donate_argnums=0), state),
                    "meta_train": (Program(trainer.meta_train, options, donate_argnums=0),
                                   jax.eval_shape(trainer.collect, state)[0])}
        return {"iteration": (Program(trainer.iteration, options, donate_argnums=0), state)}

    # Every run of this trainer in the process (a resume, the next seed, a test) reuses these programs.
    key = ("training", split, tuple(sorted(options.items())), signature(state))
    programs = trainer.shared(key, make)
    return {name: (program, state if name != "meta_train" else arg) for name, (program, arg) in programs.items()}


def signature(tree) -> tuple:
    """What a compiled program's arguments must match: the tree's structure, each leaf's shape, type and placement."""
    leaves, treedef = jax.tree.flatten(tree)
    return treedef, tuple((tuple(x.shape), str(x.dtype), bool(getattr(x, "weak_type", False)),
                           getattr(x, "sharding", None)) for x in leaves)


class _NoWriter:
    """TensorBoard's writer on a process other than 0: its scalars are process 0's to write."""

    def add_scalar(self, *args) -> None:
        pass

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass


def _check_finite(metrics: dict, it: int, workdir: str) -> None:
    if "params_finite" in metrics and min(np.ravel(metrics["params_finite"])) < 1.0:
        raise GralbError(f"iteration {it} produced non-finite parameters: not checkpointed; the newest "
                         f"checkpoint in {workdir} is the one after {it} iterations")


def _save(mngr, event, it: int, state, cfg: Config, row: dict, extra: dict) -> None:
    """Iteration it's checkpoint (step it + 1), with its row and the trainer's extras, between its events."""
    event("before_save", it)
    ckpt.save(mngr, it + 1, state, cfg.to_dict(), {"metrics": row, **extra},
              after_commit=lambda: event("after_commit", it))
    event("after_save", it)


def _write_row(log, event, it: int, row: dict, metrics_path: str) -> None:
    """Iteration it's row of metrics.jsonl, flushed; a failed write ends the run with one line."""
    line = json.dumps(row) + "\n"
    event("before_row", it, log=log, line=line)
    try:
        log.write(line)
        log.flush()
    except OSError as e:  # a half-written row is dropped and restored from the checkpoint on resume
        with contextlib.suppress(OSError):
            log.close()  # closes even where its flush fails again; leaving the `with` then cannot raise
        raise WriteError(f"could not write iteration {it}'s row of {metrics_path}: {e.strerror or e}; "
                         f"its checkpoint is whole (free space, then --resume)") from None
    event("after_row", it)


def _add_scalars(writer, row: dict, seeds, it: int) -> None:
    """The row's finite numbers as TensorBoard scalars (per-seed lists as <key>/seed<s>)."""
    for k, v in row.items():
        if isinstance(v, list) and k != "seeds":
            for s, x in zip(seeds, v, strict=True):
                if math.isfinite(x):
                    writer.add_scalar(f"{k}/seed{s}", x, it)
        elif isinstance(v, (int, float)) and math.isfinite(v):  # PPO's return: NaN where no episode ended
            writer.add_scalar(k, v, it)
    writer.flush()


def _shown(metrics: dict) -> dict:
    """The progress bar's figures: return, and the losses or the KL where the algorithm has them."""
    shown = {"ret": f"{_mean(metrics.get('return', float('nan'))):.1f}"}
    for name, key in (("pre", "train_loss_pre"), ("post", "train_loss_post"), ("kl", "kl")):
        if key in metrics:
            shown[name] = f"{_mean(metrics[key]):.3f}"
    return shown


def _resume(cfg: Config, workdir: str, mngr, state, metrics_path: str):
    """(start iteration, state) from the newest checkpoint in workdir that passes its checks; a damaged
    newer one is reported, deleted and left behind; metrics.jsonl is reconciled with the checkpoint."""
    steps = sorted(mngr.all_steps(), reverse=True)
    if not steps:
        raise GralbError(f"--resume: no checkpoint in {workdir}")
    for i, step in enumerate(steps):
        try:
            _, _, saved = experiment.saved_config(workdir, step)
        except GralbError as e:
            print(f"{e}; trying an older checkpoint" if i + 1 < len(steps) else str(e), file=sys.stderr)
            continue
        mine, theirs = cfg.flat(), saved.flat()
        diff = {k: (v, mine.get(k)) for k, v in theirs.items() if mine.get(k) != v and not matches(k, RESUME_FIELDS)}
        if diff or set(mine) != set(theirs):
            raise GralbError(f"--resume with a config that differs from the checkpoint's: {diff}")
        if cfg.trainer.num_iterations < step:
            raise GralbError(f"--resume with trainer.num_iterations={cfg.trainer.num_iterations}: the checkpoint in "
                             f"{workdir} has already run {step} iterations")
        try:
            start, restored, meta = _restore_extended(workdir, step, saved, state)
        except GralbError as e:
            print(f"{e}; trying an older checkpoint" if i + 1 < len(steps) else str(e), file=sys.stderr)
            continue
        for bad in steps[:i]:
            mngr.delete(bad)
        if i:
            print(f"resuming from the checkpoint of iteration {step} in {workdir}, the newest that passes its checks",
                  file=sys.stderr)
        if distributed.is_primary():
            _reconcile_metrics(metrics_path, start, meta.get("metrics"))
        return start, restored
    raise GralbError(f"--resume: no checkpoint in {workdir} passes its checks")


__all__ = ["signature", "train", "training_programs"]
