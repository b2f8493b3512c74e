"""Half-cheetah on a pier of floating blocks (paper appendix B, task g).

Eight boxes form a deck from x = -14 m to 62 m; each sits on a vertical slide joint (range
+-0.15 m, stiffness 150 N/m, spring rest set so a block floats level under its own weight), so it
bobs when the cheetah steps on it. The ground plane is visual water with no collision. Per-block
damping and friction are task data (`dof_damping` of the slide joints, `geom_friction` of the
boxes): the paper varies both, the reference only damping (U(0, 10)). The cheetah keeps the
14 kg of the other half-cheetah envs (the reference rescaled it to 2.9 kg by mistake).
Observation (20) and reward are those of `hc_disabled`; the blocks are not observed.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from gralb_jax.envs import base
from gralb_jax.envs.half_cheetah import DT, HalfCheetahEnv

NUM_BLOCKS = 8
X_START, X_END = -14.0, 62.0
BLOCK_HALF = (0.5 * (X_END - X_START) / NUM_BLOCKS, 0.6, 0.1)
BLOCK_MASS = 5.0
STIFFNESS = 150.0
DAMPING_RANGE = (0.0, 10.0)
FRICTION_RANGE = (0.2, 1.0)


@struct.dataclass
class PierParams:
    damping: jax.Array  # [NUM_BLOCKS] slide-joint damping (N s/m)
    friction: jax.Array  # [NUM_BLOCKS] sliding friction of each block's top


class HalfCheetahPierEnv(HalfCheetahEnv):
    name = "half_cheetah_pier"
    # x says which block (each with its own damping and friction) the cheetah stands on.
    unbounded_obs = ()
    task_model_fields = ("dof_damping", "geom_friction")

    def _build_mj_model(self):
        spec = mujoco.MjSpec.from_file(base.brax_asset("half_cheetah.xml"))
        self._set_solver(spec, DT, mujoco.mjtIntegrator.mjINT_EULER)
        # settotalmass=14 would rescale the blocks into the total too (the reference's bug): give the
        # cheetah's bodies the masses and inertias they have in the plain 14 kg model instead.
        plain = spec.compile()
        spec.compiler.settotalmass = -1
        spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_AUTO
        for b in spec.bodies[1:]:
            i = mujoco.mj_name2id(plain, mujoco.mjtObj.mjOBJ_BODY, b.name)
            b.mass, b.inertia, b.ipos = float(plain.body_mass[i]), plain.body_inertia[i], plain.body_ipos[i]
            b.iquat, b.explicitinertial = plain.body_iquat[i], True
        water = spec.geom("floor")
        water.contype, water.conaffinity = 0, 0
        water.rgba = [0.2, 0.4, 0.8, 1.0]
        water.pos = [0.0, 0.0, -0.5]
        # Spring rest offset so each block floats with its top at z = 0 under its own weight.
        sag = BLOCK_MASS * 9.81 / STIFFNESS
        for i in range(NUM_BLOCKS):
            cx = X_START + (2 * i + 1) * BLOCK_HALF[0]
            body = spec.worldbody.add_body(name=f"block{i}", pos=[cx, 0.0, -BLOCK_HALF[2]])
            body.add_joint(name=f"block{i}_slide", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, 1],
                           limited=mujoco.mjtLimited.mjLIMITED_TRUE, range=[-0.15, 0.15],
                           stiffness=STIFFNESS, springref=sag, damping=5.0, armature=0.0)
            body.add_geom(name=f"block{i}_geom", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(BLOCK_HALF),
                          mass=BLOCK_MASS, contype=0, conaffinity=1, friction=[0.4, 0.1, 0.1],
                          rgba=[0.55, 0.4, 0.25, 1.0])
        m = spec.compile()
        return m

    def __init__(self, iterations: int = 4, ls_iterations: int = 10, frame_skip: int = 1):
        super().__init__(iterations, ls_iterations, frame_skip)
        m = self.mj_model
        self._slide_dofs = np.array([m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"block{i}_slide")]
                                     for i in range(NUM_BLOCKS)])
        self._block_geoms = np.array([base.geom_id(m, f"block{i}_geom") for i in range(NUM_BLOCKS)])
        self._cheetah_qpos = np.arange(9)  # the cheetah's joints come first; block slides after
        self._cheetah_qvel = np.arange(9)

    def default_params(self):
        return PierParams(damping=jnp.full((NUM_BLOCKS,), 5.0, jnp.float32),
                          friction=jnp.full((NUM_BLOCKS,), 0.4, jnp.float32))

    def _apply_task(self, model, params):
        damping = model.dof_damping.at[self._slide_dofs].set(params.damping.astype(model.dof_damping.dtype))
        friction = model.geom_friction.at[self._block_geoms, 0].set(params.friction.astype(model.geom_friction.dtype))
        return model.replace(dof_damping=damping, geom_friction=friction)

    def _ctrl_mask(self, params):
        return jnp.ones((6,), jnp.float32)

    def highlight_geoms(self, m, params):
        """Nothing: every joint works; the terrain is the task."""
        return np.zeros((0,), np.int64)

    def observation(self, data):
        com = data.subtree_com[self._torso]
        q, v = data.qpos[self._cheetah_qpos], data.qvel[self._cheetah_qvel]
        return jnp.concatenate([q[1:], v, com]).astype(jnp.float32)

    def sample_train_task(self, key) -> base.Task:
        k1, k2 = jax.random.split(key)
        return self.constant_task(PierParams(
            damping=jax.random.uniform(k1, (NUM_BLOCKS,), minval=DAMPING_RANGE[0], maxval=DAMPING_RANGE[1]),
            friction=jax.random.uniform(k2, (NUM_BLOCKS,), minval=FRICTION_RANGE[0], maxval=FRICTION_RANGE[1]),
        ))

    def test_tasks(self, episode_length: int) -> dict:
        # One fixed draw (seeded numpy, independent of JAX's PRNG) of block properties.
        rng = np.random.default_rng(2019)
        params = PierParams(damping=jnp.asarray(rng.uniform(*DAMPING_RANGE, NUM_BLOCKS), jnp.float32),
                            friction=jnp.asarray(rng.uniform(*FRICTION_RANGE, NUM_BLOCKS), jnp.float32))
        desc = "fixed blocks: damping " + " ".join(f"{d:.1f}" for d in np.asarray(params.damping))
        return {"g": (desc, self.make_task([(0, params)]))}
