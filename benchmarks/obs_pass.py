"""Where the like-for-like physics gap with brax goes: the post-step observation pass, and the model.

Our env observes the state after each physics step, so every step runs kinematics and subtree
centres of mass again (brax's env observes once per n_frames = 5 physics steps). This times, in
one run, our env stepping with brax's solver options under three observation passes:
  com_pos:  `mjx.kinematics` + `mjx.com_pos` (`MJXEnv._kinematics`, what the env runs),
  subtree:  `mjx.kinematics` + only the subtree centres of mass, as a multiply-sum with the static
            subtree-membership matrix (a candidate: skips com_pos's cinert / cdof, which the next
            `mjx.step` recomputes anyway),
  none:     no post-step pass (observations read pre-step poses; a lower bound, not an option),
  frames:   the env's pass, with `frame_skip` = brax's n_frames (one observation per n_frames
            physics steps, as brax's env),
  unfused:  (ant only) the env's pass on the ant compiled without `fusestatic` (14 bodies, not 10),
and brax's own MJX env, all in physics steps/s; prints each as a ratio to brax.

  python -m benchmarks.obs_pass --env ant_crippled --batch 8192 --steps 100 [--out FILE]
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import time
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from benchmarks.run import BRAX_NAMES, _with_solver_of, brax_rollout_of, rollout_of, write_json
from gralb_jax import envs, runtime
from gralb_jax.envs.ant import AntEnv
from gralb_jax.envs.base import mjx  # MJX, imported without its prints about the optional Warp backends


def subtree_matrix(m: mujoco.MjModel) -> np.ndarray:
    """[nbody, nbody] float32: S[b, c] = 1 where body c is in the subtree rooted at body b."""
    S = np.zeros((m.nbody, m.nbody), np.float32)
    for c in range(m.nbody):
        b = c
        while True:
            S[b, c] = 1.0
            if b == 0:
                break
            b = int(m.body_parentid[b])
    return S


def subtree_pass(mj_model: mujoco.MjModel):
    """Kinematics + subtree centres of mass only (equal to com_pos's `subtree_com` within rounding)."""
    S = subtree_matrix(mj_model)

    def kin(m, d):
        d = mjx.kinematics(m, d)
        s = jnp.asarray(S, d.xipos.dtype)
        total = jnp.sum(s * m.body_mass, axis=1)
        weighted = jnp.sum(s[:, :, None] * (m.body_mass[:, None] * d.xipos)[None], axis=1)
        com = weighted / jnp.maximum(total, mujoco.mjMINVAL)[:, None]
        return d.replace(subtree_com=jnp.where((total < mujoco.mjMINVAL)[:, None], d.xipos, com))

    return kin


def _unfused_ant():
    class UnfusedAnt(AntEnv):
        def _build_mj_model(self, crippled_leg=None, fusestatic=False):
            return super()._build_mj_model(crippled_leg, fusestatic=False)

    return UnfusedAnt()


def main(argv=None):
    p = argparse.ArgumentParser(description=runtime.summary(__doc__))
    p.add_argument("--env", default="ant_crippled", choices=sorted(BRAX_NAMES))
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)

    from brax import envs as brax_envs


    benv = brax_envs.get_environment(BRAX_NAMES[args.env], backend="mjx")
    n_frames = getattr(benv, "_n_frames", 1)
    env = _with_solver_of(envs.make(args.env), benv.sys.opt)

    variants = {"com_pos": env._kinematics, "subtree": subtree_pass(env.mj_model), "none": lambda m, d: d}

    def ours(kin):
        e = copy.copy(env)
        e._kinematics = kin
        return rollout_of(e)

    keys = jax.random.split(jax.random.PRNGKey(0), args.batch)
    acts = jax.random.uniform(jax.random.PRNGKey(1), (args.batch, args.steps, env.action_size), minval=-1, maxval=1)
    fns = {n: (ours(k), 1) for n, k in variants.items()}
    fns["frames"] = (rollout_of(_with_solver_of(envs.make(args.env), benv.sys.opt, frame_skip=n_frames)), n_frames)
    if args.env == "ant_crippled":
        fns["unfused"] = (rollout_of(_with_solver_of(_unfused_ant(), benv.sys.opt)), 1)
    fns["brax"] = (brax_rollout_of(benv, env.physics_precision), n_frames)
    # Traced here, compiled in parallel threads (XLA compiles off the GIL).
    lowered = {n: jax.jit(f).lower(keys, acts) for n, (f, _) in fns.items()}
    with ThreadPoolExecutor(max_workers=max(1, min(len(lowered), (os.cpu_count() or 2) // 2))) as ex:
        compiled = dict(zip(lowered, ex.map(lambda lo: lo.compile(), lowered.values()), strict=True))
    progs = {n: (compiled[n], fns[n][1]) for n in fns}
    a, b = np.asarray(progs["com_pos"][0](keys, acts)), np.asarray(progs["subtree"][0](keys, acts))
    # Repeats interleaved across the programs, so a drift in the machine's speed hits them alike.
    runs = {n: [] for n in progs}
    for c, _ in progs.values():
        jax.block_until_ready(c(keys, acts))
    for _ in range(args.repeats):
        for n, (c, _) in progs.items():
            t = time.perf_counter()
            jax.block_until_ready(c(keys, acts))
            runs[n].append(time.perf_counter() - t)
    sps = {n: args.batch * args.steps * nf / statistics.median(runs[n]) for n, (_, nf) in progs.items()}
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
