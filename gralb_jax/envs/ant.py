"""Ant with a crippled leg (paper appendix B, tasks h-j).

Model: brax's `ant.xml` (gear 150 with ctrl in [-1, 1], i.e. the reference's ctrl [-150, 150] with
gear 1), loaded at run time, with dt = 0.02 s and RK4 as the reference, one physics step per env step.
Observation (41): qpos (15), qvel (14), torso rotation matrix (9), torso subtree centre of mass (3).
Reward (Table 2): (com_x' - com_x) / dt - 0.005 ||a||^2 + 0.05.

Crippling leg k (k = 0..3, actuators 2k and 2k+1 in XML order hip_4, ankle_4, hip_1, ankle_1, hip_2,
ankle_2, hip_3, ankle_3, as the reference) masks its two actuators and halves the radius and length
of its thigh and ankle capsules, each shortened towards its joint, with the foot sphere (the leg's
only colliding geom) moved to the new tip and halved too. The geometry comes from MuJoCo's own
compiler: each crippled variant is compiled once from an edited `MjSpec` and its `geom_size` /
`geom_pos` rows become task data, so per-env crippling is a batched model field, not a recompile.
Body masses stay those of the healthy ant (MJX does not recompute derived mass constants). The
jointless leg bodies are fused into the torso at compile time (`fusestatic`): the same physics.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from gralb_jax.envs import base

DT = 0.02
# leg k -> (thigh geom, ankle geom, foot geom), in actuator order.
LEG_GEOMS = (
    ("rightback_leg_geom", "fourth_ankle_geom", "fourth_foot_geom"),
    ("left_leg_geom", "left_ankle_geom", "left_foot_geom"),
    ("right_leg_geom", "right_ankle_geom", "right_foot_geom"),
    ("back_leg_geom", "third_ankle_geom", "third_foot_geom"),
)
TRAIN_LEGS = (0, 1, 2)  # leg 3 is never crippled in training


@struct.dataclass
class CrippledLegParams:
    action_mask: jax.Array  # [8]
    geom_size: jax.Array  # [ngeom, 3]
    geom_pos: jax.Array  # [ngeom, 3]


class AntEnv(base.MJXEnv):
    name = "ant"
    unbounded_obs = (0, 1, 38, 39)  # the root's x, y and the torso subtree's com x, y
    task_model_fields = ("geom_size", "geom_pos")

    def __init__(self, iterations: int = 4, ls_iterations: int = 10, frame_skip: int = 1):
        self._solver = (iterations, ls_iterations)
        super().__init__(frame_skip)
        self._torso = base.body_id(self.mj_model, "torso")
        # Geometry of [healthy, leg 0, leg 1, leg 2, leg 3]: [5, ngeom, 3].
        variants = [self.mj_model] + [self._build_mj_model(crippled_leg=k) for k in range(4)]
        self._leg_geom_size = jnp.asarray(np.stack([m.geom_size for m in variants]), self.model.geom_size.dtype)
        self._leg_geom_pos = jnp.asarray(np.stack([m.geom_pos for m in variants]), self.model.geom_pos.dtype)

    def _build_mj_model(self, crippled_leg: int | None = None, fusestatic: bool = True):
        spec = mujoco.MjSpec.from_file(base.brax_asset("ant.xml"))
        self._set_solver(spec, DT, mujoco.mjtIntegrator.mjINT_RK4)
        # The four jointless leg bodies become part of the torso (14 bodies -> 10, as brax's loader
        # fuses them): the same rigid bodies, with less kinematics, inertia and com work per step.
        spec.compiler.fusestatic = fusestatic
        if crippled_leg is not None:
            thigh, ankle, foot = (spec.geom(n) for n in LEG_GEOMS[crippled_leg])
            for g in (thigh, ankle):
                start, end = np.asarray(g.fromto[:3]), np.asarray(g.fromto[3:])
                g.fromto = np.concatenate([start, start + 0.5 * (end - start)])
                g.size = [0.5 * g.size[0], 0, 0]
            tip = np.asarray(ankle.fromto[3:])
            foot.pos = tip
            foot.size = [0.5 * foot.size[0], 0, 0]
        return spec.compile()

    @classmethod
    def facts(cls) -> base.EnvFacts:
        """Every ant env reads Table 4's rows."""
        return base.EnvFacts(dt=DT, robot="ant", episode_length={"small": 150, "paper": 500})

    def default_params(self):
        return self.crippled_leg(None)

    def crippled_leg(self, leg) -> CrippledLegParams:
        """Parameters with leg `leg` (0..3, may be traced) crippled, or a healthy ant for None."""
        if leg is None:
            idx, mask = 0, jnp.ones((8,), jnp.float32)
        else:
            leg = jnp.asarray(leg, jnp.int32)
            idx = leg + 1
            act = jnp.arange(8) // 2
            mask = jnp.where(act == leg, 0.0, 1.0).astype(jnp.float32)
        return CrippledLegParams(
            action_mask=mask, geom_size=self._leg_geom_size[idx], geom_pos=self._leg_geom_pos[idx]
        )

    def _apply_task(self, model, params):
        return model.replace(geom_size=params.geom_size, geom_pos=params.geom_pos)

    def _ctrl_mask(self, params):
        return params.action_mask

    def failed(self, obs):
        """Upside down: the torso's z axis points down (the zz entry of its rotation matrix, obs[37])."""
        return obs[..., 37] < 0.0

    def highlight_geoms(self, m, params):
        """The crippled leg."""
        return base.masked_actuator_geoms(m, params.action_mask)

    def observation(self, data):
        rot = data.xmat[self._torso].reshape(-1)
        com = data.subtree_com[self._torso]
        return jnp.concatenate([data.qpos, data.qvel, rot, com]).astype(jnp.float32)

    @staticmethod
    def reward(obs, action, next_obs):
        fwd = (next_obs[..., -3] - obs[..., -3]) / DT
        return fwd - 0.005 * jnp.sum(jnp.square(action), axis=-1) + 0.05

    # ---- task distributions ------------------------------------------------------------------
    def sample_train_task(self, key) -> base.Task:
        leg = jax.random.choice(key, jnp.asarray(TRAIN_LEGS))
        return self.constant_task(self.crippled_leg(leg))

    def test_tasks(self, episode_length: int) -> dict:
        """The paper's test tasks (h)-(j); (j) cripples leg 2 half-way through the episode."""
        half = max(1, episode_length // 2)
        return {
            "h": ("leg 1 crippled, seen in training", self.make_task([(0, self.crippled_leg(1))])),
            "i": ("leg 3 crippled, never seen in training", self.make_task([(0, self.crippled_leg(3))])),
            "j": (
                f"healthy, then leg 2 crippled from step {half}",
                self.make_task([(0, self.crippled_leg(None)), (half, self.crippled_leg(2))]),
            ),
        }
