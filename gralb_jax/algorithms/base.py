"""What an algorithm is to the rest of the code: the config sections it reads, its presets' defaults, a
builder of its trainer, and an evaluator of its trained state on test tasks.

A trainer (`Trainer`) is pure functions over one seed's state: `init(key) -> state`, `iteration(state) ->
(state, metrics)`; its config section's `steps_per_iteration` counts the env steps of one iteration.
`meta_train.SeedBatch` maps it over the run's seed axis, and the driver checkpoints, resumes and logs
every algorithm the same way.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Mapping, Protocol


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
    defaults(env_defaults, preset) -> {section: {field: value}}: the algorithm's settings of a preset with the
      env's (`envs.base.EnvDefaults`) laid over them.
    build(env, sections, mesh=, sample_task=, arrays=, num_paths=) -> (agent, trainer): the learner (model-based)
      or policy (model-free) and a `Trainer`; sample_task(key) -> Task the training tasks (None: the env's
      distribution), arrays / num_paths an offline env's data or its size.
    evaluator(env, agent, sections, letters, episodes, episode_length, compiler_options, detail) ->
      fn(keys [S, 2], state, explore) -> a list of S {letter: stats}: Algorithm 2 (model-based), or the
      policy's episodes, on test tasks.
    model_based: a dynamics model and a planner (Algorithm 1), or a policy.
    takes_data: the run chooses its training tasks or data (the `data` section: train_task,
      train_force_range, an offline env's dataset).
    """

    name: str
    sections: Mapping[str, type]
    defaults: Callable[[Any, str], dict]
    build: Callable
    evaluator: Callable
    model_based: bool
    takes_data: bool = True
    doc: str = ""


def merge(*layers: dict) -> dict:
    """{section: {field: value}} of the layers, a later layer's field over an earlier one's."""
    out: dict = {}
    for layer in layers:
        for section, values in layer.items():
            out.setdefault(section, {}).update(values)
    return out


__all__ = ["Algorithm", "Trainer", "merge"]
