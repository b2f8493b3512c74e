"""Where a planner control step's device time goes: kernels by name from a JAX profiler trace.

    python -m benchmarks.profile [--env hc_disabled] [--samples 2500] [--horizon 15]
                                 [--batches 1,32] [--dtypes float32,bfloat16] [--unroll 1]
                                 [--calls 10] [--scan-steps 0] [--out FILE] [--hlo-dir DIR]

For each (batch, dtype): the jitted MPPI step of `make bench` is warmed up, then `--calls` calls
run under `jax.profiler.trace`. The trace's device events (GPU kernels and memcpys; on the CPU,
the XLA ops of the compute threads) are summed by name, so the table shows per call: wall time,
busy device time (the sum of kernel durations; wall minus busy is launch and idle gaps), the
number of kernels, and the top kernels with their share of the busy time. `--hlo-dir` also writes
each program's optimised HLO, to read the fusions XLA chose, and the host's runtime events per call
(where dispatch time goes) are listed too, and a timeline per call: the delay from the host's
execute to the first kernel, the kernels' span, and the idle time inside it, by the kernel each
wait ends at. On the CPU, events nest (a while loop's time includes its body's ops). Nothing is
asserted.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import tempfile
import time

import numpy as np

from benchmarks.run import planner_program, write_json
from gralb_jax import runtime


def _trace_events(trace_dir):
    """[(name, duration_us, process, thread, start_us)] of every complete event of the newest trace in trace_dir."""
    paths = sorted(glob.glob(os.path.join(trace_dir, "plugins", "profile", "*", "*.trace.json.gz")),
                   key=os.path.getmtime)
    if not paths:
        raise RuntimeError(f"no trace written under {trace_dir}")
    with gzip.open(paths[-1]) as f:
        events = json.load(f)["traceEvents"]
    procs = {e["pid"]: e["args"]["name"] for e in events if e.get("ph") == "M" and e.get("name") == "process_name"}
    threads = {(e["pid"], e["tid"]): e["args"]["name"] for e in events
               if e.get("ph") == "M" and e.get("name") == "thread_name"}
    return [(e["name"], float(e.get("dur", 0.0)), procs.get(e["pid"], ""), threads.get((e["pid"], e["tid"]), ""),
             float(e.get("ts", 0.0))) for e in events if e.get("ph") == "X"]


def _device_events(events):
    """The device's events: GPU kernels and copies, or on the CPU the compute threads' XLA ops."""
    gpu = any("/device:GPU" in e[2] for e in events)
    out = []
    for e in events:
        name, _, proc, thread = e[:4]
        if gpu:
            # GPU: kernels and copies on the device's stream lines ("XLA Ops" lines repeat them by HLO op).
            keep = "/device:GPU" in proc and "stream" in thread.lower() and "xla op" not in thread.lower()
        else:
            # CPU: the compute threads' ops, without the executor's wrapper events around them.
            keep = ("python" not in thread.lower() and "pjrt" in thread.lower()
                    and not name.startswith(("ThunkExecutor", "end:")))
        if keep:
            out.append(e)
    return out


def host_table(events, calls, top=25):
    """The host's events (runtime calls: execute, graph updates and launches, waits), summed by name
    in us per call. Events nest, so the sums overlap; read them as where the host waits or works."""
    by = collections.defaultdict(float)
    for name, dur, proc, *_ in events:
        if "/host:" in proc:
            by[name] += dur
    return [{"name": n[:120], "us_per_call": d / calls} for n, d in sorted(by.items(), key=lambda kv: -kv[1])[:top]]


MATMUL_MARKS = ("gemm", "cutlass", "xmma", "cublas", "matmul", "dot", "sm90_", "sm80_", "wgmma")


def kernel_table(events, calls, top=12):
    """Per-call busy time, kernel count, matmul-kernel time and the top kernels (us per call, share of
    busy time). A kernel counts as a matmul when its name has one of MATMUL_MARKS."""
    by = collections.defaultdict(lambda: [0.0, 0])
    for name, dur, *_ in events:
        by[name][0] += dur
        by[name][1] += 1
    busy = sum(v[0] for v in by.values())
    rows = sorted(by.items(), key=lambda kv: -kv[1][0])[:top]
    mm = sum(v[0] for n, v in by.items() if any(m in n.lower() for m in MATMUL_MARKS))
    return {"busy_us_per_call": busy / calls, "kernels_per_call": sum(v[1] for v in by.values()) / calls,
            "matmul_us_per_call": mm / calls,
            "top": [{"name": n[:120], "us_per_call": d / calls, "count_per_call": c / calls,
                     "share": d / busy if busy else 0.0} for n, (d, c) in rows]}


CALL_MARK = "ExecuteHelper"  # the host's PJRT event that starts each call of the executable


def timeline_table(device_events, host_events, calls, top=8):
    """Where a call's wall time goes between kernels, from event start times (us per call, medians
    over calls): `lead_us` from the host's execute event to the first kernel, `span_us` from the first
    kernel's start to the last one's end, `idle_us` the time inside the span with no kernel running,
    and `gaps`: the idle time summed by the kernel that ends it (what the device waited to start),
    with the count per call. Calls are split at the host's execute events (CALL_MARK); without them
    (`lead_us` None) at the device's largest gaps."""
    dev = sorted((e[4], e[4] + e[1], e[0]) for e in device_events)
    if not dev:
        return {"lead_us": None, "span_us": 0.0, "idle_us": 0.0, "gaps": []}
    starts = sorted(e[4] for e in host_events if CALL_MARK in e[0])
    if len(starts) == calls:
        bounds = starts[1:]
    else:
        starts = None
        between = sorted(range(1, len(dev)), key=lambda i: dev[i][0] - dev[i - 1][1])[::-1][:calls - 1]
        bounds = sorted(dev[i][0] for i in between)
    groups = [[] for _ in range(len(bounds) + 1)]
    for ev in dev:
        groups[int(np.searchsorted(bounds, ev[0], side="right"))].append(ev)
    spans, idles, leads = [], [], []
    by = collections.defaultdict(lambda: [0.0, 0])
    for i, g in enumerate(groups):
        if not g:
            continue
        end, idle = g[0][1], 0.0
        for s, e, name in g[1:]:
            if s > end:  # nothing running between `end` and this kernel's start
                idle += s - end
                by[name][0] += s - end
                by[name][1] += 1
            end = max(end, e)
        spans.append(end - g[0][0])
        idles.append(idle)
        if starts:
            leads.append(g[0][0] - starts[i])
    n = max(1, len(spans))
    return {"lead_us": float(np.median(leads)) if leads else None, "span_us": float(np.median(spans)),
            "idle_us": float(np.median(idles)),
            "gaps": [{"before": name[:120], "us_per_call": d / n, "count_per_call": c / n}
                     for name, (d, c) in sorted(by.items(), key=lambda kv: -kv[1][0])[:top]]}


def profile_planner(env_name, samples, horizon, batch, dtype, unroll, calls, hidden=(512, 512, 512), hlo_dir=None,
                    scan_steps=0):
    """One program's profile: the MPPI step of `make bench`, or with `scan_steps` > 0 that many control
    steps inside one `lax.scan` (the warm start carried, as Algorithm 2 runs them), one call each."""
    import jax


    plan_batch, _, example_args = planner_program(env_name, samples, horizon, hidden, dtype, unroll)
    keys, obs, means = example_args(batch)
    program = plan_batch
    if scan_steps:
        def program(keys, obs, means):
            def step(m, k):
                return plan_batch(jax.random.split(k, batch), obs, m)[1], None

            return jax.lax.scan(step, means, jax.random.split(keys[0], scan_steps))[0]

    compiled = jax.jit(program).lower(keys, obs, means).compile()
    tag = f"{env_name}_b{batch}_{dtype}_u{unroll}" + (f"_scan{scan_steps}" if scan_steps else "")
    if hlo_dir:
        os.makedirs(hlo_dir, exist_ok=True)
        with open(os.path.join(hlo_dir, f"{tag}.hlo.txt"), "w") as f:
            f.write(compiled.as_text())
    for _ in range(3):
        jax.block_until_ready(compiled(keys, obs, means))
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            t = time.perf_counter()
            for _ in range(calls):
                jax.block_until_ready(compiled(keys, obs, means))
            wall = (time.perf_counter() - t) / calls
        events = _trace_events(d)
    return {"program": tag, "env": env_name, "batch": batch, "dtype": dtype, "unroll": unroll, "scan_steps": scan_steps,
            "samples": samples,
            "horizon": horizon, "device": jax.devices()[0].device_kind, "jax": jax.__version__,
            "wall_ms_per_call_traced": 1e3 * wall, **kernel_table(dev := _device_events(events), calls),
            "timeline": timeline_table(dev, [e for e in events if "/host:" in e[2]], calls),
            "host": host_table(events, calls)}


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m benchmarks.profile", description=runtime.summary(__doc__))
    p.add_argument("--env", default="hc_disabled")
    p.add_argument("--samples", type=int, default=2500)
    p.add_argument("--horizon", type=int, default=15)
    p.add_argument("--batches", default="1,32")
    p.add_argument("--dtypes", default="float32,bfloat16")
    p.add_argument("--unroll", type=int, default=1)
    p.add_argument("--calls", type=int, default=10)
    p.add_argument("--hidden", default="512,512,512")
    p.add_argument("--out", default=None)
    p.add_argument("--hlo-dir", default=None)
    p.add_argument("--scan-steps", type=int, default=0,
                   help="profile that many control steps inside one lax.scan per call instead of one step")
    args = p.parse_args(argv)

    runtime.setup()
    hidden = tuple(int(h) for h in args.hidden.split(","))
    rows = []
    for dt in args.dtypes.split(","):
        for b in (int(x) for x in args.batches.split(",")):
            r = profile_planner(args.env, args.samples, args.horizon, b, dt, args.unroll, args.calls, hidden,
                                args.hlo_dir, args.scan_steps)
            rows.append(r)
            print(f"== {r['program']}: wall {r['wall_ms_per_call_traced']:.3f} ms/call (traced), busy "
                  f"{r['busy_us_per_call'] / 1e3:.3f} ms (matmul kernels {r['matmul_us_per_call'] / 1e3:.3f} ms), "
                  f"{r['kernels_per_call']:.0f} kernels", flush=True)
            for k in r["top"]:
                print(f"   {k['us_per_call']:9.1f} us  x{k['count_per_call']:5.0f}  {100 * k['share']:5.1f}%  {k['name']}")
            tl = r["timeline"]
            lead = "n/a" if tl["lead_us"] is None else f"{tl['lead_us']:.0f} us"
            print(f"   timeline: lead {lead}, kernel span {tl['span_us']:.0f} us, idle in span {tl['idle_us']:.0f} us;"
                  " idle before: " + "; ".join(f"{g['before'][:50]} {g['us_per_call']:.0f} us x{g['count_per_call']:.0f}"
                                               for g in tl["gaps"][:6]))
            print("   host:", "; ".join(f"{h['name'][:60]} {h['us_per_call']:.0f} us" for h in r["host"][:10]))
            if args.out:
                write_json(args.out, {"profiles": rows})
    return rows


if __name__ == "__main__":
    main()
