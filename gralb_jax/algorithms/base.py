"""What an algorithm is to the rest of the code: the config sections it reads, its presets' defaults, a
builder of its trainer, and an evaluator of its trained state on test tasks.

A trainer (`Trainer`) is pure functions over one seed's state: `init(key) -> state`, `iteration(state) ->
(state, metrics)`; its config section's `steps_per_iteration` counts the env steps of one iteration.
`SeedBatch` maps it over the run's seed axis, and the driver checkpoints, resumes and logs
every algorithm the same way.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Mapping, Protocol

import jax

from gralb_jax import sharding as shd
from gralb_jax.errors import GralbError
from gralb_jax.numerics import over_seeds


class Trainer(Protocol):
    """One seed's training: `init(key [2]) -> state`, `iteration(state) -> (state, metrics)`."""

    env: Any
    mesh: Any
    checkpoint_extra: dict  # what a checkpoint's metadata records to rebuild the trainer (e.g. a dataset's size)

    def init(self, key): ...

    def iteration(self, state): ...


@dataclasses.dataclass(frozen=True)
class Algorithm:
    """An entry of the registry (`algorithms.ALGORITHMS`).

    sections: the config sections the algorithm reads, name -> typed config class (every algorithm has a
      `trainer` section, whose config has `num_iterations` and `steps_per_iteration`).
    presets(facts, preset) -> [(source, {section: {field: value}})]: the algorithm's settings of a preset for an
      env of `facts` (`envs.base.EnvFacts`: its robot, dt, T), in the order they are laid, each layer named by
      where it is written (`--show-config` prints it); a plain {section: {field: value}} is one layer.
    build(env, sections, mesh=, sample_task=, arrays=, num_paths=) -> (agent, trainer): the learner (model-based)
      or policy (model-free) and a `Trainer`; sample_task(key) -> Task the training tasks (None: the env's
      distribution), arrays / num_paths an offline env's data or its size.
    evaluator(env, agent, sections, letters, episodes, episode_length, compiler_options, detail) ->
      fn(keys [S, 2], state, explore) -> a list of S {letter: stats}: Algorithm 2 (model-based), or the
      policy's episodes, on test tasks; fn.with_detail(d), where it has one, is fn with detail d on fn's program.
    model_based: a dynamics model and a planner (Algorithm 1), or a policy.
    takes_data: the run chooses its training tasks or data (the `data` section: train_task,
      train_force_range, an offline env's dataset).
    """

    name: str
    sections: Mapping[str, type]
    presets: Callable[[Any, str], list | dict]
    build: Callable
    evaluator: Callable
    model_based: bool
    takes_data: bool = True
    doc: str = ""


def nested(flat: dict) -> dict:
    """{"section.field": value} -> {section: {field: value}}."""
    out: dict = {}
    for name, value in flat.items():
        section, field = name.split(".")
        out.setdefault(section, {})[field] = value
    return out


def row_of(rows: dict, robot: str, family: str) -> dict:
    """rows[robot], or a one-line error naming the rows a family's preset table has."""
    if robot not in rows:
        raise GralbError(f"the {family} presets have no row for the robot {robot!r} (rows: {', '.join(rows)}): add "
                         "one to its table, or give the env the robot of its closest")
    return rows[robot]


def merge(*layers: dict) -> dict:
    """{section: {field: value}} of the layers, a later layer's field over an earlier one's."""
    out: dict = {}
    for layer in layers:
        for section, values in layer.items():
            out.setdefault(section, {}).update(values)
    return out


def trace_settings() -> tuple:
    """jax's settings in force here that change what a function traces to (as `jax.default_matmul_precision` or
    `jax.enable_x64` set them): a program traced under others is another program."""
    c = jax.config
    return (c.jax_enable_x64, c.jax_default_matmul_precision, c.jax_numpy_dtype_promotion, c.jax_default_prng_impl,
            c.jax_threefry_partitionable)


class SeedBatch:
    """S seeds of one Trainer as one compiled program: every leaf of the train state (parameters, psi,
    optimiser state, dataset, normaliser, key) carries a leading [S] axis, and init and iteration (and a
    model-based trainer's collect and meta_train) are the single-seed functions mapped over it (`numerics.over_seeds`: vmapped, or for
    one seed the single-seed program itself). Seed i samples its own tasks and data
    from its own key, so it computes what a single-seed run from key i computes."""

    def __init__(self, trainer: Trainer, num_seeds: int):
        self.trainer, self.num_seeds = trainer, num_seeds
        self.cfg, self.env, self.mesh = trainer.cfg, trainer.env, trainer.mesh
        self.checkpoint_extra = trainer.checkpoint_extra
        self.programs: dict = {}  # what `shared` made: the compiled programs of this trainer's runs

    def shared(self, key, make: Callable[[], Any]) -> Any:
        """make(), once per hashable key for this trainer and jax's trace settings (`trace_settings`): the
        programs (training iterations, evaluators) that every run of it in this process reuses, traced and
        compiled once (`experiment.build` shares a trainer between builds of one config)."""
        key = (key, trace_settings())
        if key not in self.programs:
            self.programs[key] = make()
        return self.programs[key]

    def init(self, keys) -> Any:
        """keys [S] -> the S seeds' initial states."""
        state = over_seeds(self.trainer.init)(keys)
        return shd.place(state, keys, self.mesh)

    def collect(self, state: Any):
        return over_seeds(self.trainer.collect)(state)

    def meta_train(self, state: Any):
        return over_seeds(self.trainer.meta_train)(state)

    def iteration(self, state: Any):
        return over_seeds(self.trainer.iteration)(state)


__all__ = ["Algorithm", "SeedBatch", "Trainer", "merge", "nested", "row_of"]
