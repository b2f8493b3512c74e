"""Shift families: tasks whose physics move beyond the training distribution by a scalar shift level.

The protocols of CaDM (Lee et al., ICML 2020) and T-MCL (Seo et al., NeurIPS 2020), where GrBAL and ReBAL
are tested on dynamics outside their training range. Level 0 is the training distribution, level 1
moderate and level 2 extreme shifts:

  hc_mass_damping   every body mass x m and every joint damping x d, m and d drawn independently from
                    level 0 {0.75, 0.85, 1.0, 1.15, 1.25}, level 1 {0.4, 0.5, 1.5, 1.6},
                    level 2 {0.2, 0.3, 1.7, 1.8}
  hc_unseen_joint   one joint disabled: level 0 one of joints 0-3 (the training set), level 1 joint 4 or 5,
                    level 2 joints 4 and 5 at once
  ant_mass          legs 0-1's body masses x s and legs 2-3's x 1/s (legs in actuator order, as
                    `ant.AntEnv`): level 0 s in {0.85, 0.9, 0.95, 1.0}, level 1 {0.4, 0.5, 0.6},
                    level 2 {0.2, 0.3}

The level is data: `sample_task(key, level)` takes a traced level and the value sets as one padded table,
so one compiled program serves every level. Masses are scaled as CaDM scales them (`body_mass` only):
inertias and the compiler's derived constants (`body_invweight0`, `dof_invweight0`, subtree masses) stay
those of the nominal model, in MJX and in the C engine alike (`apply_task_to_mj_model` writes the same
fields). Each env's named test tasks are `<level><letter>` ("0a" ... "2d"), and `task_level(name)` is the
level of a named task (or of a validation draw, level 0).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gralb_jax.envs import base
from gralb_jax.envs.ant import AntEnv
from gralb_jax.envs.half_cheetah import DisabledJointParams, HalfCheetahEnv
from gralb_jax.errors import GralbError

LEVEL_NAMES = ("training", "moderate", "extreme")

HC_SCALES = ((0.75, 0.85, 1.0, 1.15, 1.25), (0.4, 0.5, 1.5, 1.6), (0.2, 0.3, 1.7, 1.8))
# Each level's four named test tasks cover its four quadrants (light or heavy, weak or strong damping),
# as (mass scale, damping scale).
HC_TEST = ((((0.75, 0.85), (0.85, 1.25), (1.25, 0.75), (1.15, 1.15))),
           (((0.4, 0.5), (0.5, 1.6), (1.6, 0.4), (1.5, 1.5))),
           (((0.2, 0.3), (0.3, 1.8), (1.8, 0.2), (1.7, 1.7))))
JOINT_SETS = (((0,), (1,), (2,), (3,)), ((4,), (5,)), ((4, 5),))
ANT_SCALES = ((0.85, 0.9, 0.95, 1.0), (0.4, 0.5, 0.6), (0.2, 0.3))


def level_table(sets) -> tuple[np.ndarray, np.ndarray]:
    """(values [L, n_max] padded with each level's first value, counts [L]) of per-level value sets."""
    n = max(len(s) for s in sets)
    return (np.asarray([list(s) + [s[0]] * (n - len(s)) for s in sets], np.float32),
            np.asarray([len(s) for s in sets], np.int32))


def draw(key: jax.Array, table: tuple[np.ndarray, np.ndarray], level) -> jax.Array:
    """One entry drawn uniformly from the set of `level` (a scalar, may be traced) of `table` (`level_table`):
    values [L, n_max, ...] padded, counts [L]."""
    values, counts = (jnp.asarray(t) for t in table)
    level = jnp.asarray(level, jnp.int32)
    i = jax.random.randint(key, (), 0, counts[level])
    return values[level, i]


def _check_level(level) -> None:
    if isinstance(level, (int, np.integer)) and int(level) not in range(len(LEVEL_NAMES)):
        raise GralbError(f"shift level must be 0, 1 or 2, got {level!r}")


def _named(letters_per_level) -> dict:
    """{'0a': (level, item), ...}: each level's items named by the level and a letter."""
    return {f"{lvl}{chr(ord('a') + i)}": (lvl, item) for lvl, items in enumerate(letters_per_level)
            for i, item in enumerate(items)}


class ShiftFamily:
    """What a shift family adds to its env: the level of each named task and a draw at a given level."""

    shift_levels = LEVEL_NAMES

    def sample_task(self, key: jax.Array, level) -> base.Task:
        """One task drawn at shift `level` (0 = the training distribution; vmap over keys for many)."""
        raise NotImplementedError

    def sample_train_task(self, key) -> base.Task:
        return self.sample_task(key, 0)

    def task_level(self, name: str) -> int:
        """The shift level of named test task `name` ("1c" -> 1); validation draws ("v3") are level 0."""
        if name.startswith("v") and name[1:].isdigit():
            return 0
        if name[:1].isdigit() and int(name[0]) < len(LEVEL_NAMES) and name in self._names():
            return int(name[0])
        raise GralbError(f"{self.name}: no test task named {name!r}; choose from {sorted(self._names())}")

    def _names(self) -> dict:
        raise NotImplementedError


class PhysicalShift(ShiftFamily):
    """A shift of physical parameters (masses, dampings): every actuator works and no body is drawn apart."""

    def _ctrl_mask(self, params):
        return jnp.ones((self.action_size,), jnp.float32)

    def highlight_geoms(self, m, params):
        return np.zeros((0,), np.int64)


@struct.dataclass
class MassDampingParams:
    mass_scale: jax.Array  # scalar: every body's mass times this
    damping_scale: jax.Array  # scalar: every joint's damping times this


class HalfCheetahMassDampingEnv(PhysicalShift, HalfCheetahEnv):
    """The half-cheetah with every body mass x m and every joint damping x d (CaDM's HalfCheetah)."""

    name = "hc_mass_damping"
    task_model_fields = ("body_mass", "dof_damping")

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._mass0 = jnp.asarray(self.mj_model.body_mass, self.model.body_mass.dtype)
        self._damping0 = jnp.asarray(self.mj_model.dof_damping, self.model.dof_damping.dtype)

    def default_params(self):
        return self.scaled(1.0, 1.0)

    def scaled(self, mass_scale, damping_scale) -> MassDampingParams:
        return MassDampingParams(mass_scale=jnp.asarray(mass_scale, jnp.float32),
                                 damping_scale=jnp.asarray(damping_scale, jnp.float32))

    def _apply_task(self, model, params):
        return model.replace(body_mass=self._mass0 * params.mass_scale.astype(self._mass0.dtype),
                             dof_damping=self._damping0 * params.damping_scale.astype(self._damping0.dtype))

    def sample_task(self, key, level) -> base.Task:
        _check_level(level)
        km, kd = jax.random.split(key)
        table = level_table(HC_SCALES)
        return self.constant_task(self.scaled(draw(km, table, level), draw(kd, table, level)))

    def _names(self):
        return _named(HC_TEST)

    def test_tasks(self, episode_length: int) -> dict:
        return {name: (f"level {lvl} ({LEVEL_NAMES[lvl]}): mass x {m}, damping x {d}",
                       self.constant_task(self.scaled(m, d))) for name, (lvl, (m, d)) in self._names().items()}


class HalfCheetahUnseenJointEnv(ShiftFamily, HalfCheetahEnv):
    """The half-cheetah with one of joints 0-3 disabled in training, joints 4 or 5 (or both) at test (T-MCL)."""

    name = "hc_unseen_joint"

    @staticmethod
    def _mask(joints) -> np.ndarray:
        mask = np.ones((6,), np.float32)
        mask[list(joints)] = 0.0
        return mask

    def disabled_joints(self, joints) -> DisabledJointParams:
        return DisabledJointParams(action_mask=jnp.asarray(self._mask(joints)))

    def sample_task(self, key, level) -> base.Task:
        _check_level(level)
        masks = level_table([[self._mask(js) for js in sets] for sets in JOINT_SETS])
        return self.constant_task(DisabledJointParams(action_mask=draw(key, masks, level)))

    def _names(self):
        return _named(JOINT_SETS)

    def test_tasks(self, episode_length: int) -> dict:
        return {name: (f"level {lvl} ({LEVEL_NAMES[lvl]}): joint{'s' if len(js) > 1 else ''} "
                       f"{' and '.join(map(str, js))} disabled", self.constant_task(self.disabled_joints(js)))
                for name, (lvl, js) in self._names().items()}


@struct.dataclass
class LegMassParams:
    scale: jax.Array  # scalar s: legs 0-1's bodies' masses x s, legs 2-3's x 1/s


class AntMassEnv(PhysicalShift, AntEnv):
    """The healthy ant with legs 0-1 made s times and legs 2-3 1/s times as heavy (CaDM's Ant)."""

    name = "ant_mass"
    task_model_fields = ("body_mass",)

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        m = self.mj_model
        # Each leg's bodies: those its two actuators' joints move (hip and ankle).
        factor_of_leg = np.zeros(m.nbody, np.int32)  # 0: not a leg, 1: legs 0-1, 2: legs 2-3
        for a in range(m.nu):
            factor_of_leg[m.jnt_bodyid[m.actuator_trnid[a, 0]]] = 1 if a // 2 < 2 else 2
        self._leg_group = jnp.asarray(factor_of_leg)
        self._mass0 = jnp.asarray(m.body_mass, self.model.body_mass.dtype)

    def default_params(self):
        return LegMassParams(scale=jnp.float32(1.0))

    def _factors(self, scale):
        s = scale.astype(self._mass0.dtype)
        return jnp.where(self._leg_group == 1, s, jnp.where(self._leg_group == 2, 1.0 / s, 1.0))

    def _apply_task(self, model, params):
        return model.replace(body_mass=self._mass0 * self._factors(params.scale))

    def sample_task(self, key, level) -> base.Task:
        _check_level(level)
        return self.constant_task(LegMassParams(scale=draw(key, level_table(ANT_SCALES), level)))

    def _names(self):
        return _named(ANT_SCALES)

    def test_tasks(self, episode_length: int) -> dict:
        return {name: (f"level {lvl} ({LEVEL_NAMES[lvl]}): legs 0-1 mass x {s}, legs 2-3 x {1 / s:.3g}",
                       self.constant_task(LegMassParams(scale=jnp.float32(s))))
                for name, (lvl, s) in self._names().items()}


__all__ = ["ANT_SCALES", "AntMassEnv", "HC_SCALES", "HC_TEST", "HalfCheetahMassDampingEnv", "HalfCheetahUnseenJointEnv",
           "JOINT_SETS", "LEVEL_NAMES", "LegMassParams", "MassDampingParams", "PhysicalShift", "ShiftFamily", "draw", "level_table"]
