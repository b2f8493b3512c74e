"""Training throughput of the model-free baselines: env steps per second of TRPO, MAML-RL and brax's PPO
as the driver runs them (one compiled iteration each, seeds batched), against brax's own PPO
(`brax.training.agents.ppo.train`) with the same settings, measured in the same run on brax's env of the
same robot (the reference) and on our env through `BraxAdapter`.

    python -m benchmarks.model_free --env hc_disabled --preset small --iterations 5 [--seeds 1] [--out F]

Rows: steps/s of each, and the ratio to brax's PPO on brax's env. brax's figure is its own `training/sps`
of the epochs after the first (the first holds its compilation); ours times iterations after a compiled
warm-up iteration.
"""

from __future__ import annotations

import datetime
import time

import jax
import numpy as np

from benchmarks.run import BRAX_NAMES, write_json
from gralb_jax import envs, experiment, runtime
from gralb_jax.brax_adapter import BraxAdapter, brax_jax_compat
from gralb_jax.configs import get_config
from gralb_jax.errors import GralbError

ALGOS = ("trpo", "maml", "ppo")


def ours(env_name: str, algo: str, preset: str, iterations: int, seeds: int) -> dict:
    cfg = get_config(env_name, algo, preset, num_seeds=seeds, **{"trainer.num_iterations": iterations + 1})
    exp = experiment.build(cfg)
    state = exp.trainer.init(experiment.init_keys(cfg))
    t0 = time.perf_counter()
    step = jax.jit(exp.trainer.iteration, donate_argnums=0).lower(state).compile(
        compiler_options=runtime.compiler_options(False))
    compile_s = time.perf_counter() - t0
    state, _ = step(state)
    jax.block_until_ready(state)
    t0 = time.perf_counter()
    for _ in range(iterations):
        state, m = step(state)
    jax.block_until_ready(state)
    seconds = time.perf_counter() - t0
    steps = iterations * seeds * cfg.steps_per_iteration
    return {"who": f"ours {algo}", "env": env_name, "seeds": seeds, "compile_s": compile_s, "seconds": seconds,
            "env_steps": steps, "steps_per_s": steps / seconds}


def brax_ppo(env, cfg, label: str, epochs: int) -> dict:
    """brax's ppo.train with cfg's PPO settings for `epochs` + 1 training epochs of one training step each."""
    from brax.training.agents.ppo import train as ppo  # noqa: PLC0415 (brax's trainer: only this benchmark)

    per_step, t = cfg.steps_per_iteration, cfg.trainer
    sps = []
    with brax_jax_compat():
        ppo.train(environment=env, num_timesteps=(epochs + 1) * per_step, num_evals=epochs + 2,
                  episode_length=t.episode_length, num_envs=t.num_envs, batch_size=t.batch_size,
                  num_minibatches=t.num_minibatches, num_updates_per_batch=t.num_updates_per_batch,
                  unroll_length=t.unroll_length, discounting=t.discounting, learning_rate=t.learning_rate,
                  entropy_cost=t.entropy_cost, reward_scaling=t.reward_scaling, normalize_observations=True,
                  num_eval_envs=1, run_evals=False, seed=0,
                  progress_fn=lambda step, m: sps.append(float(m["training/sps"])) if "training/sps" in m else None)
    later = sps[1:] or sps
    return {"who": label, "env": cfg.env, "seeds": 1, "epochs_timed": len(later), "steps_per_s": float(np.median(later))}


def bench(env_name: str, preset: str, iterations: int, seeds: int, log=print) -> dict:
    rows = []
    cfg = get_config(env_name, "ppo", preset)
    brax_name = BRAX_NAMES.get(env_name)
    if brax_name:
        from brax import envs as brax_envs  # noqa: PLC0415

        rows.append(brax_ppo(brax_envs.get_environment(brax_name, backend="mjx"), cfg, f"brax ppo.train on brax {brax_name}",
                             iterations))
        log(rows[-1])
    rows.append(brax_ppo(BraxAdapter(envs.make(env_name)), cfg, "brax ppo.train on ours (adapter)", iterations))
    log(rows[-1])
    for algo in ALGOS:
        rows.append(ours(env_name, algo, preset, iterations, seeds))
        log(rows[-1])
    ref = rows[0]["steps_per_s"]
    for r in rows:
        r["over_brax_env"] = r["steps_per_s"] / ref
    return {"bench": "model_free", "env": env_name, "preset": preset, "reference": rows[0]["who"],
            "device": jax.devices()[0].device_kind, "jax": jax.__version__, "date": datetime.date.today().isoformat(),
            "rows": rows}


def table(result: dict) -> str:
    lines = [f"model-free training throughput: {result['env']} {result['preset']} on {result['device']} "
             f"(reference: {result['reference']})", "| who | seeds | env steps/s | / reference |", "| --- | --- | --- | --- |"]
    lines += [f"| {r['who']} | {r['seeds']} | {r['steps_per_s']:.0f} | {r['over_brax_env']:.2f} |" for r in result["rows"]]
    return "\n".join(lines)


def main(argv=None):
    p = runtime.ArgumentParser(prog="python -m benchmarks.model_free", description=runtime.summary(__doc__))
    p.add_argument("--env", default="hc_disabled")
    p.add_argument("--preset", default="small")
    p.add_argument("--iterations", type=int, default=5)
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    if args.iterations < 1 or args.seeds < 1:
        raise GralbError("--iterations and --seeds must be at least 1")
    runtime.setup()
    result = bench(args.env, args.preset, args.iterations, args.seeds)
    print(table(result))
    if args.out:
        write_json(args.out, result)


if __name__ == "__main__":
    runtime.run_cli(main)
