"""Trajectory following with the millirobot (Table 1, Figs. 5-6): desired paths, progress tracking, the
planner's reward and the episode cost.

A desired path is a polyline in the x-y plane starting at the robot and pointing along its heading. The
planner's reward per step is
    r = progress along the path - distance to the path   (both in m, at the predicted next state)
where progress is the change of arc length of the nearest path point, clipped to +-5 cm per step, over
the next 0.64 m of the path from where the robot has got to (`track`, `local_path`). The reported cost
of an episode is the mean distance (cm) from the robot to the tracked part of the path over its ticks;
its progress is the arc length reached as a fraction of the path's length.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from gralb_jax.envs.millirobot import X, Y
from gralb_jax.errors import GralbError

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

    d1, s1 = nearest(next_obs[jnp.array([X, Y])])
    _, s0 = nearest(obs[jnp.array([X, Y])])
    return jnp.clip(s1 - s0, -0.05, 0.05) - d1


def path_cost(path: np.ndarray, xy: np.ndarray) -> dict:
    """Episode cost: mean distance (cm) from the positions xy [T, 2] to the tracked part of the path,
    and progress (fraction of the path's length reached, tracked in order)."""
    index, dists = 0, []
    for p in np.asarray(xy):
        index, d = track(path, index, p)
        dists.append(d)
    return {"cost_cm": float(100 * np.mean(dists)), "progress": float(index / (len(path) - 1))}


__all__ = ["LOCAL_POINTS", "PATHS", "local_path", "path_cost", "path_in_world", "path_reward", "track"]
