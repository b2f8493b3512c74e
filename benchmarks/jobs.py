"""What a second job process buys on this CPU: one cell's compiled training iterations in a process alone,
then the same cell in two processes at once (as `--jobs 2` of experiments.reproduce and ablate runs them).

    python -m benchmarks.jobs [--cell hc_disabled:grbal:3] [--iterations 3] [--rounds 2] [--out F]

Prints the seconds per iteration alone and with two processes, and the throughput ratio of two jobs over
one (2 x alone / together: 2.0 would be two free cores, 1.0 no gain). XLA runs one pool thread per process
here (`runtime.configure_xla`), so one process keeps one core busy.
"""

from __future__ import annotations

import argparse
import datetime
import json
import statistics
import subprocess
import sys

from benchmarks.cpu_threads import worker
from benchmarks.run import write_json
from gralb_jax import runtime
from gralb_jax.errors import GralbError


def _start(cell: str, iterations: int) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "benchmarks.jobs", "--worker", cell, "--iterations", str(iterations)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _result(p: subprocess.Popen, cell: str) -> float:
    out, err = p.communicate()
    if p.returncode != 0:
        raise GralbError(f"{cell} failed: {err.strip()[-300:]}")
    return float(out.strip().splitlines()[-1])


def measure(cell: str, iterations: int, rounds: int) -> dict:
    """Median s/iteration of `cell` alone and in each of two simultaneous processes, over `rounds`."""
    alone, together = [], []
    for _ in range(rounds):
        alone.append(_result(_start(cell, iterations), cell))
        pair = [_start(cell, iterations) for _ in range(2)]
        together += [_result(p, cell) for p in pair]
    a, t = statistics.median(alone), statistics.median(together)
    return {"cell": cell, "iterations": iterations, "rounds": rounds, "alone_s_per_iteration": a,
            "two_jobs_s_per_iteration": t, "throughput_two_over_one": 2 * a / t}


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m benchmarks.jobs", description=runtime.summary(__doc__))
    p.add_argument("--cell", default="hc_disabled:grbal:3", help="env:algo:seeds at `small`")
    p.add_argument("--iterations", type=int, default=3)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    cell = args.worker or args.cell
    env, algo, seeds = cell.split(":")
    if args.worker:
        print(worker(env, algo, int(seeds), args.iterations))
        return
    row = measure(cell, args.iterations, args.rounds)
    print(f"{cell}: {row['alone_s_per_iteration']:.2f} s/iteration alone, {row['two_jobs_s_per_iteration']:.2f} "
          f"with two processes at once: two jobs give {row['throughput_two_over_one']:.2f}x one job's throughput")
    if args.out:
        write_json(args.out, {"date": datetime.date.today().isoformat(), "rows": [row]})
    print(json.dumps(row))


if __name__ == "__main__":
    main()
