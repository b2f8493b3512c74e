"""What a seed batch costs: S seeds of one (env, algorithm) trained as one program against one seed,
in the same process, on the same card.

    python -m benchmarks.seed_batch --env hc_disabled --algo grbal --preset paper --seeds 1,5 --iterations 3

Per S: compile time, and per iteration collection and meta-training seconds (each program compiled
ahead of time and timed after a barrier). The ratio that matters is the time of an S-seed iteration
over S times a one-seed iteration (1/S: free; 1: no better than S runs one after another), reported
for the last iteration, the one with the most meta-training steps.
"""

from __future__ import annotations

import datetime
import time

import jax

from benchmarks.run import timed_iterations, write_json
from gralb_jax import experiment, runtime
from gralb_jax.configs import get_config, parse_overrides
from gralb_jax.errors import GralbError


def bench(env: str, algo: str, preset: str, seeds: list[int], iterations: int, overrides: dict, log=print) -> dict:
    rows = []
    for S in seeds:
        cfg = get_config(env, algo, preset, num_seeds=S, **{"trainer.num_iterations": iterations, **overrides})
        exp = experiment.build(cfg)
        t0 = time.perf_counter()
        compile_s, times, _ = timed_iterations(exp.trainer, iterations, experiment.init_keys(cfg))
        row = {"seeds": S, "compile_s": compile_s, "collect_s": [t[0] for t in times],
               "meta_train_s": [t[1] for t in times], "train_steps": [t[2] for t in times],
               "env_steps_per_iteration": S * cfg.steps_per_iteration, "wall_s": time.perf_counter() - t0}
        rows.append(row)
        log(f"S={S}: compile {compile_s:.1f} s; last iteration collect {times[-1][0]:.2f} s, meta-train "
            f"{times[-1][1]:.2f} s ({times[-1][2]} steps)")
    one = next((r for r in rows if r["seeds"] == 1), None)
    if one is not None:
        base = one["collect_s"][-1] + one["meta_train_s"][-1]
        for r in rows:
            t = r["collect_s"][-1] + r["meta_train_s"][-1]
            r["iteration_over_s_times_one"] = t / (r["seeds"] * base)
            r["collect_over_s_times_one"] = r["collect_s"][-1] / (r["seeds"] * one["collect_s"][-1])
            r["meta_train_over_s_times_one"] = r["meta_train_s"][-1] / (r["seeds"] * one["meta_train_s"][-1])
    return {"bench": "seed_batch", "env": env, "algo": algo, "preset": preset, "iterations": iterations,
            "overrides": overrides, "device": jax.devices()[0].device_kind, "jax": jax.__version__,
            "date": datetime.date.today().isoformat(), "rows": rows}


def table(result: dict) -> str:
    lines = [f"seed batch: {result['env']} {result['algo']} {result['preset']} on {result['device']}, "
             f"iteration {result['iterations'] - 1}",
             "| seeds | compile s | collect s | meta-train s | iteration / (S x one seed): all, collect, meta-train |",
             "| --- | --- | --- | --- | --- |"]
    for r in result["rows"]:
        ratio = ", ".join(f"{r[k]:.2f}" for k in ("iteration_over_s_times_one", "collect_over_s_times_one",
                                                  "meta_train_over_s_times_one") if k in r) or "-"
        lines.append(f"| {r['seeds']} | {r['compile_s']:.1f} | {r['collect_s'][-1]:.2f} | {r['meta_train_s'][-1]:.2f} "
                     f"| {ratio} |")
    return "\n".join(lines)


def main(argv=None):
    p = runtime.ArgumentParser(prog="python -m benchmarks.seed_batch", description=runtime.summary(__doc__))
    p.add_argument("--env", default="hc_disabled")
    p.add_argument("--algo", default="grbal")
    p.add_argument("--preset", default="small")
    p.add_argument("--seeds", default="1,5", help="comma-separated seed counts (include 1 for the ratios)")
    p.add_argument("--iterations", type=int, default=3, help="iterations per run (the first takes random actions)")
    p.add_argument("--out", default=None)
    p.add_argument("overrides", nargs="*", help="config overrides, field=value")
    args = p.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    if not seeds or min(seeds) < 1 or args.iterations < 2:
        raise GralbError("--seeds needs counts >= 1 and --iterations at least 2 (the first takes random actions)")
    runtime.setup()
    result = bench(args.env, args.algo, args.preset, seeds, args.iterations, parse_overrides(args.overrides))
    if args.out:
        write_json(args.out, result)
    print(table(result))


if __name__ == "__main__":
    runtime.run_cli(main)
