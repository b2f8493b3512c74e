"""What one XLA CPU intra-op thread costs: training iterations of a few cells with PJRT_NPROC=1 (the
default `runtime.configure_xla` sets, since jaxlib's batched LAPACK kernels can hang a pool whose every
thread calls them) against XLA's own default (one thread per core), each in a fresh process, alternating.

    python -m benchmarks.cpu_threads [--cells hc_disabled:grbal:1,hc_disabled:ppo:3] [--rounds 2] [--out F]

Per cell and thread count: the median over rounds of seconds per compiled training iteration (after one
warm-up iteration); the ratio that matters is one thread over the default. A run that does not finish
within --timeout is reported as hung.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import statistics
import subprocess
import sys
import time

from benchmarks.run import write_json
from gralb_jax import runtime
from gralb_jax.errors import GralbError


def worker(env: str, algo: str, seeds: int, iterations: int) -> float:
    """Seconds per training iteration of one cell at `small` in this process."""
    runtime.setup()
    import jax  # noqa: PLC0415 (after the XLA set-up)

    from gralb_jax import experiment  # noqa: PLC0415
    from gralb_jax.configs import get_config  # noqa: PLC0415

    cfg = get_config(env, algo, "small", num_seeds=seeds, **{"trainer.num_iterations": iterations + 1})
    exp = experiment.build(cfg)
    state = exp.trainer.init(experiment.init_keys(cfg))
    step = jax.jit(exp.trainer.iteration).lower(state).compile()
    state, _ = step(state)
    jax.block_until_ready(state)
    t0 = time.perf_counter()
    for _ in range(iterations):
        state, _ = step(state)
    jax.block_until_ready(state)
    return (time.perf_counter() - t0) / iterations


def measure(cell: str, threads: int, iterations: int, timeout: float) -> float | None:
    """s/iteration of `cell` in a fresh process with PJRT_NPROC=threads; None if it hung."""
    env = dict(os.environ, PJRT_NPROC=str(threads))
    try:
        out = subprocess.run([sys.executable, "-m", "benchmarks.cpu_threads", "--worker", cell, "--iterations",
                              str(iterations)], capture_output=True, text=True, env=env, timeout=timeout)
    except subprocess.TimeoutExpired:
        return None
    if out.returncode != 0:
        raise GralbError(f"{cell} with PJRT_NPROC={threads} failed: {out.stderr.strip()[-300:]}")
    return float(out.stdout.strip().splitlines()[-1])


def main(argv=None):
    p = runtime.ArgumentParser(prog="python -m benchmarks.cpu_threads", description=runtime.summary(__doc__))
    p.add_argument("--cells", default="hc_disabled:grbal:1,hc_disabled:ppo:3", help="env:algo:seeds,...")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--iterations", type=int, default=2)
    p.add_argument("--timeout", type=float, default=600.0)
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    if args.worker:
        env, algo, seeds = args.worker.split(":")
        print(worker(env, algo, int(seeds), args.iterations))
        return
    if args.rounds < 1 or args.iterations < 1:
        raise GralbError("--rounds and --iterations must be at least 1")
    cells = [c for c in args.cells.split(",") if c]
    for c in cells:
        if len(c.split(":")) != 3 or not c.split(":")[2].isdigit():
            raise GralbError(f"cell {c!r}: give env:algo:seeds")
    cores = os.cpu_count() or 1  # XLA's default pool: one thread per core
    rows = []
    for cell in cells:
        runs = {"1": [], "default": []}
        for _ in range(args.rounds):
            for name, threads in (("1", 1), ("default", cores)):
                runs[name].append(measure(cell, threads, args.iterations, args.timeout))
        med = {k: (statistics.median(v) if None not in v else None) for k, v in runs.items()}
        ratio = med["1"] / med["default"] if None not in med.values() else None
        rows.append({"cell": cell, "runs_s": runs, "median_s": med, "one_over_default": ratio})
        print(f"{cell}: 1 thread {med['1']} s/iteration, default ({cores} threads) {med['default']} "
              f"s/iteration, ratio {ratio if ratio is None else round(ratio, 3)}", flush=True)
    result = {"bench": "cpu_threads", "cores": cores, "date": datetime.date.today().isoformat(),
              "rows": rows}
    print(json.dumps(result))
    if args.out:
        write_json(args.out, result)


if __name__ == "__main__":
    runtime.run_cli(main)
