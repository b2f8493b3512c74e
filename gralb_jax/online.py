"""Moved to `gralb_jax.algorithms.model_based.online`. This old path re-exports them with a
DeprecationWarning."""

from gralb_jax._moved import reexport

reexport(__name__, globals(), {
    "History": "gralb_jax.algorithms.model_based.online",
    "Rollout": "gralb_jax.algorithms.model_based.online",
    "make_batched_rollout": "gralb_jax.algorithms.model_based.online",
    "make_control_step": "gralb_jax.algorithms.model_based.online",
    "make_rollout": "gralb_jax.algorithms.model_based.online",
    "masked_mean_median": "gralb_jax.algorithms.model_based.online",
    "planner_rollout_fn": "gralb_jax.algorithms.model_based.online",
})
