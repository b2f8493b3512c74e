"""Registry of environments: name -> env factory with its training distribution and test tasks."""

from __future__ import annotations

from typing import Callable

from gralb_jax.envs.ant import AntEnv
from gralb_jax.envs.arm import ArmEnv
from gralb_jax.envs.half_cheetah import HalfCheetahEnv
from gralb_jax.envs.half_cheetah_pier import HalfCheetahPierEnv
from gralb_jax.envs.half_cheetah_slope import HalfCheetahSlopeEnv
from gralb_jax.errors import GralbError, did_you_mean

# name -> (factory, one-line description). Each env has `sample_train_task(key)` and
# `test_tasks(episode_length) -> {letter: (description, Task)}`.
REGISTRY: dict[str, tuple[Callable, str]] = {
    "hc_disabled": (HalfCheetahEnv, "half-cheetah, one joint disabled (train joints 1-5)"),
    "hc_slope": (HalfCheetahSlopeEnv, "half-cheetah on a height field along x (train: six random gentle ramps)"),
    "hc_pier": (HalfCheetahPierEnv, "half-cheetah on 8 floating blocks (train: damping and friction per block)"),
    "ant_crippled": (AntEnv, "ant, one leg crippled (train legs 0-2)"),
    "arm_force": (ArmEnv, "7-DoF arm carrying an object to a goal under a downward force (train g in [0.1, 2])"),
}

_CACHE: dict = {}


def make(name: str):
    """The environment registered as `name` (constructed once per process)."""
    if name not in REGISTRY:
        raise GralbError(f"unknown env {name!r}{did_you_mean(name, REGISTRY)}; choose from {sorted(REGISTRY)}")
    if name not in _CACHE:
        _CACHE[name] = REGISTRY[name][0]()
    return _CACHE[name]


def test_task(env, letter: str, episode_length: int):
    tasks = env.test_tasks(episode_length)
    if letter not in tasks:
        raise GralbError(f"unknown test task {letter!r} for {env.name}; choose from {sorted(tasks)}")
    return tasks[letter][1]
