"""Weak scaling of Algorithm 1 over devices: the env batch and the window batch grow with the
number of devices, and the time per iteration should stay flat.

    python -m benchmarks.scaling [--envs hc_disabled,ant_crippled] [--preset paper] [--devices 1,2,4,8]
                                 [--epochs E] [--out FILE]

For each env and each device count n (a mesh over the first n visible devices, all in this one
process, so 1 device and n devices are measured on the same machine in the same run): the GrBAL
config of the preset with num_envs, num_tasks and batch_size multiplied by n; collection and
meta-training compiled ahead of time and timed apart on iteration 1 (the first planning iteration,
after the random-action one), then iteration 2 run to check that the compiled programs take the
state they produce (a compiled program raises on any change of shape or sharding, so nothing
recompiles). Reported per n: seconds, env steps/s of collection, windows/s of meta-training,
speed-up (throughput over 1 device's) and efficiency (speed-up / n), and the collectives XLA put
into each compiled program. On the CPU, force devices with
XLA_FLAGS=--xla_force_host_platform_device_count=N (they share the host's cores).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import re

import jax

from benchmarks.run import timed_iterations, write_json
from gralb_jax import experiment, runtime
from gralb_jax.configs import get_config
from gralb_jax.sharding import data_mesh

COLLECTIVES = ("all-reduce", "all-gather", "reduce-scatter", "all-to-all", "collective-permute")


def count_collectives(compiled) -> dict:
    """How many of each collective op the compiled HLO holds (async start/done pairs counted once)."""
    text = compiled.as_text()
    out = {}
    for op in COLLECTIVES:
        n = len(re.findall(rf"\s{op}(?:-start)?\(", text))  # the op itself, not its %name uses
        if n:
            out[op] = n
    return out


def bench_scaling(env_name: str, preset: str, n: int, epochs: int | None, base: dict | None = None) -> dict:
    ref = base or {}
    cfg0 = get_config(env_name, "grbal", preset)
    t0 = cfg0.trainer
    over = {"trainer.num_envs": t0.num_envs * n, "trainer.num_tasks": t0.num_tasks * n,
            "trainer.batch_size": t0.batch_size * n, "trainer.num_iterations": 3}
    if epochs is not None:
        over["trainer.epochs"] = epochs
    cfg = get_config(env_name, "grbal", preset, **over)
    mesh = data_mesh(jax.devices()[:n])
    trainer = experiment.build(cfg, mesh=mesh).trainer
    # iteration 0 random actions, 1 planning (timed), 2 planning (re-use check)
    compile_s, times, out = timed_iterations(trainer, 3)
    collect, train, state = out["collect"], out["meta_train"], out["state"]
    c, tr, steps = times[1]
    row = {"bench": "weak_scaling", "env": env_name, "preset": preset, "devices": n,
           "num_envs": cfg.trainer.num_envs, "batch_size": cfg.trainer.batch_size, "epochs": cfg.trainer.epochs,
           "episode_length": cfg.trainer.episode_length, "train_steps": steps, "compile_s": compile_s,
           "collect_s": c, "meta_train_s": tr, "iteration_s": c + tr, "iteration2_s": sum(times[2][:2]),
           "env_steps_per_s": cfg.steps_per_iteration / c,
           "windows_per_s": steps * cfg.trainer.batch_size / tr,
           "collectives_collect": count_collectives(collect), "collectives_meta_train": count_collectives(train),
           "data_shards": len(state.data.obs.sharding.device_set)}
    if ref:
        for key, work in (("collect", "env_steps_per_s"), ("meta_train", "windows_per_s")):
            row[f"speedup_{key}"] = row[work] / ref[work]
            row[f"efficiency_{key}"] = row[f"speedup_{key}"] / n
        # same work per device: speed-up of the whole iteration = n * t_1 / t_n
        row["speedup_iteration"] = n * ref["iteration_s"] / row["iteration_s"]
        row["efficiency_iteration"] = row["speedup_iteration"] / n
    return row


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m benchmarks.scaling", description=runtime.summary(__doc__))
    p.add_argument("--envs", default="hc_disabled,ant_crippled")
    p.add_argument("--preset", default=None, help="paper (default on GPU), small (default on CPU), tiny")
    p.add_argument("--devices", default=None, help="device counts, e.g. 1,2,4,8 (default: 1 and powers of 2 up to all)")
    p.add_argument("--epochs", type=int, default=None, help="meta-training epochs per iteration (default: preset's)")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    runtime.setup()
    devs = jax.devices()
    dev = devs[0]
    preset = args.preset or ("paper" if dev.platform == "gpu" else "small")
    if args.devices:
        counts = [int(c) for c in args.devices.split(",")]
    else:
        counts = [1] + [2**i for i in range(1, 8) if 2**i <= len(devs)]
        if len(devs) not in counts:
            counts.append(len(devs))
    bad = [c for c in counts if not 1 <= c <= len(devs)]
    if bad:
        raise SystemExit(f"--devices {bad}: this machine has {len(devs)} device(s)")
    if counts[0] != 1:
        counts = [1] + counts  # efficiency is measured against one device of the same machine
    import mujoco

    rows = []
    result = {"device": dev.device_kind, "platform": dev.platform, "num_devices": len(devs), "preset": preset,
              "date": datetime.date.today().isoformat(), "jax": jax.__version__, "mujoco": mujoco.__version__,
              "python": platform.python_version(), "xla_flags": os.environ.get("XLA_FLAGS", ""), "rows": rows}
    name = f"scaling_{dev.device_kind.replace(' ', '_')}_x{len(devs)}_{preset}.json"
    out = args.out or os.path.join(os.path.dirname(__file__), "results", name)
    for env_name in [e for e in args.envs.split(",") if e]:
        base = None
        for n in counts:
            row = bench_scaling(env_name, preset, n, args.epochs, base)
            base = base or row
            rows.append(row)
            print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}), flush=True)
            write_json(out, {**result, "rows": rows})  # partial results survive a timeout
    print(table(rows))
    print(f"wrote {out}")


def table(rows) -> str:
    """Markdown table of the rows."""
    lines = ["| env | devices | envs / batch | collect s | meta-train s | env steps/s | windows/s | "
             "speed-up (collect / train / iteration) | efficiency (iteration) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        sp = (f"{r.get('speedup_collect', 1.0):.2f} / {r.get('speedup_meta_train', 1.0):.2f} / "
              f"{r.get('speedup_iteration', 1.0):.2f}")
        lines.append(f"| {r['env']} | {r['devices']} | {r['num_envs']} / {r['batch_size']} | {r['collect_s']:.2f} | "
                     f"{r['meta_train_s']:.2f} | {r['env_steps_per_s']:.0f} | {r['windows_per_s']:.0f} | {sp} | "
                     f"{r.get('efficiency_iteration', 1.0):.2f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
