"""Moved to `gralb_jax.algorithms.model_based.update_rules`. This old path re-exports them with a
DeprecationWarning."""

from gralb_jax._moved import reexport

reexport(__name__, globals(), {
    "Adapted": "gralb_jax.algorithms.model_based.update_rules",
    "Learner": "gralb_jax.algorithms.model_based.update_rules",
    "LearnerConfig": "gralb_jax.algorithms.model_based.update_rules",
    "MODEL_BASED": "gralb_jax.algorithms.model_based.update_rules",
    "MODEL_DTYPES": "gralb_jax.algorithms.model_based.update_rules",
    "PSI_PARAMS": "gralb_jax.algorithms.model_based.update_rules",
    "PSI_SHAPES": "gralb_jax.algorithms.model_based.update_rules",
    "adapt_or_keep": "gralb_jax.algorithms.model_based.update_rules",
    "gradient_step": "gralb_jax.algorithms.model_based.update_rules",
    "input_keep": "gralb_jax.algorithms.model_based.update_rules",
    "make_grbal": "gralb_jax.algorithms.model_based.update_rules",
    "make_learner": "gralb_jax.algorithms.model_based.update_rules",
    "make_mb": "gralb_jax.algorithms.model_based.update_rules",
    "make_rebal": "gralb_jax.algorithms.model_based.update_rules",
    "masked_mean": "gralb_jax.algorithms.model_based.update_rules",
})
