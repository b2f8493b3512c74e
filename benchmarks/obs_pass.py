"""Cost of the post-step observation pass, in the like-for-like physics comparison with brax.

Our env observes the state after each physics step, so every step runs kinematics and subtree
centres of mass again (brax's env observes once per n_frames = 5 physics steps). This times, in
one run, our env stepping with brax's solver options under three observation passes:
  com_pos:  `mjx.kinematics` + `mjx.com_pos` (the pass before session 9),
  subtree:  `mjx.kinematics` + subtree centres of mass as one product (`MJXEnv._kinematics`, now),
  none:     no post-step pass (observations read pre-step poses; a lower bound, not an option),
and brax's own MJX env, all in physics steps/s; prints each as a ratio to brax.

  python -m benchmarks.obs_pass --env ant_crippled --batch 8192 --steps 100 [--out FILE]
"""

from __future__ import annotations

import argparse
import copy
import json
import os

import jax
import numpy as np
from mujoco import mjx

from benchmarks.run import BRAX_NAMES, _with_solver_of, median_run_s, write_json


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="ant_crippled", choices=sorted(BRAX_NAMES))
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)

    from brax import envs as brax_envs

    from gralb_jax import envs

    benv = brax_envs.get_environment(BRAX_NAMES[args.env], backend="mjx")
    n_frames = getattr(benv, "_n_frames", 1)
    env = _with_solver_of(envs.make(args.env), benv.sys.opt)

    def com_pos(m, d):
        return mjx.com_pos(m, mjx.kinematics(m, d))

    variants = {"com_pos": com_pos, "subtree": env._kinematics, "none": lambda m, d: d}

    def ours(kin):
        e = copy.copy(env)
        e._kinematics = kin

        def run(keys, acts):
            def one(k, a_seq):
                s = e.reset(k, e.constant_task())
                return jax.lax.scan(lambda s, a: (e.step(s, a), ()), s, a_seq)[0].obs

            return jax.vmap(one)(keys, acts)

        return run

    def theirs(keys, acts):
        def one(k, a_seq):
            s = benv.reset(k)
            return jax.lax.scan(lambda s, a: (benv.step(s, a), ()), s, a_seq)[0].obs

        with jax.default_matmul_precision(env.physics_precision):
            return jax.vmap(one)(keys, acts)

    keys = jax.random.split(jax.random.PRNGKey(0), args.batch)
    acts = jax.random.uniform(jax.random.PRNGKey(1), (args.batch, args.steps, env.action_size), minval=-1, maxval=1)
    progs = {n: (jax.jit(ours(k)).lower(keys, acts).compile(), 1) for n, k in variants.items()}
    progs["brax"] = (jax.jit(theirs).lower(keys, acts).compile(), n_frames)
    a, b = np.asarray(progs["com_pos"][0](keys, acts)), np.asarray(progs["subtree"][0](keys, acts))
    sps = {n: args.batch * args.steps * nf / median_run_s(c, keys, acts, repeats=args.repeats)
           for n, (c, nf) in progs.items()}
    dev = jax.devices()[0]
    row = {"bench": "obs_pass", "env": args.env, "device": dev.device_kind, "batch": args.batch, "steps": args.steps,
           "physics_steps_per_s": sps, "ratio_over_brax": {n: v / sps["brax"] for n, v in sps.items() if n != "brax"},
           "max_obs_diff_subtree_vs_com_pos": float(np.abs(a - b).max())}
    print(json.dumps(row))
    if args.out:
        write_json(os.path.abspath(args.out), row)
    return row


if __name__ == "__main__":
    main()
