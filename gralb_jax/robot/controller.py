"""Policies the bridge runs each tick: a trained model with online adaptation and a planner (one
compiled XLA program, compiled ahead of time), and the random-plus-safety data-collection policy.

A policy maps numpy observations to normalised actions; it sees nothing of the transport:

    policy.reset(obs)                 # a new run starts at obs
    action = policy.act(obs)          # [2] in [-1, 1]
    policy.observe(obs, action, next_obs)
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from gralb_jax import planners
from gralb_jax.algorithms.model_based.online import make_control_step
from gralb_jax.envs import millirobot as mr
from gralb_jax.robot import paths
from gralb_jax.transitions import Transitions


class ModelPolicy:
    """GrBAL / MB / MB+DE control of the robot along a desired path: Algorithm 2's control step
    (`online.make_control_step`) with the path-following reward, on the last M transitions.

    The control step is lowered, compiled and run once when the policy is built (the first call of an
    executable also loads it and allocates its buffers, and the first transfers and path lookups warm up),
    so the first tick is as fast as the others. `python -m gralb_jax.robot`'s `load_policy` builds one from a
    checkpoint.
    """

    def __init__(self, learner, params, norm, planner_cfg: planners.PlannerConfig, M: int,
                 trajectory: str = "straight", seed: int = 0):
        self.learner, self.params, self.norm, self.planner_cfg = learner, params, norm, planner_cfg
        self.trajectory = trajectory
        self.M = max(M, 1)
        self.key = jax.random.PRNGKey(seed)
        control_step = make_control_step(learner, planner_cfg)

        def step(params, norm, window, obs, path, mean, key):
            action, mean, _ = control_step(key, params, norm, window, obs, mean,
                                           lambda o, a, n: paths.path_reward(path, o, a, n))
            return action, mean

        window = self._window()
        mean = planners.init_plan(planner_cfg, mr.ACTION_SIZE)
        path = jnp.zeros((paths.LOCAL_POINTS, 2), jnp.float32)
        t0 = time.perf_counter()
        # The warm-start mean is donated: its output reuses the input's buffer, so the addresses a GPU
        # command buffer was recorded with stay valid from tick to tick.
        self._step = jax.jit(step, donate_argnums=(5,)).lower(params, norm, window, jnp.zeros(mr.OBS_SIZE), path,
                                                              mean, self.key).compile()
        self.compile_s = time.perf_counter() - t0
        # One tick's work, its result thrown away; the PRNG key is put back, so the run's actions are those
        # of a policy that never ran it.
        key = self.key
        self.reset(np.zeros(mr.OBS_SIZE, np.float32))
        jax.block_until_ready(self.act(np.zeros(mr.OBS_SIZE, np.float32)))
        self.key = key
        self.reset(np.zeros(mr.OBS_SIZE, np.float32))

    def _window(self) -> Transitions:
        return Transitions(jnp.zeros((self.M, mr.OBS_SIZE)), jnp.zeros((self.M, mr.ACTION_SIZE)),
                           jnp.zeros((self.M, mr.OBS_SIZE)), jnp.zeros((self.M,)))

    def reset(self, obs):
        """Start a run: empty history, the desired path placed at the robot's current pose."""
        x, y, yaw = mr.pose(obs)
        self.path = paths.path_in_world(self.trajectory, float(x), float(y), float(yaw))
        self.hist = {k: np.zeros((self.M, n), np.float32) for k, n in
                     (("obs", mr.OBS_SIZE), ("act", mr.ACTION_SIZE), ("next_obs", mr.OBS_SIZE))}
        self.count = 0
        self.index = 0  # progress along the path
        self.mean = planners.init_plan(self.planner_cfg, mr.ACTION_SIZE)

    def act(self, obs) -> np.ndarray:
        n = min(self.count, self.M)
        mask = np.zeros(self.M, np.float32)
        mask[self.M - n :] = 1.0
        window = Transitions(self.hist["obs"], self.hist["act"], self.hist["next_obs"], mask)
        self.key, k = jax.random.split(self.key)
        self.index, _ = paths.track(self.path, self.index, mr.pose(obs)[:2])
        local = paths.local_path(self.path, self.index)
        action, self.mean = self._step(self.params, self.norm, window, jnp.asarray(obs, jnp.float32),
                                       jnp.asarray(local), self.mean, k)
        return np.asarray(action)

    def observe(self, obs, action, next_obs):
        for k, v in (("obs", obs), ("act", action), ("next_obs", next_obs)):
            self.hist[k] = np.roll(self.hist[k], -1, axis=0)
            self.hist[k][-1] = v
        self.count += 1


class RandomSafePolicy:
    """Uniform random setpoints held for `hold` ticks, overridden by a safety policy that turns the
    robot back towards the centre whenever it is outside `radius` m of it and heading outward."""

    def __init__(self, seed: int = 0, hold: int = 3, radius: float = 0.8, center=(0.0, 0.0)):
        self.rng = np.random.default_rng(seed)
        self.hold, self.radius, self.center = hold, radius, np.asarray(center, np.float64)
        self.t, self.current = 0, np.zeros(2, np.float32)
        self.safety_ticks = 0

    def reset(self, obs):
        self.t = 0

    def act(self, obs) -> np.ndarray:
        x, y, yaw = mr.pose(obs).astype(np.float64)
        if self.t % self.hold == 0:
            self.current = self.rng.uniform(-1.0, 1.0, 2).astype(np.float32)
        self.t += 1
        out = self.center - np.array([x, y])
        if np.linalg.norm(out) > self.radius:
            heading_err = np.arctan2(out[1], out[0]) - yaw
            heading_err = (heading_err + np.pi) % (2 * np.pi) - np.pi
            if abs(heading_err) > np.pi / 4:
                self.safety_ticks += 1
                # Turn in place-ish towards the centre: one side fast, the other slow.
                return np.array([-0.8, 0.8] if heading_err > 0 else [0.8, -0.8], np.float32)
        return self.current

    def observe(self, obs, action, next_obs):
        pass


__all__ = ["ModelPolicy", "RandomSafePolicy"]
