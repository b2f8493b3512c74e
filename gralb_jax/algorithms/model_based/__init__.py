"""The model-based family: GrBAL, ReBAL, MB and MB+DE share everything but the update rule, so one folder
holds them, from the bottom up:

- `update_rules`: GrBAL's gradient step (Eq. 3, learned psi), ReBAL's recurrence, MB's none, MB+DE's fixed
  test-time step, each with its dynamics model; `LearnerConfig`.
- `online`: Algorithm 2, adaptation and planning along one episode as one `lax.scan`; the control step.
- `meta_train`: Algorithm 1, collection and meta-training as one compiled iteration (`MetaTrainer`).
- `evaluation`: Algorithm 2 on every (test task, episode, seed) in one program, and its per-task summary.
- `presets`: the family's `small`, `paper` and `tiny` tables, a row per robot.

This module holds the registry's entries (`algorithms.ALGORITHMS`). The shared pieces (models, planners,
envs, dataset) sit below the folder.
"""

from __future__ import annotations

from gralb_jax.algorithms.base import Algorithm
from gralb_jax.algorithms.model_based import evaluation as model_evaluation
from gralb_jax.algorithms.model_based.meta_train import MetaTrainer, MetaTrainerConfig, OfflineMetaTrainer
from gralb_jax.algorithms.model_based.presets import presets_of, windows_per_batch
from gralb_jax.algorithms.model_based.update_rules import LearnerConfig, make_learner
from gralb_jax.errors import GralbError
from gralb_jax.planners import PlannerConfig

SECTIONS = {"learner": LearnerConfig, "trainer": MetaTrainerConfig, "train_planner": PlannerConfig,
            "planner": PlannerConfig}


def _build(env, sections, mesh=None, sample_task=None, arrays=None, num_paths=None):
    lcfg, tcfg = sections["learner"], sections["trainer"]
    if lcfg.model_dtype == "float16":
        # float16's exponent range is narrow and meta-training has no loss scaling: small gradients
        # would flush to zero. bf16 keeps float32's range.
        raise GralbError("learner.model_dtype=float16 is for evaluation and planning, not training (no loss "
                         "scaling): train in float32 or bfloat16, then evaluate with "
                         "`python -m gralb_jax.eval --checkpoint DIR learner.model_dtype=float16`")
    learner = make_learner(lcfg, env.observation_size, env.action_size, tuple(env.unbounded_obs))
    if env.offline:
        return learner, OfflineMetaTrainer(env, learner, tcfg, arrays=arrays, num_paths=num_paths, mesh=mesh)
    return learner, MetaTrainer(env, learner, tcfg, sections["train_planner"], mesh=mesh, sample_task=sample_task)


def _evaluator(env, learner, sections, letters, episodes, episode_length, compiler_options=None, detail=False):
    fn = model_evaluation.make_model_evaluator(env, learner, sections["planner"], learner.M, learner.K, letters, episodes,
                                   episode_length, compiler_options, detail)
    return _on_state(fn)


def _on_state(fn):
    """`evaluate(keys, state, explore=False)` of a `make_model_evaluator` fn on a training state."""
    def evaluate(keys, state, explore=False):
        return fn(keys, state.params, state.norm, explore)

    evaluate.precompile = lambda keys, state, explore=False: fn.precompile(keys, state.params, state.norm, explore)
    evaluate.with_detail = lambda detail: _on_state(fn.with_detail(detail))
    return evaluate


def _entry(name: str, doc: str) -> Algorithm:
    return Algorithm(name, SECTIONS, presets_of(name), _build, _evaluator, model_based=True, doc=doc)


GRBAL = _entry("grbal", "GrBAL: one meta-learned gradient step on the last M transitions")
REBAL = _entry("rebal", "ReBAL: a recurrent model whose state after the last M transitions is the adaptation")
MB = _entry("mb", "MB: the model without adaptation")
MBDE = _entry("mbde", "MB+DE: MB's model with a gradient step of fixed size on the last M at test time")

__all__ = ["GRBAL", "MB", "MBDE", "REBAL", "SECTIONS", "windows_per_batch"]
