"""The millirobot as the learning stack sees it: observation and action maps, trajectory-following
reward and cost, desired paths, and the dataset file format. The bridge, the data collector, the
trainer and the evaluator all use these functions (one copy).

Observation: the 24 state floats of `protocol.STATE_FIELDS` unchanged (float32 [24]); the model
predicts their change over one 0.1 s control period. Action: normalised [-1, 1] per side; the
robot receives velocity setpoints in rad/s within `SETPOINT_LIMITS`.

Trajectory following (Table 1, Figs. 5-6). A desired path is a polyline in the x-y plane starting at
the robot and pointing along its heading. The planner's reward per step is
    r = progress along the path - distance to the path   (both in m, at the predicted next state)
where progress is the change of arc length of the nearest path point, clipped to +-5 cm per step,
over the next 0.64 m of the path from where the robot has got to (`track`, `local_path`). The
reported cost of an episode is the mean distance (cm) from the robot to the tracked part of the
path over its ticks; its progress is the arc length reached as a fraction of the path's length.
"""

from __future__ import annotations

import glob
import json
import os

import jax.numpy as jnp
import numpy as np

from gralb_jax.errors import GralbError
from gralb_jax.robot.protocol import STATE_FIELDS
from gralb_jax.robot.sim import SETPOINT_LIMITS

NAME = "millirobot"
OBS_SIZE, ACTION_SIZE = len(STATE_FIELDS), 2
CONTROL_DT = 0.1  # 10 Hz
SCHEMA = "gralb_jax.millirobot.v1"
_X, _Y, _COS_YAW, _SIN_YAW = (STATE_FIELDS.index(k) for k in ("x", "y", "cos_yaw", "sin_yaw"))


def observation(state):
    """Model observation [24] from the robot's state message payload [24]."""
    state = jnp.asarray(state, jnp.float32)
    if state.shape[-1] != OBS_SIZE:
        raise GralbError(f"a millirobot state has {OBS_SIZE} floats, got shape {tuple(state.shape)}")
    return state


def to_setpoint(action, limits=SETPOINT_LIMITS) -> np.ndarray:
    """Normalised action [-1, 1]^2 -> setpoint rad/s, clipped to the robot's limits."""
    lo, hi = limits
    a = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
    return np.clip(lo + (a + 1.0) * 0.5 * (hi - lo), lo, hi)


def to_action(setpoint, limits=SETPOINT_LIMITS) -> np.ndarray:
    lo, hi = limits
    return np.clip(2.0 * (np.asarray(setpoint, np.float64) - lo) / (hi - lo) - 1.0, -1.0, 1.0).astype(np.float32)


def pose(obs) -> np.ndarray:
    """(x, y, yaw) from an observation [..., 24]; numpy, so host-side code never dispatches to a device."""
    obs = np.asarray(obs)
    return np.stack([obs[..., _X], obs[..., _Y], np.arctan2(obs[..., _SIN_YAW], obs[..., _COS_YAW])], -1)


# ---- desired paths -------------------------------------------------------------------------------

PATH_SPACING = 0.01  # m between path points
LOCAL_POINTS = 64  # the planner sees the next 0.64 m of the path
_BACK = 5  # path points the progress tracker may step back


def _resample(points: np.ndarray, spacing: float = PATH_SPACING) -> np.ndarray:
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.linspace(0.0, s[-1], int(np.ceil(s[-1] / spacing)) + 1)
    return np.stack([np.interp(t, s, points[:, 0]), np.interp(t, s, points[:, 1])], -1)


def _arc(center, radius, a0, a1, n=64):
    a = np.linspace(a0, a1, n)
    return np.stack([center[0] + radius * np.cos(a), center[1] + radius * np.sin(a)], -1)


def _paths() -> dict[str, tuple[str, np.ndarray, int]]:
    r = 0.4
    left = np.concatenate([[[0, 0], [0.4, 0]], _arc((0.4, r), r, -np.pi / 2, 0), [[0.8, 0.4 + 0.6]]])
    zig = np.array([[0, 0], [0.35, 0.25], [0.7, -0.05], [1.05, 0.25], [1.4, -0.05], [1.75, 0.25]])
    # Figure-8: two circles tangent at the start, first turning left, then right.
    eight = np.concatenate([_arc((0, r), r, -np.pi / 2, 1.5 * np.pi, 96), _arc((0, -r), r, np.pi / 2, -1.5 * np.pi, 96)])
    return {
        "left": ("0.4 m straight, a 90 degree left turn of radius 0.4 m, 0.6 m straight", left, 80),
        "straight": ("1.6 m straight ahead", np.array([[0, 0], [1.6, 0]]), 80),
        "zigzag": ("five 0.43 m legs alternating +-40 degrees", zig, 100),
        "figure8": ("two 0.4 m radius circles, left then right (5 m)", eight, 240),
    }


# name -> (description, points [n, 2] every PATH_SPACING m, episode ticks)
PATHS = {k: (d, _resample(np.asarray(p, np.float64)), ticks) for k, (d, p, ticks) in _paths().items()}


def path_in_world(name: str, x0: float, y0: float, yaw0: float) -> np.ndarray:
    """Path `name` [n, 2] placed at pose (x0, y0, yaw0)."""
    if name not in PATHS:
        raise GralbError(f"unknown trajectory {name!r}; choose from {list(PATHS)}")
    c, s = np.cos(yaw0), np.sin(yaw0)
    p = PATHS[name][1]
    return (p @ np.array([[c, s], [-s, c]]) + np.array([x0, y0])).astype(np.float32)


def track(path: np.ndarray, index: int, xy) -> tuple[int, float]:
    """Progress tracking: the nearest path point to xy among [index - 5, index + LOCAL_POINTS), and
    its distance. A window, not the global nearest point, so a path that crosses itself (figure-8)
    is followed in order."""
    lo, hi = max(0, index - _BACK), min(len(path), index + LOCAL_POINTS)
    d = np.linalg.norm(path[lo:hi] - np.asarray(xy, np.float64)[None, :2], axis=1)
    return lo + int(np.argmin(d)), float(np.min(d))


def local_path(path: np.ndarray, index: int) -> np.ndarray:
    """The next LOCAL_POINTS points of the path from `index` (the last point repeated at the end)."""
    idx = np.minimum(index + np.arange(LOCAL_POINTS), len(path) - 1)
    return path[idx]


def path_reward(local, obs, act, next_obs):
    """Planner reward of one predicted step along `local` [LOCAL_POINTS, 2]: the arc length gained
    (of the nearest point, clipped to +-5 cm) minus the distance to the path at the next state (m)."""
    def nearest(xy):
        d = jnp.linalg.norm(local - xy[None], axis=-1)
        return jnp.min(d), jnp.argmin(d).astype(jnp.float32) * PATH_SPACING

    d1, s1 = nearest(next_obs[jnp.array([_X, _Y])])
    _, s0 = nearest(obs[jnp.array([_X, _Y])])
    return jnp.clip(s1 - s0, -0.05, 0.05) - d1


def path_cost(path: np.ndarray, xy: np.ndarray) -> dict:
    """Episode cost: mean distance (cm) from the positions xy [T, 2] to the tracked part of the path,
    and progress (fraction of the path's length reached, tracked in order)."""
    index, dists = 0, []
    for p in np.asarray(xy):
        index, d = track(path, index, p)
        dists.append(d)
    return {"cost_cm": float(100 * np.mean(dists)), "progress": float(index / (len(path) - 1))}


# ---- datasets ------------------------------------------------------------------------------------

def write_episode(folder: str, index: int, states: np.ndarray, setpoints: np.ndarray, condition: str,
                  meta: dict | None = None) -> str:
    """Store one run: states [T+1, 24] (state before each tick and after the last), setpoints [T, 2]."""
    states, setpoints = np.asarray(states, np.float32), np.asarray(setpoints, np.float32)
    if states.ndim != 2 or states.shape[1] != OBS_SIZE or setpoints.shape != (states.shape[0] - 1, ACTION_SIZE):
        raise GralbError(f"episode shapes {states.shape} / {setpoints.shape}: want [T+1, 24] and [T, 2]")
    os.makedirs(folder, exist_ok=True)
    schema_path = os.path.join(folder, "schema.json")
    if not os.path.exists(schema_path):
        with open(schema_path, "w") as f:
            json.dump({"format": SCHEMA, "state_fields": list(STATE_FIELDS), "control_dt_s": CONTROL_DT,
                       "setpoint_units": "rad/s per side (left, right)", "setpoint_limits": list(SETPOINT_LIMITS),
                       "files": "episode_*.npz with states [T+1, 24] float32, setpoints [T, 2] float32, "
                                "condition (str), meta (json str)"}, f, indent=1)
    path = os.path.join(folder, f"episode_{index:05d}.npz")
    tmp = path + ".tmp.npz"
    np.savez(tmp, states=states, setpoints=setpoints, condition=np.array(condition),
             meta=np.array(json.dumps(meta or {})))
    os.replace(tmp, path)  # a kill mid-write never leaves a half file under the real name
    return path


def read_dataset(folder: str, chunk: int):
    """Every episode of `folder` cut into chunks of `chunk` transitions.

    Returns (obs [N, chunk, 24], act [N, chunk, 2] normalised, next_obs [N, chunk, 24], info dict).
    """
    schema_path = os.path.join(folder, "schema.json")
    if not os.path.exists(schema_path):
        raise GralbError(f"no millirobot dataset at {folder!r} (schema.json missing); collect one with "
                         f"python -m gralb_jax.robot.collect --out {folder}")
    with open(schema_path) as f:
        schema = json.load(f)
    if schema.get("format") != SCHEMA or schema.get("state_fields") != list(STATE_FIELDS):
        raise GralbError(f"{schema_path}: format {schema.get('format')!r} is not {SCHEMA!r} with the 24 state fields")
    limits = tuple(schema["setpoint_limits"])
    obs, act, nxt, conditions, total = [], [], [], {}, 0
    for path in sorted(glob.glob(os.path.join(folder, "episode_*.npz"))):
        try:
            with np.load(path) as z:
                states, setpoints, cond = z["states"], z["setpoints"], str(z["condition"])
        except Exception as e:
            raise GralbError(f"corrupt dataset file {path}: {type(e).__name__}") from None
        if states.ndim != 2 or states.shape[1] != OBS_SIZE or setpoints.shape != (len(states) - 1, ACTION_SIZE):
            raise GralbError(f"{path}: states {states.shape} / setpoints {setpoints.shape} do not match the schema")
        if not (np.all(np.isfinite(states)) and np.all(np.isfinite(setpoints))):
            raise GralbError(f"{path}: holds NaN or inf")
        o = np.asarray(observation(states))
        a = to_action(setpoints, limits)
        T = len(setpoints)
        total += T
        conditions[cond] = conditions.get(cond, 0) + T
        for start in range(0, T - chunk + 1, chunk):
            obs.append(o[start : start + chunk])
            nxt.append(o[start + 1 : start + chunk + 1])
            act.append(a[start : start + chunk])
    if not obs:
        raise GralbError(f"{folder}: no episode with at least {chunk} transitions")
    info = {"transitions": total, "chunks": len(obs), "per_condition": conditions,
            "minutes": total * CONTROL_DT / 60.0}
    return np.stack(obs), np.stack(act), np.stack(nxt), info


class MillirobotSpec:
    """The sizes and reward the learning code asks of an env; the robot itself is outside JAX."""

    name = NAME
    observation_size = OBS_SIZE
    action_size = ACTION_SIZE
    dt = CONTROL_DT

    def reward(self, obs, act, next_obs):  # pragma: no cover - training on data never plans
        raise GralbError("the millirobot's reward needs a path: use millirobot.path_reward")


__all__ = ["MillirobotSpec", "PATHS", "observation", "path_cost", "path_in_world", "path_reward", "read_dataset",
           "to_action", "to_setpoint", "write_episode"]
