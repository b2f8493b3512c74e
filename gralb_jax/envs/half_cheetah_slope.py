"""Half-cheetah on sloped terrain (paper appendix B, tasks d-f).

The floor is a height field that varies along x only (2 rows x `num_cols` columns over
x in [X_MIN, X_MAX]); the terrain profile is task data (`hfield_data` in the batched model), so one
vmapped batch holds different terrains and nothing recompiles. The cheetah cannot observe the
incline: observation, reward, dt and actuation are those of `hc_disabled` (all joints enabled).

Training terrains follow the reference: six ramps of about 2 m between x = 1 and 13 m, each
randomly up or down (the first two up), with total relief h ~ U(0.2, 1.0) m split over the
ramps by random weights U(0.2, 0.6). Test terrains: (d) gentle, one long up-slope rising 1 m;
(e) hill, up then down, 0.6 m; (f) steep, rising 4 m.

Known difference: MJX collides capsules with a height field through convex prisms, C MuJoCo with
its own hfield routine; trajectories agree until the first ground contact and then drift apart
(0.04 rad in qpos within 10 steps of contact, also in float64), so this env is not checked
step-for-step against the C engine as the flat-floor envs are.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from gralb_jax.envs import base
from gralb_jax.envs.half_cheetah import DT, HalfCheetahEnv

X_MIN, X_MAX = -5.0, 35.0
NUM_COLS = 321  # 0.125 m cells: coarse enough for MJX's hfield collider, fine enough for 2 m ramps
MAX_HEIGHT = 6.0  # elevation scale of the hfield: data in [0, 1] times this
DEPTH = 1.0  # hfield data 0 is at z = -DEPTH, so terrains may dip 1 m below the start
RAMP_START, RAMP_END, NUM_RAMPS = 1.0, 13.0, 6


@struct.dataclass
class SlopeParams:
    heights: jax.Array  # [NUM_COLS] terrain height (m) at each column along x


def column_x() -> np.ndarray:
    return np.linspace(X_MIN, X_MAX, NUM_COLS)


def ramp_profile(knots_x, knots_h) -> jax.Array:
    """Piecewise-linear terrain through (knots_x, knots_h), flat outside: [NUM_COLS]."""
    return jnp.interp(jnp.asarray(column_x()), jnp.asarray(knots_x), jnp.asarray(knots_h))


class HalfCheetahSlopeEnv(HalfCheetahEnv):
    name = "half_cheetah_slope"
    # x says where on the task's terrain profile the cheetah stands: information, not only growth.
    unbounded_obs = ()
    task_model_fields = ("hfield_data",)

    def _build_mj_model(self):
        spec = mujoco.MjSpec.from_file(base.brax_asset("half_cheetah.xml"))
        self._set_solver(spec, DT, mujoco.mjtIntegrator.mjINT_EULER)
        hf = spec.add_hfield()
        hf.name = "terrain"
        half = 0.5 * (X_MAX - X_MIN)
        hf.size = [half, 1.0, MAX_HEIGHT, 0.5]
        hf.nrow, hf.ncol = 2, NUM_COLS
        hf.userdata = [0.0] * (2 * NUM_COLS)
        floor = spec.geom("floor")
        floor.type = mujoco.mjtGeom.mjGEOM_HFIELD
        floor.hfieldname = "terrain"
        floor.pos = [X_MIN + half, 0.0, -DEPTH]
        return spec.compile()

    def default_params(self):
        return SlopeParams(heights=jnp.zeros((NUM_COLS,), jnp.float32))

    def _apply_task(self, model, params):
        data = jnp.tile((params.heights + DEPTH) / MAX_HEIGHT, 2).astype(model.hfield_data.dtype)
        return model.replace(hfield_data=jnp.clip(data, 0.0, 1.0))

    def _ctrl_mask(self, params):
        return jnp.ones((6,), jnp.float32)

    def highlight_geoms(self, m, params):
        """Nothing: every joint works; the terrain is the task."""
        return np.zeros((0,), np.int64)

    def sample_train_task(self, key) -> base.Task:
        k_sign, k_w, k_h = jax.random.split(key, 3)
        sign = jnp.where(jax.random.bernoulli(k_sign, 0.5, (NUM_RAMPS,)), 1.0, -1.0).at[:2].set(1.0)
        w = jax.random.uniform(k_w, (NUM_RAMPS,), minval=0.2, maxval=0.6)
        relief = jax.random.uniform(k_h, (), minval=0.2, maxval=1.0)
        steps = sign * w / jnp.sum(w) * relief
        h = jnp.concatenate([jnp.zeros(1), jnp.cumsum(steps)])  # |h| <= relief <= 1 m = DEPTH
        xs = jnp.linspace(RAMP_START, RAMP_END, NUM_RAMPS + 1)
        heights = jnp.interp(jnp.asarray(column_x()), xs, h)
        return self.constant_task(SlopeParams(heights=heights.astype(jnp.float32)))

    def test_tasks(self, episode_length: int) -> dict:
        def task(xs, hs):
            return self.make_task([(0, SlopeParams(heights=ramp_profile(xs, hs).astype(jnp.float32)))])

        return {
            "d": ("gentle up-slope rising 1 m from x=1 to 13 m", task([1.0, 13.0], [0.0, 1.0])),
            "e": ("hill: up 0.6 m to x=7 m, then down to 0 at x=13 m", task([1.0, 7.0, 13.0], [0.0, 0.6, 0.0])),
            "f": ("steep up-slope rising 4 m from x=1 to 13 m", task([1.0, 13.0], [0.0, 4.0])),
        }
