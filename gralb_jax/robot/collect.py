"""Collect millirobot training data with the random policy plus the safety policy (Appendix C).

    python -m gralb_jax.robot collect --out data/millirobot --minutes 30            # simulated robot
    python -m gralb_jax.robot collect --out data/carpet --minutes 30 \
        --robot udp://ROBOT_IP:9000 --condition carpet                                # a real robot

With the simulated robot, every training terrain (carpet, styrofoam, turf) gets `--minutes` of data,
run in-process faster than real time. With `--robot`, the bridge's 10 Hz loop drives the robot over
the protocol for `--minutes`, one recorded episode per `--episode-s`. Either way the folder holds a
dataset in the `millirobot.SCHEMA` format that `make train ENV=millirobot` reads.
"""

from __future__ import annotations

import glob
import os
import time

import numpy as np

from gralb_jax import runtime
from gralb_jax.envs import millirobot as mr
from gralb_jax.robot.bridge import Bridge, RobotStopped
from gralb_jax.robot.controller import RandomSafePolicy
from gralb_jax.robot.sim import TRAIN_TERRAINS, MillirobotSim
from gralb_jax.robot.transport import open_transport


def run_episode(sim: MillirobotSim, policy, ticks: int):
    """Drive the in-process sim for `ticks` control periods; returns (states [T+1, 24], setpoints [T, 2], xy [T+1, 2])."""
    obs = np.asarray(mr.observation(sim.state()))
    policy.reset(obs)
    states, setpoints, xy = [obs], [], [sim.true_pose()[:2]]
    for _ in range(ticks):
        action = np.asarray(policy.act(obs), np.float32)
        setpoint = sim.set_setpoint(mr.to_setpoint(action))
        sim.advance(mr.CONTROL_DT)
        nxt = np.asarray(mr.observation(sim.state()))
        policy.observe(obs, action, nxt)
        states.append(nxt)
        setpoints.append(setpoint)
        xy.append(sim.true_pose()[:2])
        obs = nxt
    return np.stack(states), np.stack(setpoints), np.stack(xy)


def collect_sim(out: str, minutes: float, terrains=TRAIN_TERRAINS, episode_s: float = 60.0, seed: int = 0,
                log=print, progress: bool = True) -> dict:
    """`minutes` of random+safety data on each terrain, in episodes of `episode_s` seconds."""
    index = len(glob.glob(os.path.join(out, "episode_*.npz")))
    ticks = int(round(episode_s / mr.CONTROL_DT))
    episodes = max(1, int(round(minutes * 60 / episode_s)))
    t0 = time.perf_counter()
    for ti, terrain in enumerate(terrains):
        sim = MillirobotSim(terrain, seed=seed + 1000 * ti)
        policy = RandomSafePolicy(seed=seed + 1000 * ti)
        rng = np.random.default_rng(seed + ti)
        for _ in runtime.Bar(range(episodes), episodes, f"collecting on {terrain} ({episode_s:g} s episodes)",
                             progress):
            sim.reset(yaw=float(rng.uniform(-np.pi, np.pi)))
            states, setpoints, _ = run_episode(sim, policy, ticks)
            mr.write_episode(out, index, states, setpoints, terrain, {"policy": "random+safety", "seed": seed})
            index += 1
        log(f"collected {episodes * episode_s / 60:.1f} min on {terrain} "
            f"(safety policy active {policy.safety_ticks} of {episodes * ticks} ticks)")
    return {"episodes": index, "seconds": time.perf_counter() - t0}


def collect_robot(url: str, out: str, minutes: float, episode_s: float = 60.0, condition: str = "unknown",
                  seed: int = 0, log=print, progress: bool = True) -> int:
    """About `minutes` of random+safety data from the robot at `url`, through the bridge's 10 Hz loop,
    one recorded episode per `episode_s` seconds; returns the number of episodes in `out`."""
    link = open_transport(url)
    policy = RandomSafePolicy(seed)
    index = len(glob.glob(os.path.join(out, "episode_*.npz")))
    try:
        n = max(1, int(round(minutes * 60 / episode_s)))
        for _ in runtime.Bar(range(n), n, f"collecting from {url} ({episode_s:g} s episodes)", progress):
            run_dir = os.path.join(out, "runs", f"{index:05d}")
            bridge = Bridge(link, policy, record=run_dir, condition=condition)
            try:
                bridge.run(duration_s=episode_s)
            finally:
                ep = os.path.join(run_dir, "episode_00000.npz")
                if os.path.exists(ep):
                    with np.load(ep) as z:
                        mr.write_episode(out, index, z["states"], z["setpoints"], condition,
                                         {"policy": "random+safety", "record": run_dir})
                    index += 1
    except RobotStopped:
        log(f"collection ended early; {index} episodes in {out}")
        raise
    finally:
        link.close()
    return index
