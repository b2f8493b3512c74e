"""The planner with a perfect model: MPPI / random shooting planning through the env's own physics.

    python -m benchmarks.oracle_planner [--env hc_disabled] [--samples 256] [--horizon 10]
        [--steps 300] [--variants mppi:std:0.1,mppi:absolute:1.0,rs] [--seed 0] [--out FILE]

Each variant (planner:scale:temperature, or rs) runs one episode on one training task drawn from
the seed, planning every step by rolling the true simulator forward from a copy of the current
state: the upper bound a learned model can reach with these planner settings, and the check that
the planner's own settings (temperature, noise) are sane. Prints the episode return per variant.
"""

from __future__ import annotations

import argparse
import json
import time

import jax

from benchmarks.run import write_json
from gralb_jax import envs, planners, runtime


def oracle_return(env_name: str, kind: str, scale: str, temperature: float, samples: int, horizon: int,
                  steps: int, seed: int = 0, noise_std: float = 0.5) -> float:
    """Episode return of `steps` control steps planned through the true physics."""

    env = envs.make(env_name)
    task = env.sample_train_task(jax.random.PRNGKey(seed + 3))
    cfg = planners.PlannerConfig(kind=kind, num_samples=samples, horizon=horizon, temperature=temperature,
                                 temperature_scale=scale, noise_std=noise_std)

    def true_model(state, obs, act):
        nxt = env.step(state, act)
        return nxt.obs, nxt

    def control(c, k):
        s, mean = c
        a, mean, _ = planners.plan(k, cfg, true_model, env.reward, s.obs, s, mean)
        s = env.step(s, a)
        return (s, mean), s.reward

    @jax.jit
    def episode(key):
        s = env.reset(key, task)
        init = (s, planners.init_plan(cfg, env.action_size))
        return jax.lax.scan(control, init, jax.random.split(key, steps))[1].sum()

    return float(episode(jax.random.PRNGKey(seed)))


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m benchmarks.oracle_planner", description=runtime.summary(__doc__))
    p.add_argument("--env", default="hc_disabled")
    p.add_argument("--samples", type=int, default=256)
    p.add_argument("--horizon", type=int, default=10)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--variants", default="mppi:std:0.1,mppi:absolute:1.0,rs")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    runtime.setup()
    rows = []
    for v in args.variants.split(","):
        parts = v.split(":")
        if parts[0] == "rs":
            kind, scale, temp = "rs", "std", 1.0
        elif parts[0] == "mppi" and len(parts) == 3:
            kind, scale, temp = "mppi", parts[1], float(parts[2])
        else:
            raise SystemExit(f"--variants: {v!r} is not mppi:SCALE:TEMPERATURE or rs")
        t = time.perf_counter()
        ret = oracle_return(args.env, kind, scale, temp, args.samples, args.horizon, args.steps, args.seed)
        row = {"env": args.env, "variant": v, "samples": args.samples, "horizon": args.horizon, "steps": args.steps,
               "return": ret, "seconds": time.perf_counter() - t}
        rows.append(row)
        print(json.dumps(row), flush=True)
    if args.out:
        write_json(args.out, {"device": jax.devices()[0].device_kind, "rows": rows})
    return rows


if __name__ == "__main__":
    main()
