"""Batched MJX environments with tasks as data (paper appendix B)."""

from gralb_jax.envs.ant import AntEnv
from gralb_jax.envs.arm import ArmEnv
from gralb_jax.envs.base import EnvState, MJXEnv, Task, make_schedule
from gralb_jax.envs.half_cheetah import HalfCheetahEnv
from gralb_jax.envs.half_cheetah_pier import HalfCheetahPierEnv
from gralb_jax.envs.half_cheetah_slope import HalfCheetahSlopeEnv
from gralb_jax.envs.registry import REGISTRY, make, test_task

__all__ = ["AntEnv", "ArmEnv", "EnvState", "HalfCheetahEnv", "HalfCheetahPierEnv", "HalfCheetahSlopeEnv", "MJXEnv", "REGISTRY", "Task", "make", "make_schedule", "test_task"]
