"""The registry of algorithms: name -> `Algorithm` (its config sections, presets, trainer and evaluator).

A new baseline is one module that defines its `ALGORITHM` and one line here; the configs, the experiment
builder, the driver and the grid read everything else from the entry.
"""

from __future__ import annotations

from gralb_jax.algorithms import maml, model_based, ppo, trpo
from gralb_jax.algorithms.base import Algorithm, Trainer
from gralb_jax.errors import GralbError, did_you_mean

ALGORITHMS: dict[str, Algorithm] = {
    "grbal": model_based.GRBAL,
    "rebal": model_based.REBAL,
    "mb": model_based.MB,
    "mbde": model_based.MBDE,
    "trpo": trpo.ALGORITHM,
    "maml": maml.ALGORITHM,
    "ppo": ppo.ALGORITHM,
}


def get(name: str) -> Algorithm:
    """The registry's entry of `name`, or a one-line error naming the choices."""
    if name not in ALGORITHMS:
        raise GralbError(f"unknown algorithm {name!r}{did_you_mean(name, ALGORITHMS)}; choose from {list(ALGORITHMS)}")
    return ALGORITHMS[name]


__all__ = ["ALGORITHMS", "Algorithm", "Trainer", "get"]
