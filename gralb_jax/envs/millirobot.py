"""The millirobot (paper, Appendix C) as the learning code sees it: its 24-float state, observation
and action maps, and the dataset file format of its recorded runs. It is an offline env: trained from
those files, not simulated in MJX (`gralb_jax.robot` holds the bridge, the protocol, the simulated
robot and the trajectory-following reward).

Observation: the 24 state floats of `STATE_FIELDS` unchanged (float32 [24]); the model predicts their
change over one 0.1 s control period. Action: normalised [-1, 1] per side; the robot receives velocity
setpoints in rad/s within `SETPOINT_LIMITS`.
"""

from __future__ import annotations

import glob
import json
import os

import jax.numpy as jnp
import numpy as np

from gralb_jax.envs.base import EnvFacts, EnvSpec
from gralb_jax.errors import GralbError

# The robot's 24-dimensional state (paper, Appendix C), in this order.
STATE_FIELDS = (
    "x", "y", "z",  # centre-of-mass position, m (motion capture)
    "vx", "vy", "vz",  # centre-of-mass velocity, m/s
    "cos_roll", "sin_roll", "cos_pitch", "sin_pitch", "cos_yaw", "sin_yaw",  # pose
    "wx", "wy", "wz",  # angular velocity, rad/s
    "bemf_left", "bemf_right",  # motor back-EMF, V
    "cos_leg_left", "sin_leg_left", "cos_leg_right", "sin_leg_right",  # leg motor encoder angles
    "leg_vel_left", "leg_vel_right",  # leg motor velocities, rad/s
    "battery",  # battery voltage, V
)
NAME = "millirobot"
OBS_SIZE, ACTION_SIZE = len(STATE_FIELDS), 2
CONTROL_DT = 0.1  # 10 Hz
SETPOINT_LIMITS = (0.0, 20.0)  # rad/s of the legs, per side
SCHEMA = "gralb_jax.millirobot.v1"
X, Y, COS_YAW, SIN_YAW = (STATE_FIELDS.index(k) for k in ("x", "y", "cos_yaw", "sin_yaw"))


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
    return np.stack([obs[..., X], obs[..., Y], np.arctan2(obs[..., SIN_YAW], obs[..., COS_YAW])], -1)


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
                         f"python -m gralb_jax.robot collect --out {folder}")
    with open(schema_path) as f:
        try:
            schema = json.load(f)
        except ValueError as e:
            raise GralbError(f"{schema_path}: not valid JSON ({e})") from None
    limits = schema.get("setpoint_limits") if isinstance(schema, dict) else None
    if not isinstance(limits, list) or len(limits) != 2 or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in limits) or not limits[0] < limits[1]:
        raise GralbError(f"{schema_path}: not a {SCHEMA} schema (an object with setpoint_limits [lo, hi])")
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


class MillirobotSpec(EnvSpec):
    """Sizes and control period of the millirobot. Its reward needs a desired path
    (`gralb_jax.robot.paths.path_reward`), so the spec's own reward refuses to run."""

    name = NAME
    offline = True
    observation_size = OBS_SIZE
    action_size = ACTION_SIZE
    dt = CONTROL_DT

    @staticmethod
    def reward(obs, act, next_obs):
        raise GralbError("the millirobot's reward needs a path: use gralb_jax.robot.paths.path_reward")

    @staticmethod
    def read_dataset(folder: str, chunk: int):
        return read_dataset(folder, chunk)

    @classmethod
    def facts(cls) -> EnvFacts:
        """Appendix C: 30 minutes of random-policy data per terrain at `paper` (the dataset folder is filled from
        the simulated robot where empty), 5 s paths at the robot's 10 Hz."""
        return EnvFacts(dt=CONTROL_DT, robot="millirobot", episode_length={"small": 50, "paper": 50},
                        data={"small": {"dataset": "data/millirobot_small", "dataset_minutes": 8.0},
                              "paper": {"dataset": "data/millirobot_paper", "dataset_minutes": 30.0},
                              "tiny": {"dataset": "data/millirobot_tiny", "dataset_minutes": 1.0}})


__all__ = ["ACTION_SIZE", "CONTROL_DT", "MillirobotSpec", "OBS_SIZE", "SCHEMA", "SETPOINT_LIMITS", "STATE_FIELDS",
           "observation", "pose", "read_dataset", "to_action", "to_setpoint", "write_episode"]
