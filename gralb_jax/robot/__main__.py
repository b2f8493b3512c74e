"""The robot path's command line: `python -m gralb_jax.robot COMMAND [options]`.

    sim       serve the simulated millirobot on a UDP port (it speaks the bridge protocol)
    collect   random+safety data from the simulated robot, or from a real one (--robot)
    bridge    drive a robot at 10 Hz with a trained checkpoint (or the random+safety policy)
    evaluate  Table 1 and Figs. 5-6 on the simulated robot: GrBAL vs MB vs MB+DE

`python -m gralb_jax.robot COMMAND --help` lists each command's options.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from gralb_jax import experiment, runtime
from gralb_jax.envs import millirobot as mr
from gralb_jax.errors import GralbError
from gralb_jax.robot import bridge as bridge_lib
from gralb_jax.robot import collect as collect_lib
from gralb_jax.robot import path_following, paths, sim
from gralb_jax.robot.controller import ModelPolicy, RandomSafePolicy
from gralb_jax.robot.transport import open_transport


def load_policy(checkpoint: str, trajectory: str = "straight", algo: str | None = None, seed: int = 0) -> ModelPolicy:
    """The robot controller of a millirobot checkpoint (GrBAL, MB, or MB as MB+DE with algo='mbde')."""
    exp, params, norm = experiment.load_for_robot(checkpoint, algo)
    return ModelPolicy(exp.learner, params, norm, exp.cfg.planner, exp.cfg.learner.M, trajectory, seed)


def _doc(module) -> str:
    return runtime.summary(module.__doc__)


def _positive(kind=float):
    """An argparse type: a finite number > 0 (a one-line error otherwise)."""
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not value > 0 or value == float("inf"):
            raise argparse.ArgumentTypeError(f"{text!r} must be a finite number > 0")
        return value

    return parse


def _port(text: str) -> int:
    if not text.isdigit() or not 1 <= int(text) <= 65535:
        raise argparse.ArgumentTypeError(f"port {text!r} must be a number from 1 to 65535")
    return int(text)


def _sim_parser(sub):
    p = sub.add_parser("sim", help=_doc(sim), description=_doc(sim))
    p.add_argument("--port", type=_port, default=9000)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--condition", default="carpet", help=f"one of {list(sim.CONDITIONS)}")
    p.add_argument("--speed", type=_positive(), default=1.0, help="simulated seconds per wall-clock second")
    p.add_argument("--state-hz", type=_positive(), default=50.0)
    p.add_argument("--duration", type=_positive(), default=None, help="exit after this many wall-clock seconds")
    p.add_argument("--seed", type=int, default=0)


def run_sim(args):
    robot = sim.MillirobotSim(args.condition, args.seed)
    try:
        sim.serve(robot, f"udp://{args.host}:{args.port}", args.state_hz, args.speed, args.duration)
    except KeyboardInterrupt:
        pass


def _collect_parser(sub):
    p = sub.add_parser("collect", help=_doc(collect_lib), description=_doc(collect_lib))
    p.add_argument("--out", default="data/millirobot")
    p.add_argument("--minutes", type=_positive(), default=30.0, help="per terrain (simulated) or in total (--robot)")
    p.add_argument("--episode-s", type=_positive(), default=60.0)
    p.add_argument("--terrains", default=",".join(sim.TRAIN_TERRAINS), help="simulated terrains to collect on")
    p.add_argument("--robot", default=None, help="udp://HOST:PORT or serial://PORT of a robot speaking the protocol")
    p.add_argument("--condition", default="unknown", help="label of the recorded data (with --robot)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true", help="no progress line per episode on stderr")


def run_collect(args):
    runtime.check_output_dir(args.out, "--out")
    if args.episode_s < mr.CONTROL_DT:
        raise GralbError(f"--episode-s {args.episode_s:g} is shorter than one control step ({mr.CONTROL_DT:g} s)")
    if args.robot is None:
        terrains = [t.strip() for t in args.terrains.split(",") if t.strip()]
        if not terrains:
            raise GralbError(f"--terrains {args.terrains!r} names no terrain; choose from {list(sim.CONDITIONS)}")
        stats = collect_lib.collect_sim(args.out, args.minutes, terrains, args.episode_s, args.seed,
                                        progress=not args.no_progress)
        print(f"wrote {stats['episodes']} episodes to {args.out} in {stats['seconds']:.1f} s")
        return
    collect_lib.collect_robot(args.robot, args.out, args.minutes, args.episode_s, args.condition, args.seed,
                              progress=not args.no_progress)


def _bridge_parser(sub):
    p = sub.add_parser("bridge", help=_doc(bridge_lib), description=_doc(bridge_lib))
    p.add_argument("--robot", required=True, help="udp://HOST:PORT or serial://PORT[?baud=N]")
    p.add_argument("--checkpoint", default=None, help="training workdir; without it, the random+safety policy runs")
    p.add_argument("--algo", default=None, help="run an MB checkpoint as mbde (dynamic evaluation)")
    p.add_argument("--trajectory", default=None, help=f"one of {list(paths.PATHS)} (default straight; with --checkpoint)")
    p.add_argument("--duration", type=_positive(), default=None, help="seconds (default: the trajectory's length)")
    p.add_argument("--record", default=None, help="folder for the run's record")
    p.add_argument("--condition", default="unknown", help="label stored with the recorded episode")
    p.add_argument("--state-timeout", type=_positive(), default=bridge_lib.BridgeConfig.state_timeout)
    p.add_argument("--seed", type=int, default=0)


def run_bridge(args):
    if args.record:
        runtime.check_output_dir(args.record, "--record")
    bridge_lib.stop_on_signals()
    if args.trajectory is not None:
        paths.path_in_world(args.trajectory, 0, 0, 0)  # a clear error for an unknown name
    if not args.checkpoint:
        for flag, value in (("--trajectory", args.trajectory), ("--algo", args.algo)):
            if value is not None:
                print(f"warning: {flag} applies to a checkpoint's policy; the random+safety policy ignores it",
                      file=sys.stderr)
    if args.checkpoint:
        policy = load_policy(args.checkpoint, args.trajectory or "straight", args.algo, args.seed)
        print(f"compiled the control step in {policy.compile_s:.1f} s")
    else:
        policy = RandomSafePolicy(args.seed)
    duration = args.duration or paths.PATHS[args.trajectory or "straight"][2] * mr.CONTROL_DT
    link = open_transport(args.robot)
    cfg = bridge_lib.BridgeConfig(state_timeout=args.state_timeout)
    bridge = bridge_lib.Bridge(link, policy, cfg, args.record, args.condition)
    try:
        summary = bridge.run(duration_s=duration)
    finally:
        link.close()
    if summary["reason"].startswith("interrupted"):
        raise SystemExit(130)


def _evaluate_parser(sub):
    p = sub.add_parser("evaluate", help=_doc(path_following), description=_doc(path_following))
    p.add_argument("--grbal", required=True, help="GrBAL training workdir")
    p.add_argument("--mb", required=True, help="MB training workdir (also run as MB+DE)")
    p.add_argument("--out", default="results/millirobot")
    p.add_argument("--episodes", type=_positive(int), default=2, help="seeds per (condition, trajectory, algo)")
    p.add_argument("--trajectories", default=",".join(paths.PATHS))
    p.add_argument("--seed", type=int, default=0)


def run_evaluate(args):
    trajs = [t.strip() for t in args.trajectories.split(",") if t.strip()]
    for t in trajs:
        paths.path_in_world(t, 0, 0, 0)  # clear error for an unknown name
    runtime.check_output_dir(args.out, "--out")
    os.makedirs(args.out, exist_ok=True)
    t0 = time.perf_counter()
    with runtime.phase("loading GrBAL's and MB's checkpoints and compiling their control steps"):
        pol = {"grbal": load_policy(args.grbal, seed=args.seed),
               "mb": load_policy(args.mb, seed=args.seed)}
    n = len(trajs) * args.episodes
    with runtime.phase(f"Table 1: {n} episodes per terrain and policy on {len(sim.TRAIN_TERRAINS)} terrains"):
        table1 = path_following.run_conditions(pol, sim.TRAIN_TERRAINS, trajs, args.episodes, args.seed)
    with runtime.phase("loading MB as MB+DE"):
        pol["mbde"] = load_policy(args.mb, algo="mbde", seed=args.seed)
    with runtime.phase(f"Figs. 5-6: {n} episodes per condition and policy on {len(path_following.TEST_CONDITIONS)} "
                       "unseen conditions"):
        fig5 = path_following.run_conditions(pol, path_following.TEST_CONDITIONS, trajs, args.episodes, args.seed)
    md = "\n\n".join([path_following.markdown(table1, "Table 1: training terrains (GrBAL vs MB)"),
                      path_following.markdown(fig5, "Figs. 5-6: unseen conditions (GrBAL vs MB vs MB+DE)")])
    runtime.write_text(os.path.join(args.out, "results.md"), md + "\n")
    runtime.write_json(os.path.join(args.out, "results.json"),
                       {"table1": table1, "fig5": fig5, "episodes": args.episodes,
                        "checkpoints": {"grbal": args.grbal, "mb": args.mb}, "seconds": time.perf_counter() - t0},
                       indent=None)
    path_following.plot_xy(table1, os.path.join(args.out, "table1_xy.png"), "training terrains")
    path_following.plot_xy(fig5, os.path.join(args.out, "fig6_xy.png"), "unseen conditions")
    path_following.plot_costs(fig5, os.path.join(args.out, "fig5_costs.png"))
    print(md)
    print(f"wrote {args.out}/results.md, results.json, table1_xy.png, fig5_costs.png, fig6_xy.png "
          f"in {time.perf_counter() - t0:.0f} s")


# command -> (parser, run, whether it runs JAX programs and so needs the process set-up)
COMMANDS = {"sim": (_sim_parser, run_sim, False), "collect": (_collect_parser, run_collect, False),
            "bridge": (_bridge_parser, run_bridge, True), "evaluate": (_evaluate_parser, run_evaluate, True)}


def main(argv=None):
    p = runtime.ArgumentParser(prog="python -m gralb_jax.robot", description=runtime.summary(__doc__))
    sub = p.add_subparsers(dest="command", metavar="COMMAND", help=" | ".join(COMMANDS), parser_class=runtime.ArgumentParser)
    for make_parser, _, _ in COMMANDS.values():
        make_parser(sub)
    args = p.parse_args(argv)
    if args.command is None:
        raise GralbError(f"name a command: python -m gralb_jax.robot {{{','.join(COMMANDS)}}} [options]")
    _, run, uses_jax = COMMANDS[args.command]
    if uses_jax:
        runtime.setup()
    run(args)


if __name__ == "__main__":
    runtime.run_cli(main)
