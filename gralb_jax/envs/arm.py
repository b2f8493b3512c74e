"""7-DoF arm carrying an object to a goal under a perturbation force (paper appendix B, k-m).

Model: brax's `pusher.xml` (the PR2-like 7-DoF arm, ctrl in [-2, 2], gravity off), loaded at run
time and edited with MjSpec: the pusher's loose object is replaced by a 1 kg box welded beyond
the palm, and the goal is a body on three slide joints held at [0.3, 0.15, 0] (as the reference,
whose qpos holds the 3 target slides). dt = 0.02 s, Euler, as the reference.
Observation (23): qpos (7 arm + 3 target), qvel (10), object - goal (3).
Reward (Table 2): -||ee - g||^2, with ee the held object's position. The reference's variant is
-||ee - g|| - 0.005 ||a||^2 (distance, not squared, plus an action cost).
Task: `force` [3], a world-frame force on the object applied through `xfrc_applied` every step.
Training forces point down with magnitude m * g, g ~ U(0.1, 2) (the reference's "gravity" on the
object); (k) g = 0.3, (l) g = 6 (3x the strongest in training), (m) g redrawn from the training
range every 50 steps.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from gralb_jax.envs import base

DT = 0.02
GOAL = (0.3, 0.15, 0.0)
OBJECT_MASS = 1.0
G_TRAIN = (0.1, 2.0)
SWITCH_EVERY = 50


@struct.dataclass
class ForceParams:
    force: jax.Array  # [3] world-frame force (N) on the object


def _down(g) -> ForceParams:
    return ForceParams(force=jnp.asarray([0.0, 0.0, -OBJECT_MASS * g], jnp.float32))


class ArmEnv(base.MJXEnv):
    name = "arm"
    num_segments = 16  # (m) switches every 50 steps: up to 800 steps per episode
    task_data_fields = ("xfrc_applied",)

    def __init__(self, iterations: int = 4, ls_iterations: int = 10, frame_skip: int = 1):
        self._solver = (iterations, ls_iterations)
        super().__init__(frame_skip)
        m = self.mj_model
        self._object = base.body_id(m, "object")
        self._goal_qpos = np.array([m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)]
                                    for n in ("goal_slidex", "goal_slidey", "goal_slidez")])
        # The target slides start exactly at the goal and are never perturbed.
        self.reset_noise_mask_q[self._goal_qpos] = 0.0
        self.reset_noise_mask_v[self._goal_qpos] = 0.0

    def _build_mj_model(self):
        spec = mujoco.MjSpec.from_file(base.brax_asset("pusher.xml"))
        self._set_solver(spec, DT, mujoco.mjtIntegrator.mjINT_EULER)
        spec.delete(spec.body("object"))
        spec.delete(spec.body("goal"))
        tips = spec.body("tips_arm")
        obj = tips.add_body(name="object", pos=[0.15, 0.0, 0.0])
        obj.add_geom(name="object_geom", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.03, 0.03, 0.03],
                     mass=OBJECT_MASS, contype=0, conaffinity=0, rgba=[0.2, 0.7, 0.2, 1])
        goal = spec.worldbody.add_body(name="goal", pos=[0.0, 0.0, 0.0])
        for axis, name in (([1, 0, 0], "goal_slidex"), ([0, 1, 0], "goal_slidey"), ([0, 0, 1], "goal_slidez")):
            goal.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=axis, damping=0.5,
                           limited=mujoco.mjtLimited.mjLIMITED_FALSE)
        goal.add_geom(name="goal_geom", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.04, 0, 0], mass=1.0,
                      contype=0, conaffinity=0, rgba=[1, 0, 0, 0.5])
        for g in spec.geoms:  # the arm moves in free space: no contacts at all
            g.contype, g.conaffinity = 0, 0
        m = spec.compile()
        for n, v in zip(("goal_slidex", "goal_slidey", "goal_slidez"), GOAL, strict=True):
            m.qpos0[m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)]] = v
        return m

    @classmethod
    def facts(cls) -> base.EnvFacts:
        """Table 5's rows."""
        return base.EnvFacts(dt=DT, robot="arm", episode_length={"small": 150, "paper": 500})

    def default_params(self):
        return _down(0.0)

    def _apply_task_data(self, data, params):
        xfrc = data.xfrc_applied.at[self._object, :3].set(params.force.astype(data.xfrc_applied.dtype))
        return data.replace(xfrc_applied=xfrc)

    def highlight_geoms(self, m, params):
        """The object, while a force acts on it."""
        if float(np.abs(np.asarray(params.force)).sum()) == 0:
            return np.zeros((0,), np.int64)
        return np.asarray([base.geom_id(m, "object_geom")], np.int64)

    def observation(self, data):
        obj = data.xpos[self._object]
        goal = data.qpos[self._goal_qpos]
        return jnp.concatenate([data.qpos, data.qvel, obj - goal]).astype(jnp.float32)

    @staticmethod
    def reward(obs, action, next_obs):
        return -jnp.sum(jnp.square(next_obs[..., -3:]), axis=-1)

    def sample_train_task(self, key) -> base.Task:
        return self.sample_force_task(key, *G_TRAIN)

    def sample_force_task(self, key, g_min: float, g_max: float) -> base.Task:
        """A constant downward force m * g with g ~ U(g_min, g_max) (Fig. 7's training force ranges)."""
        g = jax.random.uniform(key, (), minval=g_min, maxval=g_max)
        return self.constant_task(_down(g))

    def test_tasks(self, episode_length: int) -> dict:
        n = min(self.num_segments, -(-episode_length // SWITCH_EVERY))
        gs = np.random.default_rng(2019).uniform(*G_TRAIN, n)
        return {
            "k": ("constant low force, g = 0.3", self.make_task([(0, _down(0.3))])),
            "l": ("force 3x the strongest in training, g = 6", self.make_task([(0, _down(6.0))])),
            "m": (f"g redrawn from U(0.1, 2) every {SWITCH_EVERY} steps",
                  self.make_task([(SWITCH_EVERY * i, _down(float(g))) for i, g in enumerate(gs)])),
        }
