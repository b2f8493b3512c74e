"""Return per disabled joint (half-cheetah) or crippled leg (ant), training and held-out alike.

Complements `gralb_jax.eval`'s named test tasks: it shows whether a checkpoint is good on the
training tasks it was meta-trained for, so a low test return can be told apart from a model that
is poor everywhere. Uses the training planner unless --test-planner.
Usage: python experiments/per_part.py CHECKPOINT [CHECKPOINT ...] [--episodes 2] [--out FILE]
"""

from __future__ import annotations

import argparse
import json

import jax
import numpy as np

from gralb_jax import experiment, runtime
from gralb_jax.algorithms.model_based.evaluation import rollouts
from gralb_jax.envs.ant import LEG_GEOMS
from gralb_jax.errors import GralbError


def parts(env):
    """(label, task) for every part the env can disable."""
    if hasattr(env, "disabled_joint"):
        return [(f"joint {j}", env.make_task([(0, env.disabled_joint(j))])) for j in range(env.action_size)]
    if hasattr(env, "crippled_leg"):
        return [(f"leg {k}", env.make_task([(0, env.crippled_leg(k))])) for k in range(len(LEG_GEOMS))]
    raise GralbError(f"{type(env).__name__} has no joints or legs to disable")


def per_part(checkpoint: str, episodes: int, seed: int, test_planner: bool) -> dict:
    exp, state = experiment.load(checkpoint)
    cfg, env = exp.cfg, exp.env
    labelled = parts(env)
    tasks = [t for _, t in labelled for _ in range(episodes)]
    if cfg.num_seeds != 1:
        raise GralbError(f"{checkpoint} holds {cfg.num_seeds} seeds; per_part reads a single-seed run")
    planner = cfg.planner if test_planner else cfg.train_planner
    roll = rollouts(env, exp.learner, planner, exp.learner.M, exp.learner.K, state.params, state.norm, tasks,
                    jax.random.PRNGKey(seed)[None], cfg.trainer.episode_length)
    ret = np.asarray(roll.reward[0].sum(-1)).reshape(len(labelled), episodes)
    return {label: {"return_mean": float(r.mean()), "return_std": float(r.std())} for (label, _), r in zip(labelled, ret, strict=True)}


def main(argv=None):
    p = argparse.ArgumentParser(description=runtime.summary(__doc__))
    p.add_argument("checkpoints", nargs="+")
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--test-planner", action="store_true", help="plan with the test n_A and H")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    out = {}
    for ck in args.checkpoints:
        out[ck] = per_part(ck, args.episodes, args.seed, args.test_planner)
        print(ck, " ".join(f"{k}: {v['return_mean']:.1f}" for k, v in out[ck].items()), flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    try:
        main()
    except GralbError as e:
        raise SystemExit(f"error: {e}") from None
