"""Weak scaling of Algorithm 1 over devices: the env batch and the window batch grow with the
number of devices, and the time per iteration should stay flat.

    python -m benchmarks.scaling [--envs hc_disabled,ant_crippled] [--preset paper] [--devices 1,2,4,8]
                                 [--epochs E] [--out FILE]
    python -m benchmarks.scaling --processes 1,2 [--cpu-devices 1 | --gpus 1] [--envs ...] [--preset ...]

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

With --processes P1,P2,... the same is measured over processes instead: for each count p, p processes of one
distributed run (`gralb_jax.launch`, each with --cpu-devices CPU devices or --gpus GPUs) run the config grown by
p's device count, one after the other in this run, so the reference (the first count, normally 1) is measured
on the same machine; each row names its processes and devices, and a figure (PNG) is written beside the JSON.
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
from gralb_jax import distributed, experiment, runtime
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
    mesh = data_mesh(jax.devices()[:n] if n < jax.device_count() else None)
    trainer = experiment.build(cfg, mesh=mesh).trainer
    # iteration 0 random actions, 1 planning (timed), 2 planning (re-use check)
    compile_s, times, out = timed_iterations(trainer, 3)
    collect, train, state = out["collect"], out["meta_train"], out["state"]
    c, tr, steps = times[1]
    row = {"bench": "weak_scaling", "env": env_name, "preset": preset, "devices": n,
           "processes": distributed.process_count(),
           "num_envs": cfg.trainer.num_envs, "batch_size": cfg.trainer.batch_size, "epochs": cfg.trainer.epochs,
           "episode_length": cfg.trainer.episode_length, "train_steps": steps, "compile_s": compile_s,
           "collect_s": c, "meta_train_s": tr, "iteration_s": c + tr, "iteration2_s": sum(times[2][:2]),
           "env_steps_per_s": cfg.steps_per_iteration / c,
           "windows_per_s": steps * cfg.trainer.batch_size / tr,
           "collectives_collect": count_collectives(collect), "collectives_meta_train": count_collectives(train),
           "data_shards": len(state.data.obs.sharding.device_set)}
    if ref:
        add_speedups(row, ref)
    return row


def add_speedups(row: dict, ref: dict) -> None:
    """row's throughput over the reference row's, and that per device (weak scaling: the work grows with the
    devices, so the whole iteration's speed-up is n t_ref / (n_ref t_n))."""
    k = row["devices"] / ref["devices"]
    for key, work in (("collect", "env_steps_per_s"), ("meta_train", "windows_per_s")):
        row[f"speedup_{key}"] = row[work] / ref[work]
        row[f"efficiency_{key}"] = row[f"speedup_{key}"] / k
    row["speedup_iteration"] = k * ref["iteration_s"] / row["iteration_s"]
    row["efficiency_iteration"] = row["speedup_iteration"] / k


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m benchmarks.scaling", description=runtime.summary(__doc__))
    p.add_argument("--envs", default="hc_disabled,ant_crippled")
    p.add_argument("--preset", default=None, help="paper (default on GPU), small (default on CPU), tiny")
    p.add_argument("--devices", default=None, help="device counts, e.g. 1,2,4,8 (default: 1 and powers of 2 up to all)")
    p.add_argument("--epochs", type=int, default=None, help="meta-training epochs per iteration (default: preset's)")
    p.add_argument("--out", default=None)
    p.add_argument("--processes", default=None, help="process counts, e.g. 1,2 (one distributed run each, "
                   "started here with gralb_jax.launch) instead of device counts in this process")
    p.add_argument("--cpu-devices", type=int, default=None, help="with --processes: CPU devices per process")
    p.add_argument("--gpus", type=int, default=None, help="with --processes: GPUs per process")
    p.add_argument("--distributed", action="store_true", help="(what --processes starts) one process of a "
                   "distributed run, measuring every device of the run")
    args = p.parse_args(argv)
    if args.processes:
        return over_processes(args)
    runtime.setup()
    if args.distributed:
        distributed.join()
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
    if args.distributed:
        counts = [len(devs)]  # a mesh over part of the run's devices would leave some processes without any
        result["num_processes"] = distributed.process_count()
    primary = distributed.is_primary()
    for env_name in [e for e in args.envs.split(",") if e]:
        base = None
        for n in counts:
            row = bench_scaling(env_name, preset, n, args.epochs, base)
            base = base or row
            rows.append(row)
            if primary:
                print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}), flush=True)
                write_json(out, {**result, "rows": rows})  # partial results survive a timeout
    if primary:
        print(table(rows))
        print(f"wrote {out}")


def over_processes(args) -> None:
    """--processes: one distributed run per process count, each through gralb_jax.launch, one after the other;
    their rows with speed-ups over the first count's, as JSON, a table and a figure."""
    import sys  # noqa: PLC0415
    import tempfile  # noqa: PLC0415

    from gralb_jax import launch  # noqa: PLC0415

    counts = [int(c) for c in args.processes.split(",") if c]
    if not counts or min(counts) < 1:
        raise SystemExit(f"--processes {args.processes!r}: counts >= 1, e.g. 1,2")
    rows, result = [], None
    for p in counts:
        with tempfile.TemporaryDirectory() as tmp:
            part = os.path.join(tmp, "rows.json")
            cmd = [sys.executable, "-m", "benchmarks.scaling", "--distributed", "--envs", args.envs, "--out", part]
            cmd += ["--preset", args.preset] if args.preset else []
            cmd += ["--epochs", str(args.epochs)] if args.epochs is not None else []
            procs = launch.start(cmd, p, cpu_devices=args.cpu_devices, gpus=args.gpus)
            codes, outs = launch.wait(procs, distributed.peer_timeout_s() + 30,
                                      echo=lambda i, line: i == 0 and print(line, end="", flush=True))
            if any(codes):
                raise SystemExit(f"{p} process(es): exit statuses {codes}; process 0's last lines:\n{outs[0][-2000:]}")
            with open(part) as f:
                got = json.load(f)
        result = result or {k: v for k, v in got.items() if k not in ("rows", "num_processes", "num_devices")}
        rows += got["rows"]
    for env_name in dict.fromkeys(r["env"] for r in rows):
        mine = [r for r in rows if r["env"] == env_name]
        for r in mine[1:]:
            add_speedups(r, mine[0])
    dev = result["device"].replace(" ", "_")
    out = args.out or os.path.join(os.path.dirname(__file__), "results",
                                   f"scaling_processes_{dev}_{'-'.join(map(str, counts))}_{result['preset']}.json")
    write_json(out, {**result, "processes": counts, "cpu_devices_per_process": args.cpu_devices,
                     "gpus_per_process": args.gpus, "rows": rows})
    print(table(rows))
    figure(rows, out[:-len(".json")] + ".png")
    print(f"wrote {out} and its figure")


def figure(rows, path: str) -> None:
    """Weak-scaling efficiency of collection, meta-training and the iteration against the device count, an env
    per panel, each point labelled with its processes x devices."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    envs = list(dict.fromkeys(r["env"] for r in rows))
    fig, axes = plt.subplots(1, len(envs), figsize=(4.5 * len(envs), 3.6), squeeze=False)
    for ax, env_name in zip(axes[0], envs, strict=True):
        mine = [r for r in rows if r["env"] == env_name]
        x = [r["devices"] for r in mine]
        for key, label in (("collect", "collection"), ("meta_train", "meta-training"), ("iteration", "iteration")):
            ax.plot(x, [r.get(f"efficiency_{key}", 1.0) for r in mine], marker="o", label=label)
        for r in mine:
            ax.annotate(f"{r.get('processes', 1)} proc x {r['devices'] // r.get('processes', 1)}",
                        (r["devices"], r.get("efficiency_iteration", 1.0)), textcoords="offset points", xytext=(4, -12),
                        fontsize=7)
        ax.axhline(1.0, color="grey", lw=0.8, ls="--")
        ax.set(title=f"{env_name} ({mine[0]['preset']})", xlabel="devices (processes x devices each)",
               ylabel="weak-scaling efficiency", xticks=x, ylim=(0, 1.2))
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def table(rows) -> str:
    """Markdown table of the rows."""
    lines = ["| env | processes | devices | envs / batch | collect s | meta-train s | env steps/s | windows/s | "
             "speed-up (collect / train / iteration) | efficiency (iteration) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        sp = (f"{r.get('speedup_collect', 1.0):.2f} / {r.get('speedup_meta_train', 1.0):.2f} / "
              f"{r.get('speedup_iteration', 1.0):.2f}")
        lines.append(f"| {r['env']} | {r.get('processes', 1)} | {r['devices']} | {r['num_envs']} / {r['batch_size']} | {r['collect_s']:.2f} | "
                     f"{r['meta_train_s']:.2f} | {r['env_steps_per_s']:.0f} | {r['windows_per_s']:.0f} | {sp} | "
                     f"{r.get('efficiency_iteration', 1.0):.2f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
