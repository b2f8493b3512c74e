"""Shared environment machinery: tasks as data, the env state, and an MJX env base class.

A *task* is a `Task` pytree: a schedule of `num_segments` parameter sets, each active from its
`start_step` on. A constant task repeats one parameter set; test tasks such as (c) and (j) switch
mid-episode. Every leaf is an array with a fixed leading `[num_segments]` axis, so one compiled
`reset`/`step` serves every task and `jax.vmap` runs many tasks at once. A task can also be
replaced mid-rollout: `state.replace(task=new_task)`.

Conventions from the reference implementation (shared/reference_notes.md): one physics step per
env step (`frame_skip` > 1 splits the env step into that many shorter physics steps), actions in
[-1, 1]^d mapped linearly to the actuator control range and clipped, reset noise qpos + 0.01 N(0,1)
and qvel + 0.1 N(0,1), episodes never terminate early.

A step whose physics diverges (a non-finite qpos, qvel or qacc, or |qvel| beyond `max_qvel`) is flagged
in `EnvState.diverged` and the physics restarts from the model's qpos0 at rest, as C MuJoCo's mj_step
resets a simulation it finds bad (warnings BADQPOS, BADQVEL, BADQACC); the episode goes on from there.
"""

from __future__ import annotations

import abc
import contextlib
import dataclasses
import functools
import io
import sys
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from gralb_jax.errors import GralbError

# MJX prints a line to stdout for each optional Warp backend it cannot import; neither is used here.
with contextlib.redirect_stdout(io.StringIO()) as _mjx_import_output:
    from mujoco import mjx
for _line in _mjx_import_output.getvalue().splitlines():
    if not _line.startswith(("Failed to import warp", "Failed to import mujoco_warp")):
        print(_line, file=sys.stdout)

NEVER = np.int32(2**30)  # start step of an unused schedule segment


@struct.dataclass
class Task:
    """A schedule of physical task parameters.

    start_step: [num_segments] int32, nondecreasing, start_step[0] == 0; segment s is active for
      env steps t with start_step[s] <= t < start_step[s+1].
    params: env-specific pytree (a flax dataclass), every leaf with leading axis [num_segments].
    """

    start_step: jax.Array
    params: Any

    def at(self, step: jax.Array) -> Any:
        """Parameters active at env step `step` (a scalar)."""
        idx = jnp.sum(step >= self.start_step) - 1
        idx = jnp.clip(idx, 0, self.start_step.shape[0] - 1)
        return jax.tree.map(lambda x: x[idx], self.params)

    @property
    def num_segments(self) -> int:
        return self.start_step.shape[-1]


def make_schedule(segments, num_segments: int) -> Task:
    """Build a `Task` from a list of (start_step, params) pairs, padded to `num_segments`.

    Padding repeats the last segment's parameters with a start step that is never reached, so
    every task of an env has the same shapes and the same compiled program serves them all.
    """
    if not segments:
        raise GralbError("a task schedule needs at least one segment")
    if len(segments) > num_segments:
        raise GralbError(f"task schedule has {len(segments)} segments; this env allows {num_segments}")
    starts = [int(s) for s, _ in segments]
    if starts[0] != 0 or any(b < a for a, b in zip(starts, starts[1:], strict=False)):
        raise GralbError(f"schedule start steps must begin at 0 and not decrease, got {starts}")
    plist = [p for _, p in segments]
    plist = plist + [plist[-1]] * (num_segments - len(plist))
    starts = starts + [int(NEVER)] * (num_segments - len(starts))
    params = jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *plist)
    return Task(start_step=jnp.asarray(starts, jnp.int32), params=params)


@struct.dataclass
class EnvState:
    """State of one environment (add a leading batch axis under vmap).

    data: the MJX physics state. obs: [obs_size]. reward: scalar reward of the last step.
    step: int32 number of steps taken since reset. task: the `Task` schedule.
    diverged: bool, True where the last step's physics diverged and was reset (its reward is 0 and
      its obs that of the reset state, so its transition is not one of the dynamics).
    """

    data: mjx.Data
    obs: jax.Array
    reward: jax.Array
    step: jax.Array
    task: Task
    diverged: jax.Array


def vmap_episodes(start, run, run_axes=()):
    """`jax.vmap` of `run(start(*args), *rest)` over args [N, ...] (and `rest` by `run_axes`), computed in two vmaps:
    start (a reset, with whatever else begins an episode), then run on its outputs; the same results.

    An episode's `lax.scan` that starts from a reset inside the same vmap has most of the physics state's leaves
    unbatched, which become batched in its body, and vmap batches the body twice to find that out (a third of a
    training collection's trace). From start's outputs every leaf is batched but each `EnvState`'s step counter
    (0 after a reset, for every env), and vmap batches the body once. Returns `episodes(args, *rest)`."""
    is_state = lambda x: isinstance(x, EnvState)  # noqa: E731

    def episodes(args, *rest):
        out = jax.vmap(start)(*args)
        started = jax.tree.map(lambda x: x.replace(step=x.step[0]) if is_state(x) else x, out, is_leaf=is_state)
        axes = jax.tree.map(lambda x: jax.tree.map(lambda _: 0, x).replace(step=None) if is_state(x) else 0, out,
                            is_leaf=is_state)
        return jax.vmap(run, in_axes=(axes, *run_axes))(started, *rest)

    return episodes


@dataclasses.dataclass(frozen=True)
class EnvFacts:
    """What the presets read of an env: facts of the env, not settings of an algorithm (those sit in each
    algorithm family's preset tables, `gralb_jax.algorithms.*.presets`).

    dt: seconds of one env step (the model-free budget's two days of experience are counted in it).
    robot: whose rows of the families' preset tables the env reads: the paper's tables are per robot (the five
      half-cheetah envs read Table 3's), so an env of a known robot needs no row of its own.
    episode_length: T per preset, {"small": T, "paper": T} (`tiny` is the tests' own).
    data: an offline env's dataset per preset, {preset: {field of the data section: value}}.
    """

    dt: float
    robot: str
    episode_length: dict
    data: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        missing = {"small", "paper"} - set(self.episode_length)
        if missing:
            raise GralbError(f"EnvFacts.episode_length needs T for the presets {sorted(missing)}")


class EnvSpec(abc.ABC):
    """What the learning code asks of any robot: its name, sizes, control period and the reward of a
    transition computed from observations alone (the planner scores predicted observations with it),
    and what the presets read of it (`facts`). An env trained from recorded data (`offline = True`,
    the millirobot) provides no more than this and `read_dataset`."""

    name: str = "base"
    offline: bool = False
    # Observation entries that grow without bound over an episode (absolute positions in the world):
    # kept in the observation for the reward, left out of the model's input under model_inputs=bounded.
    unbounded_obs: tuple[int, ...] = ()

    @property
    @abc.abstractmethod
    def observation_size(self) -> int: ...

    @property
    @abc.abstractmethod
    def action_size(self) -> int: ...

    @property
    @abc.abstractmethod
    def dt(self) -> float:
        """Seconds of one env step."""

    @staticmethod
    @abc.abstractmethod
    def reward(obs: jax.Array, action: jax.Array, next_obs: jax.Array) -> jax.Array:
        """Scalar reward of (obs [O], action [A], next_obs [O])."""

    @classmethod
    def facts(cls) -> EnvFacts:
        """What the presets read of the env (read without building it); a registered env has them."""
        if "default_config" in {n for c in cls.__mro__ for n in vars(c)}:
            raise GralbError(f"{cls.__name__} defines default_config(), per-env presets that gralb_jax no longer reads: "
                             "give facts() -> envs.base.EnvFacts (dt, robot, T per preset); the algorithms' settings "
                             "sit in each family's preset table (gralb_jax.algorithms.*.presets)")
        raise GralbError(f"{cls.__name__} has no facts() (dt, robot, T per preset): define it to register the env")


class Env(EnvSpec):
    """A simulated env with tasks as data: pure `reset(key, task)` / `step(state, action)`, the training
    task distribution, the named test tasks of the paper, and what a render should highlight."""

    @abc.abstractmethod
    def reset(self, key: jax.Array, task: Task) -> EnvState: ...

    @abc.abstractmethod
    def step(self, state: EnvState, action: jax.Array) -> EnvState: ...

    @abc.abstractmethod
    def sample_train_task(self, key: jax.Array) -> Task:
        """One task of the training distribution (vmap over keys for many)."""

    @abc.abstractmethod
    def test_tasks(self, episode_length: int) -> dict[str, tuple[str, Task]]:
        """{letter: (description, Task)} of the paper's test tasks, switch times scaled to `episode_length`."""

    @abc.abstractmethod
    def highlight_geoms(self, m: mujoco.MjModel, params: Any) -> np.ndarray:
        """Geom ids [n] a render draws in red under task parameters `params` (one segment's)."""

    def failed(self, obs: jax.Array) -> jax.Array:
        """Whether observations obs [..., O] show the robot flipped or fallen ([...] bool); never, by default."""
        return jnp.zeros(jnp.shape(obs)[:-1], bool)


def masked_actuator_geoms(m: mujoco.MjModel, action_mask) -> np.ndarray:
    """Geoms of the bodies moved by the actuators that `action_mask` [nu] zeroes, with their children's."""
    ids = []
    for a in np.flatnonzero(np.asarray(action_mask) == 0):
        body = m.jnt_bodyid[m.actuator_trnid[a, 0]]
        ids += list(np.flatnonzero(m.geom_bodyid == body))
        ids += list(np.flatnonzero(m.body_parentid[m.geom_bodyid] == body))  # the leg's lower part
    return np.unique(np.asarray(ids, np.int64))


class MJXEnv(Env):
    """Base class: an MJX model, action scaling, reset noise and a pure `reset`/`step`.

    Subclasses set `name`, build the MjModel in `_build_mj_model`, and implement
    `_apply_task(model, params) -> model`, `_ctrl_mask(params) -> [nu]`, `observation(data)`,
    the static `reward(obs, action, next_obs)`, and the task distribution of `Env`.
    """

    name: str = "base"
    num_segments: int = 4
    reset_qpos_noise: float = 0.01
    reset_qvel_noise: float = 0.1
    # Matmuls inside the physics (constraint solver, kinematics) run at full float32 whatever the
    # process default: TF32, JAX's GPU default, makes MJX's solver unstable (Playground sets
    # JAX_DEFAULT_MATMUL_PRECISION=highest); the learned model keeps its own precision.
    physics_precision: str = "highest"
    # A joint speed (rad/s or m/s) 40x beyond any of these robots': under bang-bang random actions on 32
    # training tasks for 500 steps the largest |qvel| measured was 24.4 (hc_pier; ant 18.3, arm 10.1). C
    # MuJoCo's bound (mjMAXVAL, 1e10) comes too late in float32, a step or two before NaN.
    max_qvel: float = 1e3

    def __init__(self, frame_skip: int = 1):
        if not isinstance(frame_skip, (int, np.integer)) or isinstance(frame_skip, bool) or frame_skip < 1:
            raise GralbError(f"{self.name}: frame_skip must be an integer >= 1, got {frame_skip!r}")
        # Physics steps per env step; the env step keeps its duration (`_set_solver`).
        self.frame_skip = int(frame_skip)
        self.mj_model: mujoco.MjModel = self._build_mj_model()
        lo, hi = self.mj_model.actuator_ctrlrange.T
        if not np.allclose(lo, -hi):
            # A masked (disabled) actuator gets ctrl 0, which is zero force only for symmetric ranges.
            raise GralbError(f"{self.name}: actuator control ranges must be symmetric")
        # This process's own device: MJX's default, jax.devices()[0], belongs to process 0 in a multi-process
        # run, and a program may not close over another process's arrays.
        device = jax.local_devices()[0]
        self.model: mjx.Model = mjx.put_model(self.mj_model, device=device)
        self._data0: mjx.Data = mjx.make_data(self.mj_model, device=device)
        # Joints that receive reset noise (subclasses may exclude e.g. fixed target slides).
        self.reset_noise_mask_q = np.ones(self.mj_model.nq, np.float32)
        self.reset_noise_mask_v = np.ones(self.mj_model.nv, np.float32)
        self._ctrl_lo = jnp.asarray(lo, self.model.actuator_ctrlrange.dtype)
        self._ctrl_hi = jnp.asarray(hi, self.model.actuator_ctrlrange.dtype)

    # ---- sizes -------------------------------------------------------------------------------
    @property
    def action_size(self) -> int:
        return int(self.mj_model.nu)

    @property
    def observation_size(self) -> int:
        return int(jax.eval_shape(self.observation, self._data0).shape[-1])

    @property
    def dt(self) -> float:
        """Duration of one env step: the physics timestep times `frame_skip`."""
        return float(self.mj_model.opt.timestep) * self.frame_skip

    # ---- to be provided by subclasses --------------------------------------------------------
    @abc.abstractmethod
    def _build_mj_model(self) -> mujoco.MjModel: ...

    @abc.abstractmethod
    def default_params(self) -> Any: ...

    def _apply_task(self, model: mjx.Model, params: Any) -> mjx.Model:
        return model

    def _ctrl_mask(self, params: Any) -> jax.Array:
        return jnp.ones((self.action_size,), jnp.float32)

    @abc.abstractmethod
    def observation(self, data: mjx.Data) -> jax.Array: ...

    # ---- tasks -------------------------------------------------------------------------------
    def make_task(self, segments) -> Task:
        """A `Task` from [(start_step, params), ...] padded to this env's `num_segments`."""
        return make_schedule(segments, self.num_segments)

    def constant_task(self, params=None) -> Task:
        return self.make_task([(0, self.default_params() if params is None else params)])

    def apply_task_to_mj_model(self, m: mujoco.MjModel, params: Any) -> None:
        """Write the task's model fields into a C `MjModel` in place (for the C-engine reference)."""
        mx = self._apply_task(self.model, params)
        for field in self.task_model_fields:
            getattr(m, field)[:] = np.asarray(getattr(mx, field))

    task_model_fields: tuple[str, ...] = ()
    task_data_fields: tuple[str, ...] = ()

    def _apply_task_data(self, data: mjx.Data, params: Any) -> mjx.Data:
        """Task effects that live in mjx.Data (e.g. an external force in xfrc_applied)."""
        return data

    def apply_task_to_mj_data(self, d: mujoco.MjData, params: Any) -> None:
        """Write the task's data fields into a C `MjData` in place (for the C-engine reference)."""
        dx = self._apply_task_data(self._data0, params)
        for field in self.task_data_fields:
            getattr(d, field)[:] = np.asarray(getattr(dx, field))

    # ---- dynamics ----------------------------------------------------------------------------
    def action_to_ctrl(self, action: jax.Array, params: Any) -> jax.Array:
        """Map a normalised action in [-1, 1]^nu to masked actuator controls."""
        a = jnp.clip(action, -1.0, 1.0)
        ctrl = self._ctrl_lo + (a + 1.0) * 0.5 * (self._ctrl_hi - self._ctrl_lo)
        return ctrl * self._ctrl_mask(params)

    def reset(self, key: jax.Array, task: Task) -> EnvState:
        """Reset one env under `task`: qpos0 + 0.01 N(0,1), qvel 0.1 N(0,1)."""
        self._check_task(task)
        key_q, key_v = jax.random.split(key)
        nq, nv = self.mj_model.nq, self.mj_model.nv
        qpos = self.model.qpos0 + self.reset_noise_mask_q * self.reset_qpos_noise * jax.random.normal(key_q, (nq,))
        qvel = self.reset_noise_mask_v * self.reset_qvel_noise * jax.random.normal(key_v, (nv,))
        model = self._apply_task(self.model, task.at(jnp.int32(0)))
        dtype = self._data0.qpos.dtype  # float64 under jax_enable_x64 (used by the C-engine parity test)
        data = self._data0.replace(qpos=qpos.astype(dtype), qvel=qvel.astype(dtype))
        data = self._apply_task_data(data, task.at(jnp.int32(0)))
        data = self._kinematics_program(model, data)
        obs = self.observation(data)
        return EnvState(data=data, obs=obs, reward=jnp.float32(0.0), step=jnp.int32(0), task=task,
                        diverged=jnp.bool_(False))

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        """One env step (`frame_skip` physics steps) under the task segment active at `state.step`;
        action [action_size]."""
        if action.shape[-1:] != (self.action_size,):
            raise GralbError(
                f"{self.name}: action must have shape [{self.action_size}], got {tuple(action.shape)}"
            )
        params = state.task.at(state.step)
        model = self._apply_task(self.model, params)
        ctrl = self.action_to_ctrl(action.astype(self._ctrl_lo.dtype), params)
        data = self._apply_task_data(state.data.replace(ctrl=ctrl), params)
        data, diverged = self._physics_program(model, data)
        obs = self.observation(data)
        reward = jnp.where(diverged, 0.0, self.reward(state.obs, action, obs)).astype(jnp.float32)
        return state.replace(data=data, obs=obs, reward=reward, step=state.step + 1, diverged=diverged)

    def _physics(self, model: mjx.Model, data: mjx.Data) -> tuple[mjx.Data, jax.Array]:
        """`frame_skip` physics steps under `model`, the reset of a diverged state, and the post-step kinematics:
        (data, diverged)."""
        with jax.default_matmul_precision(self.physics_precision):
            if self.frame_skip == 1:
                data = mjx.step(model, data)
            else:  # the control and the task are held over the env step's physics steps
                # Unrolled: each trip of a GPU while loop cost about 20 us at batch 8192, 2-4% of the
                # ant's step (benchmarks/README.md), and frame_skip is a handful of steps.
                data = jax.lax.scan(lambda d, _: (mjx.step(model, d), None), data, None, length=self.frame_skip,
                                    unroll=True)[0]
            diverged = self.diverged(data)
            # C's mj_resetData: qpos0 at rest and every other field cleared (a NaN warm start would poison the
            # next solve); the next step applies the task's data effects again. Selected before the kinematics
            # the step computes anyway.
            data = jax.tree.map(lambda r, d: jnp.where(diverged, r, d), self._data0, data)
            # mj_step leaves kinematics at the pre-step positions; observe the post-step state.
            data = self._kinematics(model, data)
        return data, diverged

    # `_physics` and the reset's kinematics as jitted functions of this env: a program that steps or resets the env
    # (training, evaluation, rendering) reuses their traces, where it would trace MJX again (1.3-2.2 s for a step on
    # a 2-core CPU). XLA inlines the calls: the compiled programs compute what the physics traced in place does.
    @functools.cached_property
    def _physics_program(self):
        return jax.jit(self._physics)

    @functools.cached_property
    def _kinematics_program(self):
        def kinematics(model, data):
            with jax.default_matmul_precision(self.physics_precision):
                return self._kinematics(model, data)

        return jax.jit(kinematics)

    def diverged(self, data: mjx.Data) -> jax.Array:
        """True where the physics state has diverged: a non-finite qpos, qvel or qacc, or |qvel| > max_qvel."""
        finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel)) & jnp.all(jnp.isfinite(data.qacc))
        return ~finite | jnp.any(jnp.abs(data.qvel) > self.max_qvel)

    @staticmethod
    def _kinematics(model: mjx.Model, data: mjx.Data) -> mjx.Data:
        data = mjx.kinematics(model, data)
        return mjx.com_pos(model, data)

    def _set_solver(self, spec: mujoco.MjSpec, env_dt: float, integrator) -> None:
        """Solver settings chosen deliberately (docs/definitions.md, 'Physics settings'): Newton with the
        subclass's `_solver` = (iterations, ls_iterations), and a physics timestep of the env step
        `env_dt` divided by `frame_skip`, so the env step keeps its duration."""
        iterations, ls_iterations = self._solver
        spec.option.timestep = env_dt / self.frame_skip
        spec.option.integrator = integrator
        spec.option.solver = mujoco.mjtSolver.mjSOL_NEWTON
        spec.option.iterations = iterations
        spec.option.ls_iterations = ls_iterations

    def _check_task(self, task: Task) -> None:
        if not isinstance(task, Task):
            raise GralbError(f"{self.name}: expected a Task, got {type(task).__name__}")
        ref = jax.tree.structure(self.constant_task().params)
        if jax.tree.structure(task.params) != ref:
            raise GralbError(f"{self.name}: task parameters have the wrong structure for this env")


def body_id(m: mujoco.MjModel, name: str) -> int:
    i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
    if i < 0:
        raise GralbError(f"body {name!r} not in model")
    return i


def geom_id(m: mujoco.MjModel, name: str) -> int:
    i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
    if i < 0:
        raise GralbError(f"geom {name!r} not in model")
    return i


def brax_asset(filename: str) -> str:
    """Path of an MJCF asset shipped inside the installed brax package."""
    from etils import epath

    path = epath.resource_path("brax") / "envs" / "assets" / filename
    if not path.exists():
        raise GralbError(f"brax asset {filename} not found at {path}; is brax installed?")
    return str(path)
