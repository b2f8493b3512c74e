"""Half-cheetah with a disabled joint (paper appendix B, tasks a-c).

Model: brax's `half_cheetah.xml` (total mass 14 kg, gears 120/90/60/120/60/30, ctrl in [-1, 1]),
loaded at run time, with dt = 0.01 s (Euler) and one physics step per env step as the reference.
Observation (20): qpos[1:] (8), qvel (9), torso subtree centre of mass (3).
Reward (Table 2): (com_x' - com_x) / dt - 0.05 ||a||^2, computed from observations so the planner
uses the very same function on predicted observations.
Task: `action_mask` [6]; a disabled joint's action is zeroed inside the env.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
from flax import struct

from gralb_jax.envs import base

DT = 0.01
TRAIN_JOINTS = (1, 2, 3, 4, 5)  # joint 0 (bthigh) is never disabled in training


@struct.dataclass
class DisabledJointParams:
    action_mask: jax.Array  # [6] float32, 0 for the disabled joint


def _reward(obs, action, next_obs, dt, ctrl_cost):
    return (next_obs[..., -3] - obs[..., -3]) / dt - ctrl_cost * jnp.sum(jnp.square(action), axis=-1)


class HalfCheetahEnv(base.MJXEnv):
    name = "half_cheetah"
    unbounded_obs = (17,)  # the torso subtree's com x

    def __init__(self, iterations: int = 4, ls_iterations: int = 10, frame_skip: int = 1):
        self._solver = (iterations, ls_iterations)
        super().__init__(frame_skip)
        self._torso = base.body_id(self.mj_model, "torso")

    def _build_mj_model(self):
        spec = mujoco.MjSpec.from_file(base.brax_asset("half_cheetah.xml"))
        self._set_solver(spec, DT, mujoco.mjtIntegrator.mjINT_EULER)
        return spec.compile()

    @classmethod
    def facts(cls) -> base.EnvFacts:
        """Every half-cheetah env reads Table 3's rows."""
        return base.EnvFacts(dt=DT, robot="half_cheetah", episode_length={"small": 150, "paper": 1000})

    def default_params(self):
        return DisabledJointParams(action_mask=jnp.ones((6,), jnp.float32))

    def disabled_joint(self, joint: int | None) -> DisabledJointParams:
        mask = jnp.ones((6,), jnp.float32)
        if joint is not None:
            mask = mask.at[joint].set(0.0)
        return DisabledJointParams(action_mask=mask)

    def _ctrl_mask(self, params):
        return params.action_mask

    def failed(self, obs):
        """Flipped: the torso pitched past vertical (obs[1] is the root's pitch angle)."""
        return jnp.abs(obs[..., 1]) > jnp.pi / 2

    def highlight_geoms(self, m, params):
        """The disabled joint's body (and the body below it)."""
        return base.masked_actuator_geoms(m, params.action_mask)

    def observation(self, data):
        com = data.subtree_com[self._torso]
        return jnp.concatenate([data.qpos[1:], data.qvel, com]).astype(jnp.float32)

    @staticmethod
    def reward(obs, action, next_obs):
        return _reward(obs, action, next_obs, DT, 0.05)

    # ---- task distributions ------------------------------------------------------------------
    def sample_train_task(self, key) -> base.Task:
        joint = jax.random.choice(key, jnp.asarray(TRAIN_JOINTS))
        mask = jnp.ones((6,), jnp.float32).at[joint].set(0.0)
        return self.constant_task(DisabledJointParams(action_mask=mask))

    def test_tasks(self, episode_length: int) -> dict:
        """The paper's test tasks (a)-(c); (c) switches every third of the episode."""
        third = max(1, episode_length // 3)
        return {
            "a": ("joint 2 (bfoot) disabled, seen in training", self.make_task([(0, self.disabled_joint(2))])),
            "b": ("joint 0 (bthigh) disabled, never seen in training", self.make_task([(0, self.disabled_joint(0))])),
            "c": (
                f"disabled joint switches 5 -> 1 -> 3 at steps 0, {third}, {2 * third}",
                self.make_task(
                    [(0, self.disabled_joint(5)), (third, self.disabled_joint(1)), (2 * third, self.disabled_joint(3))]
                ),
            ),
        }
