"""Train GrBAL, ReBAL, MB or MB+DE (Algorithm 1), or a model-free baseline (TRPO, MAML-RL, brax's PPO), and evaluate on
the env's test tasks.

    python -m gralb_jax.train --env ant_crippled --algo grbal --preset small [section.field=value ...]
"""

from __future__ import annotations

import math
import os

import jax

from gralb_jax import distributed, experiment, runtime, test_tasks
from gralb_jax.configs import ALGOS, ENVS, PRESETS, parse_overrides, resolve, sections_of, show
from gralb_jax.driver import train
from gralb_jax.errors import GralbError


def sections_help() -> str:
    """The config sections each algorithm's overrides may name."""
    groups: dict[tuple, list[str]] = {}
    for algo in ALGOS:
        groups.setdefault(tuple(sections_of(algo)), []).append(algo)
    lines = [f"{', '.join(algos)}: {', '.join(secs)}." for secs, algos in groups.items()]
    return ("Overrides set one field of a config section as section.field=value, or the run's seed=, num_seeds= "
            "and budget= (the model-free budget). The sections of each algorithm: " + " ".join(lines))


# The console's columns: (title, metrics row key, format); a key the algorithm does not log shows "-".
COLUMNS = (("iteration", "iteration", "{:.0f}"), ("return", "return", "{:.1f}"), ("loss pre", "train_loss_pre", "{:.4f}"),
           ("loss post", "train_loss_post", "{:.4f}"), ("psi", "psi_mean", "{:.4f}"), ("seconds", "iteration_s", "{:.1f}"))


def _cell(value, fmt: str) -> str:
    if value is None:
        return "-"
    vals = value if isinstance(value, list) else [value]
    return fmt.format(sum(vals) / len(vals))


def iteration_table(history: list[dict]) -> str:
    """The training iterations as a compact text table: each column the mean over the seeds."""
    rows = [[_cell(r.get(key), fmt) for _, key, fmt in COLUMNS] for r in history]
    widths = [max(len(t), *(len(r[i]) for r in rows)) for i, (t, _, _) in enumerate(COLUMNS)]
    seeds = len(history[0].get("seeds") or [0])
    lines = [("  ".join(t.rjust(w) for (t, _, _), w in zip(COLUMNS, widths, strict=True))
              + (f"   (means over {seeds} seeds)" if seeds > 1 else ""))]
    lines += ["  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    return "\n".join(lines)


def add_distributed_arguments(p) -> None:
    """The command line's options of a run over several processes (`distributed.join`)."""
    p.add_argument("--distributed", action="store_true",
                   help="one run over several processes (GPUs or hosts): every process runs this same command; "
                   "the coordinator, the count and the id come from the options below, else from "
                   f"{distributed.ENV_COORDINATOR} / {distributed.ENV_NUM_PROCESSES} / {distributed.ENV_PROCESS_ID} "
                   "(set by python -m gralb_jax.launch), else from SLURM")
    p.add_argument("--coordinator", default=None, help="with --distributed: process 0's HOST:PORT")
    p.add_argument("--num-processes", type=int, default=None, help="with --distributed: how many processes")
    p.add_argument("--process-id", type=int, default=None, help="with --distributed: this process's id, 0 first")
    p.add_argument("--join-timeout", type=float, default=120.0,
                   help="with --distributed: seconds every process has to join (default 120)")


def join_from_arguments(args) -> None:
    """Join the distributed run where --distributed asks (after `runtime.setup`, before any computation)."""
    given = [o for o, v in (("--coordinator", args.coordinator), ("--num-processes", args.num_processes),
                            ("--process-id", args.process_id)) if v is not None]
    if given and not args.distributed:
        raise GralbError(f"{given[0]} needs --distributed")
    if args.distributed:
        if not (math.isfinite(args.join_timeout) and args.join_timeout > 0):
            raise GralbError(f"--join-timeout must be a number of seconds > 0, got {args.join_timeout}")
        distributed.join(args.coordinator, args.num_processes, args.process_id, args.join_timeout)


def main(argv=None, on_event=None):
    """The command line; on_event is `driver.train`'s (the fault tests install one)."""
    p = runtime.ArgumentParser(prog="python -m gralb_jax.train", description=runtime.summary(__doc__),
                               epilog=sections_help())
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
    p.add_argument("--show-config", action="store_true",
                   help="print the resolved config, each field with where its value comes from (the family's "
                   "preset table, an env fact, the command line), and exit")
    add_distributed_arguments(p)
    p.add_argument("overrides", nargs="*", help="config overrides, section.field=value (e.g. learner.M=8, "
                   "trainer.num_iterations=4), or seed=, num_seeds=, budget=")
    args = p.parse_args(argv)
    if args.time_budget is not None and not (math.isfinite(args.time_budget) and args.time_budget > 0):
        raise GralbError(f"--time-budget must be a finite number of seconds > 0, got {args.time_budget}")
    cfg, sources = resolve(args.env, args.algo, args.preset, parse_overrides(args.overrides))
    if args.show_config:
        print(show(cfg, sources))
        return
    runtime.setup(cfg.execution.matmul_precision)
    join_from_arguments(args)
    say = print if distributed.is_primary() else (lambda *a, **k: None)
    seeds = f"s{cfg.seed}" if cfg.num_seeds == 1 else f"s{cfg.seed}-{cfg.seed + cfg.num_seeds - 1}"
    workdir = runtime.check_output_dir(args.workdir or os.path.join("runs", f"{cfg.env}_{cfg.algo}_{cfg.preset}_{seeds}"),
                                       "--workdir")
    procs = f", {distributed.process_count()} processes" if distributed.joined() else ""
    say(f"training {cfg.algo} on {cfg.env} ({cfg.preset}) in {workdir} on {jax.device_count()} x "
        f"{jax.devices()[0].device_kind}{procs}")
    T = experiment.eval_episode_length(cfg)
    keys = experiment.init_keys(cfg, offset=1)
    final = {}

    def evaluator(exp):
        if not final:
            final["letters"] = test_tasks.resolve_tasks(exp.env, cfg.eval.tasks, T)
            final["evaluate"] = experiment.make_evaluator(exp, final["letters"], cfg.eval.episodes, T)
        return final["letters"], final["evaluate"]

    def precompile(exp, state):
        """The evaluation's program, compiled beside the training programs and while training runs (where
        `driver.train` does that: off the CPU)."""
        return [] if exp.env.offline else [evaluator(exp)[1].precompile(keys, state)]

    state, history, exp = train(cfg, workdir, resume=args.resume, progress=not args.no_progress,
                                time_budget_s=args.time_budget, collect_sim=args.collect_sim, on_event=on_event,
                                precompile=None if args.no_eval else precompile)
    if history:
        say(iteration_table(history))
        say(f"every metric of each iteration: {os.path.join(workdir, 'metrics.jsonl')} and TensorBoard ({workdir}/tb)")
    if args.no_eval:
        return
    if exp.env.offline:
        say(f"evaluate on the simulated robot: python -m gralb_jax.robot evaluate --grbal {workdir} --mb MB_WORKDIR")
        return
    letters, evaluate = evaluator(exp)
    what = (f"evaluating on {len(letters)} test tasks x {cfg.eval.episodes} episodes x {cfg.num_seeds} seed(s) of {T} "
            "steps, one program (compiled first, unless during training)")
    with runtime.phase(what, not args.no_progress):
        res = evaluate(keys, state)
    if not distributed.is_primary():
        return
    print(experiment.format_tables(exp, res))
    runtime.write_json(os.path.join(workdir, "eval.json"), {"config": cfg.to_dict(), "seeds": list(exp.seeds),
                                                            "results": res})


if __name__ == "__main__":
    runtime.run_cli(main)
