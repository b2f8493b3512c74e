"""The fused (Pallas) rollout kernel against the scan rollout: per-call MPPI time and agreement, per kernel option.

    python -m benchmarks.fused_sweep [--env hc_disabled] [--samples 2500] [--horizon 15] [--dtype bfloat16]
                                     [--batches 1,32] [--configs 32x64x4x1,...] [--out FILE]

A config is block_rows x chunk x num_warps x num_stages. Each row: milliseconds per control step of the
whole MPPI step (one jitted call, batch of envs) with the fused rollout, the scan rollout's (unroll = H)
in the same process, their ratio, compile seconds, and the largest difference of predicted returns
between the fused kernel and the scan rollout at the same dtype, relative to the returns' spread (the
same random model and candidates). A config that fails to compile gets its error on its row. Nothing
is asserted.
"""

from __future__ import annotations

import argparse
import json

from benchmarks.run import planner_program, timed, write_json
from gralb_jax import envs, planners, runtime
from gralb_jax.algorithms.model_based.update_rules import make_grbal
from gralb_jax.configs import MODEL_DTYPES
from gralb_jax.models.normalizer import Normalizer

DEFAULT_CONFIGS = "32x64x4x1,32x64x4x2,64x64x8x2,16x64x4x1,32x128x4x2,64x128x8x3,32x64x8x1"


def parse_configs(text: str):
    out = []
    for c in text.split(","):
        parts = c.split("x")
        if len(parts) != 4 or not all(p.isdigit() for p in parts):
            raise SystemExit(f"--configs: {c!r} is not block_rows x chunk x num_warps x num_stages, e.g. 32x64x4x1")
        b, ch, w, s = map(int, parts)
        out.append({"block_rows": b, "chunk": ch, "num_warps": w, "num_stages": s})
    return out


def return_agreement(env_name, samples, horizon, hidden, dtype, options):
    """max |fused - scan| / std(scan) of predicted returns over `samples` random candidates."""
    import jax
    import jax.numpy as jnp


    env = envs.make(env_name)
    O, A = env.observation_size, env.action_size
    learner = make_grbal(O, A, hidden, 16, 16, 0.01, dtype=jnp.dtype(dtype))
    theta = learner.init(jax.random.PRNGKey(0))["theta"]
    norm = Normalizer.identity(O, A)
    obs0 = 0.1 * jax.random.normal(jax.random.PRNGKey(2), (O,))
    acts = jax.random.uniform(jax.random.PRNGKey(3), (samples, horizon, A), minval=-1.0, maxval=1.0)
    fn = lambda c, x, a: learner.predict(theta, norm, c, x, a)
    scan = jax.jit(lambda o, a: planners.rollout_returns(fn, env.reward, o, (), a, horizon))(obs0, acts)
    fused = jax.jit(learner.fused_rollout(theta, norm, env.reward, **options))(obs0, (), acts)
    spread = float(jnp.std(scan))
    return float(jnp.max(jnp.abs(fused - scan))) / max(spread, 1e-12), spread


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m benchmarks.fused_sweep", description=runtime.summary(__doc__))
    p.add_argument("--env", default="hc_disabled")
    p.add_argument("--samples", type=int, default=2500)
    p.add_argument("--horizon", type=int, default=15)
    p.add_argument("--dtype", choices=MODEL_DTYPES, default="bfloat16")
    p.add_argument("--batches", default="1,32")
    p.add_argument("--hidden", default="512,512,512")
    p.add_argument("--configs", default=DEFAULT_CONFIGS)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    configs = parse_configs(args.configs)
    batches = [int(b) for b in args.batches.split(",") if b]
    hidden = tuple(int(h) for h in args.hidden.split(","))

    import jax


    runtime.setup()
    result = {"device": jax.devices()[0].device_kind, "jax": jax.__version__, "env": args.env,
              "samples": args.samples, "horizon": args.horizon, "dtype": args.dtype, "rows": []}

    def emit(row):
        result["rows"].append(row)
        print(json.dumps({k: (float(f"{v:.4g}") if isinstance(v, float) else v) for k, v in row.items()}), flush=True)
        if args.out:
            write_json(args.out, result)

    scan_ms = {}
    plan_scan, _, example_args = planner_program(args.env, args.samples, args.horizon, hidden, args.dtype, args.horizon)
    for b in batches:
        c, s = timed(plan_scan, *example_args(b), repeats=9)
        scan_ms[b] = 1e3 * s
        emit({"rollout": "scan", "unroll": args.horizon, "batch": b, "ms_per_step": 1e3 * s, "compile_s": c})
    for opt in configs:
        try:
            err, spread = return_agreement(args.env, args.samples, args.horizon, hidden, args.dtype, opt)
            plan_fused, _, _ = planner_program(args.env, args.samples, args.horizon, hidden, args.dtype, "fused", opt)
            for b in batches:
                c, s = timed(plan_fused, *example_args(b), repeats=9)
                emit({"rollout": "fused", **opt, "batch": b, "ms_per_step": 1e3 * s, "compile_s": c,
                      "scan_over_fused": scan_ms[b] / (1e3 * s), "return_err_over_spread": err,
                      "return_spread": spread})
        except Exception as e:  # noqa: BLE001 (a config the compiler rejects is a result, not a crash)
            emit({"rollout": "fused", **opt, "error": f"{type(e).__name__}: {str(e).splitlines()[0][:300]}"})
    return result


if __name__ == "__main__":
    main()
