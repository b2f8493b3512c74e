"""Moved to `gralb_jax.test_tasks` (which tasks, the results table), `gralb_jax.policy_evaluation`
(a policy's) and `gralb_jax.algorithms.model_based.evaluation` (Algorithm 2's). This old path re-exports them with a
DeprecationWarning."""

from gralb_jax._moved import reexport

reexport(__name__, globals(), {
    "EPISODE_FIELDS": "gralb_jax.algorithms.model_based.evaluation",
    "HIST_EDGES": "gralb_jax.algorithms.model_based.evaluation",
    "VALIDATION_ROOT": "gralb_jax.test_tasks",
    "evaluate_model": "gralb_jax.algorithms.model_based.evaluation",
    "format_table": "gralb_jax.test_tasks",
    "make_model_evaluator": "gralb_jax.algorithms.model_based.evaluation",
    "make_policy_evaluator": "gralb_jax.policy_evaluation",
    "make_rollouts": "gralb_jax.algorithms.model_based.evaluation",
    "per_seed": "gralb_jax.numerics",
    "policy_evaluate": "gralb_jax.policy_evaluation",
    "resolve_tasks": "gralb_jax.test_tasks",
    "rollouts": "gralb_jax.algorithms.model_based.evaluation",
    "summarise": "gralb_jax.algorithms.model_based.evaluation",
    "summarise_paths": "gralb_jax.policy_evaluation",
    "task_table": "gralb_jax.test_tasks",
    "validation_tasks": "gralb_jax.test_tasks",
})
