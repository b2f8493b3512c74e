"""Batched MJX environments with tasks as data (paper appendix B), and the millirobot's spec."""

from gralb_jax.envs.ant import AntEnv
from gralb_jax.envs.arm import ArmEnv
from gralb_jax.envs.base import Env, EnvSpec, EnvState, MJXEnv, Task, make_schedule, vmap_episodes
from gralb_jax.envs.half_cheetah import HalfCheetahEnv
from gralb_jax.envs.half_cheetah_pier import HalfCheetahPierEnv
from gralb_jax.envs.half_cheetah_slope import HalfCheetahSlopeEnv
from gralb_jax.envs.millirobot import MillirobotSpec
from gralb_jax.envs.registry import ENV_NAMES, OFFLINE_ENVS, REGISTRY, SIMULATED_ENVS, make, test_task
from gralb_jax.envs.shifts import AntMassEnv, HalfCheetahMassDampingEnv, HalfCheetahUnseenJointEnv, ShiftFamily

__all__ = ["ENV_NAMES", "OFFLINE_ENVS", "REGISTRY", "SIMULATED_ENVS", "AntEnv", "AntMassEnv", "ArmEnv", "Env", "EnvSpec", "EnvState",
           "HalfCheetahEnv", "HalfCheetahMassDampingEnv", "HalfCheetahPierEnv",
           "HalfCheetahUnseenJointEnv", "ShiftFamily", "HalfCheetahSlopeEnv", "MJXEnv", "MillirobotSpec", "Task", "make",
           "make_schedule", "test_task", "vmap_episodes"]
