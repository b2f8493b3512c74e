"""Registry of environments: the one list of env names, each with its factory and a one-line
description. Simulated envs implement `base.Env`; offline envs (`offline = True`, trained from
recorded data) implement `base.EnvSpec` and `read_dataset`."""

from __future__ import annotations

from typing import Callable

from gralb_jax.envs.ant import AntEnv
from gralb_jax.envs.arm import ArmEnv
from gralb_jax.envs.base import Env, EnvFacts, EnvSpec
from gralb_jax.envs.half_cheetah import HalfCheetahEnv
from gralb_jax.envs.half_cheetah_pier import HalfCheetahPierEnv
from gralb_jax.envs.half_cheetah_slope import HalfCheetahSlopeEnv
from gralb_jax.envs.millirobot import MillirobotSpec
from gralb_jax.envs.shifts import AntMassEnv, HalfCheetahMassDampingEnv, HalfCheetahUnseenJointEnv
from gralb_jax.errors import GralbError, did_you_mean

REGISTRY: dict[str, tuple[Callable[[], EnvSpec], str]] = {
    "hc_disabled": (HalfCheetahEnv, "half-cheetah, one joint disabled (train joints 1-5)"),
    "hc_slope": (HalfCheetahSlopeEnv, "half-cheetah on a height field along x (train: six random gentle ramps)"),
    "hc_pier": (HalfCheetahPierEnv, "half-cheetah on 8 floating blocks (train: damping and friction per block)"),
    "ant_crippled": (AntEnv, "ant, one leg crippled (train legs 0-2)"),
    "arm_force": (ArmEnv, "7-DoF arm carrying an object to a goal under a downward force (train g in [0.1, 2])"),
    "hc_mass_damping": (HalfCheetahMassDampingEnv, "half-cheetah, every mass x m and damping x d (CaDM; shift levels 0-2)"),
    "hc_unseen_joint": (HalfCheetahUnseenJointEnv, "half-cheetah, train joints 0-3 disabled, test 4, 5, both (shift levels 0-2)"),
    "ant_mass": (AntMassEnv, "ant, legs 0-1 mass x s and legs 2-3 x 1/s (CaDM; shift levels 0-2)"),
    "millirobot": (MillirobotSpec, "six-legged millirobot, trained from recorded runs (Appendix C)"),
}
ENV_NAMES = tuple(REGISTRY)
OFFLINE_ENVS = tuple(name for name, (factory, _) in REGISTRY.items() if getattr(factory, "offline", False))
SIMULATED_ENVS = tuple(name for name in ENV_NAMES if name not in OFFLINE_ENVS)

_CACHE: dict = {}


def facts(name: str) -> EnvFacts:
    """What the presets read of the env registered as `name` (without building it)."""
    if name not in REGISTRY:
        raise GralbError(f"unknown env {name!r}{did_you_mean(name, REGISTRY)}; choose from {list(REGISTRY)}")
    return REGISTRY[name][0].facts()


def make(name: str) -> EnvSpec:
    """The environment registered as `name` (constructed once per process)."""
    if name not in REGISTRY:
        raise GralbError(f"unknown env {name!r}{did_you_mean(name, REGISTRY)}; choose from {list(REGISTRY)}")
    if name not in _CACHE:
        _CACHE[name] = REGISTRY[name][0]()
    return _CACHE[name]


def test_task(env: EnvSpec, letter: str, episode_length: int):
    """The Task of test task `letter` of `env`."""
    if not isinstance(env, Env):
        raise GralbError(f"{env.name} has no simulated test tasks: it is evaluated on its robot")
    tasks = env.test_tasks(episode_length)
    if letter not in tasks:
        raise GralbError(f"unknown test task {letter!r} for {env.name}; choose from {sorted(tasks)}")
    return tasks[letter][1]
