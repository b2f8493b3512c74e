"""Where the batch-1 planning time goes: one MPPI control step timed two ways, under XLA flag sets.

    python -m benchmarks.latency [--env hc_disabled] [--samples 2500] [--horizon 15] [--batch 1]
                                 [--dtype float32] [--unroll 1] [--rollout scan] [--scan-steps 32] [--out FILE]
    python -m benchmarks.latency --sweep [--flag-sets a,b] [same options]   # each XLA flag set in its own process

Per call: one jitted `plan` call from Python (what `make bench` reports; includes dispatch).
In scan: `--scan-steps` control steps inside one `lax.scan` (warm start shifted, the observation
advanced by the model), divided by the step count: what Algorithm 2 pays per step, without the
per-call dispatch. Control loop: as a robot drives it, the observation from numpy, the action back
to numpy and the warm-start mean carried on the device, with and without donating the mean's
buffer to the output. Also the same rollout at horizon 1 (the fixed cost of a step outside the
horizon loop) and the per-horizon-step slope between them. Nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

from benchmarks.run import timed, write_json
from gralb_jax import envs, planners, runtime
from gralb_jax.algorithms.model_based.update_rules import make_grbal
from gralb_jax.configs import MODEL_DTYPES
from gralb_jax.models.normalizer import Normalizer
from gralb_jax.runtime import LOOP_COMMAND_BUFFER

# Flag sets tried by --sweep; a set the installed XLA does not know fails in its own process only.
FLAG_SETS = {
    "default": "",
    "no_command_buffer": "--xla_gpu_enable_command_buffer=",
    "command_buffer_with_loops": f"--xla_gpu_enable_command_buffer={LOOP_COMMAND_BUFFER}",  # what cuda_graph_loops compiles with
    "graph_min_size_1": "--xla_gpu_graph_min_graph_size=1",
    "no_triton_gemm": "--xla_gpu_enable_triton_gemm=false",
    "autotune_4": "--xla_gpu_autotune_level=4",
    # Graph-update modes (XLA's command-buffer guide): with the default ALWAYS_UPDATE, nodes whose buffer
    # addresses changed are updated before each launch; the skip modes give those buffers fixed virtual
    # addresses (VMM allocator), SKIP_TEMP for the temporary buffer, SKIP_PROFILED also for the inputs
    # and outputs seen stable over the first executions.
    "update_skip_temp": "--xla_gpu_command_buffer_update_mode=SKIP_TEMP",
    "update_skip_profiled": "--xla_gpu_command_buffer_update_mode=SKIP_PROFILED",
    # Library calls (cuBLAS) in a graph are stream captures cached per buffer-address combination.
    "trace_cache_64": "--xla_cmd_buffer_trace_cache_size=64",
    "concurrent_regions": "--xla_gpu_command_buffer_scheduling_mode=CONCURRENT_REGIONS",
    # Every GEMM a Triton kernel: at batch 32 the two 512-wide layers go to cuBLAS, whose calls come with a
    # host-visible wait and a workspace memset each (30 of each per step, 0.13 ms idle in an H200 trace).
    "no_cublas_fallback": "--xla_gpu_cublas_fallback=false",
    "cublaslt": "--xla_gpu_enable_cublaslt=true",
}


def measure(env_name, samples, horizon, batch, dtype, unroll, scan_steps, hidden=(512, 512, 512), rollout="scan"):
    import jax
    import jax.numpy as jnp


    env = envs.make(env_name)
    O, A = env.observation_size, env.action_size
    learner = make_grbal(O, A, hidden, 16, 16, 0.01, dtype=jnp.dtype(dtype))
    params = learner.init(jax.random.PRNGKey(0))
    norm = Normalizer.identity(O, A)
    model = lambda c, x, a: learner.predict(params["theta"], norm, c, x, a)

    def planner(h):
        cfg = planners.PlannerConfig(kind="mppi", num_samples=samples, horizon=h, unroll=min(unroll, h), rollout=rollout)
        fused = learner.fused_rollout(params["theta"], norm, env.reward) if rollout == "fused" else None

        def plan_batch(keys, obs, means):
            return jax.vmap(lambda k, o, m: planners.plan(k, cfg, model, env.reward, o, (), m, rollout_fn=fused)[:2])(
                keys, obs, means)

        def in_scan(keys, obs, means):
            def step(c, k):
                o, m = c
                act, m = plan_batch(jax.random.split(k, batch), o, m)
                o, _ = jax.vmap(model, in_axes=(None, 0, 0))((), o, act)
                return (o, m), ()

            return jax.lax.scan(step, (obs, means), jax.random.split(keys[0], scan_steps))[0]

        return plan_batch, in_scan

    def time_of(fn, args):
        return timed(fn, *args, repeats=7)[1]

    def control_loop_s(fn, keys, obs, means, donate, repeats=50):
        """Median seconds of one robot-style control step: the observation comes from the host
        (numpy), the action goes back to it, the warm-start mean stays on the device and is fed back.
        Plain: as a loop is first written, the previous step's device arrays alive during the call.
        Donated: the mean's buffer is donated to the output and the device action dropped once read,
        so every call sees the same buffer addresses (XLA updates a GPU command buffer's nodes when
        the addresses they were recorded with change)."""
        step = jax.jit(fn, donate_argnums=(2,) if donate else ())
        obs_np, m = np.asarray(obs), jnp.array(means)
        runs = []
        for i in range(5 + repeats):
            t = time.perf_counter()
            act, m = step(keys, obs_np, m)
            np.asarray(act)
            if donate:
                del act
            if i >= 5:
                runs.append(time.perf_counter() - t)
        return float(np.median(runs))

    out = {}
    for h in (horizon, 1):
        keys = jax.random.split(jax.random.PRNGKey(1), batch)
        obs = jax.random.normal(jax.random.PRNGKey(2), (batch, O))
        means = jnp.zeros((batch, h, A))
        per_call, in_scan = planner(h)
        out[h] = (time_of(per_call, (keys, obs, means)), time_of(in_scan, (keys, obs, means)) / scan_steps)
        if h == horizon:
            loop = {d: control_loop_s(per_call, keys, obs, means, d) for d in (False, True)}
    (call_h, scan_h), (call_1, scan_1) = out[horizon], out[1]
    return {"env": env_name, "samples": samples, "horizon": horizon, "batch": batch, "dtype": dtype,
            "unroll": unroll, "rollout": rollout, "device": jax.devices()[0].device_kind, "jax": jax.__version__,
            "per_call_ms": 1e3 * call_h, "in_scan_ms": 1e3 * scan_h, "per_call_h1_ms": 1e3 * call_1,
            "in_scan_h1_ms": 1e3 * scan_1, "control_loop_ms": 1e3 * loop[False],
            "control_loop_donated_ms": 1e3 * loop[True],
            "per_horizon_step_us": 1e6 * (scan_h - scan_1) / max(horizon - 1, 1)}


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m benchmarks.latency", description=runtime.summary(__doc__))
    p.add_argument("--env", default="hc_disabled")
    p.add_argument("--samples", type=int, default=2500)
    p.add_argument("--horizon", type=int, default=15)
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--dtype", choices=MODEL_DTYPES, default="float32")
    p.add_argument("--unroll", type=int, default=1)
    p.add_argument("--scan-steps", type=int, default=32)
    p.add_argument("--rollout", choices=("scan", "fused"), default="scan",
                   help="the planner's rollout: the model's scan over the horizon, or the fused Pallas kernel")
    p.add_argument("--hidden", default="512,512,512")
    p.add_argument("--sweep", action="store_true", help="run each XLA flag set of FLAG_SETS in its own process")
    p.add_argument("--flag-sets", default=",".join(FLAG_SETS),
                   help=f"with --sweep, which of FLAG_SETS to run, comma-separated: {', '.join(FLAG_SETS)}")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    flag_sets = [f for f in args.flag_sets.split(",") if f]
    unknown = [f for f in flag_sets if f not in FLAG_SETS]
    if unknown or not flag_sets:
        p.error(f"unknown --flag-sets {unknown or '(none given)'}; choose from {', '.join(FLAG_SETS)}")
    hidden = tuple(int(h) for h in args.hidden.split(","))
    if not args.sweep:

        runtime.setup()
        row = measure(args.env, args.samples, args.horizon, args.batch, args.dtype, args.unroll, args.scan_steps, hidden,
                      args.rollout)
        row["xla_flags"] = os.environ.get("XLA_FLAGS", "")
        print(json.dumps(row))
        if args.out:
            write_json(args.out, row)
        return row
    rows = []
    child = ["--env", args.env, "--samples", str(args.samples), "--horizon", str(args.horizon),
             "--batch", str(args.batch), "--dtype", args.dtype, "--unroll", str(args.unroll),
             "--scan-steps", str(args.scan_steps), "--hidden", args.hidden, "--rollout", args.rollout]
    for name in flag_sets:
        flags = FLAG_SETS[name]
        env = {**os.environ, "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") + " " + flags).strip()}
        r = subprocess.run([sys.executable, "-m", "benchmarks.latency", *child], env=env, capture_output=True,
                           text=True, timeout=300)
        lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
        row = {"flag_set": name, "flags": flags, **(json.loads(lines[-1]) if lines and r.returncode == 0 else
                                                      {"error": (r.stderr.strip().splitlines() or ["?"])[-1][:300]})}
        rows.append(row)
        print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}), flush=True)
        if args.out:
            write_json(args.out, {"flag_sets": rows})
    return rows


if __name__ == "__main__":
    main()
