"""The model-based algorithms: Algorithm 1 (`meta_train`) with a dynamics model, its update rule
(`update_rules`: GrBAL's gradient step, ReBAL's recurrence, MB's none, MB+DE's fixed test-time step) and
a planner; Algorithm 2 (`online`, through `evaluation`) on the test tasks. The four share everything but
the update rule, so one module holds them.
"""

from __future__ import annotations

from gralb_jax import evaluation
from gralb_jax.algorithms.base import Algorithm, merge
from gralb_jax.errors import GralbError
from gralb_jax.meta_train import OfflineTrainer, Trainer, TrainerConfig
from gralb_jax.planners import PlannerConfig
from gralb_jax.update_rules import LearnerConfig, make_learner

SECTIONS = {"learner": LearnerConfig, "trainer": TrainerConfig, "train_planner": PlannerConfig,
            "planner": PlannerConfig}

# Settings every preset starts from (the presets below and the env's table rows go over them).
_BASE = {"learner": {"hidden_sizes": (64, 64), "rnn_hidden": 64}, "train_planner": {"num_samples": 64, "horizon": 5},
         "planner": {"num_samples": 128, "horizon": 8}}
# CPU-friendly: `make train ENV=ant_crippled` finishes in a few minutes on 2 cores.
_SMALL = {"trainer": {"num_iterations": 8, "num_envs": 16, "num_tasks": 8, "epochs": 20, "batch_size": 64},
          "learner": {"hidden_sizes": (64, 64)}, "train_planner": {"num_samples": 128, "horizon": 8},
          "planner": {"num_samples": 256, "horizon": 10}, "eval": {"episodes": 2}}
# For tests: compiles and runs in seconds on a CPU.
_TINY = {"trainer": {"num_iterations": 2, "episode_length": 24, "num_envs": 2, "num_tasks": 2, "epochs": 1,
                     "batch_size": 8},
         "learner": {"M": 4, "K": 4, "hidden_sizes": (16,), "rnn_hidden": 8},
         "train_planner": {"num_samples": 8, "horizon": 3}, "planner": {"num_samples": 8, "horizon": 3}}
# The reference code's model sizes: MLP 3 x 512; LSTM 256.
_PAPER_MODEL = {"learner": {"hidden_sizes": (512, 512, 512), "rnn_hidden": 256, "rnn_cell": "lstm"},
                "eval": {"episodes": 4}}


def windows_per_batch(targets: int, K: int) -> int:
    """Windows per meta-gradient step whose K targets each hold at least `targets` targets in all.

    The paper's tables give one "batch size" for every algorithm (500 for half-cheetah and ant); for MB
    it counts transitions, each one a target. The presets read it as targets per step for GrBAL and
    ReBAL too: half-cheetah 500 / 32 -> 16 windows, ant 500 / 10 -> 50, `small` 64 / 16 -> 4 (rounded up
    to an even count, so that two devices can share it), and with `epoch_unit=target` an epoch counts
    windows per K, so the meta-model takes MB's gradient steps on MB's targets per step. The reference
    code's meta-batch default is 20 windows of 2 x 16 transitions, but its run script passes 10 windows
    and it stops meta-training early on a validation loss, so it settles no reading. A
    `trainer.batch_size=` override is taken as windows.
    """
    w = max(1, -(-targets // K))
    return w + (w % 2) if w > 1 else w


def _defaults(name: str):
    def defaults(env_defaults, preset: str) -> dict:
        d = env_defaults
        if preset == "paper":
            # MB+DE trains as MB and adapts at test time with GrBAL's M and inner LR (unused by MB).
            table = d.paper_tables["mb" if name == "mbde" else name]
            if name in ("mb", "mbde"):
                g = d.paper_tables["grbal"]["learner"]
                table = merge(table, {"learner": {"M": g["M"], "inner_lr": g["inner_lr"]}})
            out = merge(_BASE, d.paper, _PAPER_MODEL, table)
        elif preset == "small":
            out = merge(_BASE, _SMALL, d.small)
        else:
            out = merge(_BASE, _TINY, d.tiny)
        if preset != "tiny" and name in ("grbal", "rebal"):
            K = out["learner"].get("K", LearnerConfig.K)
            out["trainer"]["batch_size"] = windows_per_batch(out["trainer"]["batch_size"], K)
        return out

    return defaults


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
        return learner, OfflineTrainer(env, learner, tcfg, arrays=arrays, num_paths=num_paths, mesh=mesh)
    return learner, Trainer(env, learner, tcfg, sections["train_planner"], mesh=mesh, sample_task=sample_task)


def _evaluator(env, learner, sections, letters, episodes, episode_length, compiler_options=None, detail=False):
    fn = evaluation.make_model_evaluator(env, learner, sections["planner"], learner.M, learner.K, letters, episodes,
                                   episode_length, compiler_options, detail)
    def evaluate(keys, state, explore=False):
        return fn(keys, state.params, state.norm, explore)

    evaluate.precompile = lambda keys, state, explore=False: fn.precompile(keys, state.params, state.norm, explore)
    return evaluate


def _entry(name: str, doc: str) -> Algorithm:
    return Algorithm(name, SECTIONS, _defaults(name), _build, _evaluator, model_based=True, doc=doc)


GRBAL = _entry("grbal", "GrBAL: one meta-learned gradient step on the last M transitions")
REBAL = _entry("rebal", "ReBAL: a recurrent model whose state after the last M transitions is the adaptation")
MB = _entry("mb", "MB: the model without adaptation")
MBDE = _entry("mbde", "MB+DE: MB's model with a gradient step of fixed size on the last M at test time")

__all__ = ["GRBAL", "MB", "MBDE", "REBAL", "SECTIONS", "windows_per_batch"]
