"""Configs: one default per (env, algorithm) with named presets `small` (CPU), `paper` and `tiny` (tests).

`paper` holds the appendix values (Tables 3-5 of the paper): LR, inner LR, epochs, K, M, batch
size, tasks and time steps per iteration, T, n_A and H for training and testing. The paper does not
give the number of iterations; `num_iterations` is set so that the data totals the "1.5-3 hours of
real-world experience" of section 4.1 (HC: 10 x 64000 steps x 0.01 s = 1.8 h; ant: 12 x 24000 x
0.02 s = 1.6 h for GrBAL). MPPI's temperature and noise are not given by the paper either.

What differs between envs (their table rows, dt, the `small` T, M, K and inner LR) sits beside each env
(`envs.base.EnvDefaults`, the env class's `default_config()`); this module holds what every env shares
and lays the env's settings over it.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from typing import Any

from gralb_jax.envs.registry import ENV_NAMES
from gralb_jax.envs.registry import OFFLINE_ENVS as REGISTERED_OFFLINE_ENVS
from gralb_jax.envs.registry import defaults as env_defaults
from gralb_jax.errors import GralbError, did_you_mean
from gralb_jax.planners import PLANNERS

# The env names are the registry's; OFFLINE_ENVS train from recorded data instead of collecting in MJX.
ENVS, OFFLINE_ENVS = ENV_NAMES, REGISTERED_OFFLINE_ENVS
# Model-based (Algorithm 1 with a dynamics model and a planner) and model-free (a policy) algorithms.
MODEL_BASED = ("grbal", "rebal", "mb", "mbde")
MODEL_FREE = ("trpo", "maml", "ppo")
ALGOS = MODEL_BASED + MODEL_FREE
BUDGETS = ("converged", "low_data")
PRESETS = ("small", "paper", "tiny")
MODEL_DTYPES = ("float32", "bfloat16", "float16")


TUPLE_FIELDS = ("hidden_sizes", "train_force_range", "policy_hidden_sizes", "value_hidden_sizes")


def _field(group: str, default, doc: str = ""):
    return dataclasses.field(default=default, metadata={"group": group, "doc": doc})


# Field groups. A checkpoint's state is fixed by "run" and "algorithm"; the others change how it is
# used: "adaptation" the window and step at test time, "planner" and "evaluation" the test-time
# procedure, "numerics" the arithmetic of the same model, "execution" only how programs are compiled.
GROUPS = ("run", "algorithm", "adaptation", "planner", "evaluation", "numerics", "execution")


@dataclasses.dataclass(frozen=True)
class Config:
    """Every setting of a run, flat (a command line sets any field as field=value), each field in
    one of `GROUPS` (`fields_of`). Library functions take the small typed configs the experiment
    builder derives from it, never a Config."""

    env: str = _field("run", "hc_disabled")
    algo: str = _field("run", "grbal")
    preset: str = _field("run", "small")
    seed: int = _field("run", 0)
    num_seeds: int = _field("run", 1, "seeds seed, seed + 1, ... trained as one program (a leading seed axis)")
    # Algorithm 1
    num_iterations: int = _field("algorithm", 3)
    episode_length: int = _field("algorithm", 100, "T")
    num_envs: int = _field("algorithm", 8, "rollouts per iteration (# TS/itr = num_envs * T)")
    num_tasks: int = _field("algorithm", 8, "tasks sampled per iteration; env i gets task i % num_tasks")
    epochs: int = _field("algorithm", 5)
    batch_size: int = _field("algorithm", 64, "per gradient step: windows of M + K (GrBAL/ReBAL) or transitions (MB)")
    lr: float = _field("algorithm", 1e-3)
    psi_lr: float = _field("algorithm", 1e-3, "eta, Algorithm 1 line 14")
    max_grad_norm: float = _field("algorithm", 10.0)
    first_order: bool = _field("algorithm", False)
    learn_psi: bool = _field("algorithm", True)
    psi_param: str = _field("algorithm", "sigmoid", "GrBAL's step size: psi_max * sigmoid(psi), positive and "
                            "bounded ('sigmoid'), or psi itself, any sign ('free', the reference code's)")
    psi_max: float = _field("algorithm", 1.0, "the bound of psi_param=sigmoid")
    psi_shape: str = _field("algorithm", "tensor", "a step size per weight 'tensor' or per 'parameter'")
    clip_apart: bool = _field("algorithm", False, "clip theta's and psi's meta-gradients apart, not jointly")
    partial_windows: bool = _field("algorithm", False, "meta-train on past windows with a random prefix masked")
    epoch_unit: str = _field("algorithm", "target", "an epoch: each transition once as a K-step 'target' (windows "
                             "counted per K) or once inside a 'window' (per M + K)")
    model_inputs: str = _field("algorithm", "bounded", "the model's input: 'all' observation entries, or 'bounded' "
                               "ones (without the env's absolute positions, kept for the reward)")
    hidden_sizes: tuple = _field("algorithm", (64, 64))
    rnn_hidden: int = _field("algorithm", 64)
    rnn_cell: str = _field("algorithm", "gru")
    train_task: str = _field("algorithm", "", "a test task letter: collect on that task alone (the MB oracle)")
    train_force_range: tuple = _field("algorithm", (), "arm_force: (g_min, g_max) of the training forces (Fig. 7)")
    dataset: str = _field("algorithm", "", "offline envs: folder of the dataset (millirobot: data/millirobot)")
    dataset_minutes: float = _field("algorithm", 0.0, "offline envs: minutes per terrain collected if the folder is empty")
    # model-free baselines (TRPO, MAML-RL): the policy and the natural-gradient step
    budget: str = _field("algorithm", "converged", "model-free: env steps 'converged' (the paper's two days of "
                         "experience) or 'low_data' (the model-based runs' data); sets num_iterations")
    policy_hidden_sizes: tuple = _field("algorithm", (64, 64), "the Gaussian MLP policy's tanh layers")
    policy_init_std: float = _field("algorithm", 1.0)
    max_kl: float = _field("algorithm", 0.05, "TRPO's KL bound (the tables' TRPO LR)")
    discount: float = _field("algorithm", 0.99)
    gae_lambda: float = _field("algorithm", 0.97)
    cg_iters: int = _field("algorithm", 10)
    cg_damping: float = _field("algorithm", 1e-2)
    policy_inner_lr: float = _field("algorithm", 0.1, "MAML-RL's inner policy-gradient step size")
    # brax's PPO (its ppo.train arguments; batch_size and lr are its batch_size and learning_rate)
    value_hidden_sizes: tuple = _field("algorithm", (256, 256, 256, 256, 256), "PPO's value MLP")
    unroll_length: int = _field("algorithm", 10, "PPO")
    num_minibatches: int = _field("algorithm", 8, "PPO")
    updates_per_batch: int = _field("algorithm", 4, "PPO's epochs over each batch")
    entropy_cost: float = _field("algorithm", 1e-2, "PPO")
    reward_scaling: float = _field("algorithm", 1.0, "PPO")
    # update rules: M past transitions to adapt on, K future ones to score
    M: int = _field("adaptation", 16)
    K: int = _field("adaptation", 16)
    inner_lr: float = _field("adaptation", 0.01, "initial psi (GrBAL) or fixed DE step size (MB+DE)")
    adapt_min: int = _field("adaptation", 0, "online: keep the unadapted model on windows of fewer transitions")
    adapt_guard: bool = _field("adaptation", False, "online: keep the unadapted model where the step raises "
                               "the window's own loss")
    # planning
    planner: str = _field("planner", "mppi")
    train_num_samples: int = _field("planner", 64)
    train_horizon: int = _field("planner", 5)
    test_num_samples: int = _field("planner", 128)
    test_horizon: int = _field("planner", 8)
    # MPPI's lambda as a fraction of the spread (std) of the candidates' predicted returns: the same
    # setting means the same selectivity in every env, whatever its reward scale (README, Definitions).
    mppi_temperature: float = _field("planner", 0.1)
    mppi_temperature_scale: str = _field("planner", "std")
    mppi_noise_std: float = _field("planner", 0.5)
    mppi_iterations: int = _field("planner", 1)
    planner_unroll: int = _field("planner", 1, "unroll of the planner's horizon scan (>= H: no loop)")
    planner_rollout: str = _field("planner", "scan", "'scan', or 'fused': the MLP's horizon as one Pallas kernel")
    # evaluation at the end of training
    eval_tasks: str = _field("evaluation", "", "comma-separated letters; empty = all test tasks of the env")
    eval_episodes: int = _field("evaluation", 1)
    eval_episode_length: int = _field("evaluation", 0, "0 = episode_length")
    matmul_precision: str = _field("numerics", "default", "jax_default_matmul_precision (GPU float32: TF32 by default)")
    # float32 weights either way: bfloat16 (bf16 matmuls) or float16 (fp16 matmuls, TF32's 10-bit mantissa
    # at bf16's speed; evaluation and planning only: meta-training has no loss scaling).
    model_dtype: str = _field("numerics", "float32", "compute dtype of the MLP model")
    split_timing: bool = _field("execution", False, "collection and meta-training as two programs, timed apart")
    # GPU: the iteration's loops (meta-training steps, rollout steps) inside the CUDA graph as conditional
    # nodes, so the host neither waits on each trip's loop condition nor launches each trip's body.
    cuda_graph_loops: bool = _field("execution", False)
    # Meta-training steps per trip of the outer loop. The step count grows with the data, so the loop's
    # length is only known on the device and the host reads its condition back after every trip; an
    # inner loop of train_chunk steps has a known length. The same steps run in the same order either way.
    train_chunk: int = _field("execution", 1)

    def replace(self, **kw) -> "Config":
        return dataclasses.replace(self, **kw)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        for name in TUPLE_FIELDS:
            d[name] = list(getattr(self, name))
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Config":
        d = dict(d)
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise GralbError(f"config has unknown fields {sorted(unknown)}")
        for name in TUPLE_FIELDS:
            if name in d:
                d[name] = tuple(d[name])
        if "mppi_temperature" in d and "mppi_temperature_scale" not in d:
            d["mppi_temperature_scale"] = "absolute"  # saved before the scale existed: keep its meaning
        # Saved before these existed: the model saw every input and an epoch counted whole windows.
        d.setdefault("model_inputs", "all")
        d.setdefault("epoch_unit", "window")
        d.setdefault("psi_param", "free")
        return cls(**d)


# Reference model sizes: MLP 3 x 512; LSTM 256.
_PAPER_MODEL = dict(hidden_sizes=(512, 512, 512), rnn_hidden=256, rnn_cell="lstm", eval_episodes=4)

# CPU-friendly: `make train ENV=ant_crippled` finishes in a few minutes on 2 cores.
_SMALL = dict(num_iterations=8, num_envs=16, num_tasks=8, epochs=20, batch_size=64, hidden_sizes=(64, 64),
              train_num_samples=128, train_horizon=8, test_num_samples=256, test_horizon=10, eval_episodes=2)
# A config for tests: compiles and runs in seconds on a CPU.
_TINY = dict(
    num_iterations=2, episode_length=24, num_envs=2, num_tasks=2, epochs=1, batch_size=8, M=4, K=4,
    hidden_sizes=(16,), rnn_hidden=8, train_num_samples=8, train_horizon=3, test_num_samples=8,
    test_horizon=3, eval_episodes=1,
)

# The model-free baselines: Tables 3-5's TRPO rows (KL bound 0.05, 50000 steps and 50 tasks per
# iteration at the robot's T); MAML-RL takes the same rollouts per task before and after its inner step.
_SMALL_MODEL_FREE = dict(num_envs=32, num_tasks=16)
_TINY_MODEL_FREE = dict(num_envs=4, num_tasks=2, policy_hidden_sizes=(16,), cg_iters=4)
# brax's PPO: the settings of brax's training notebook for its halfcheetah, ant and pusher (the 7-DoF arm
# closest to ours), with brax's default networks (policy 4 x 32, value 5 x 256) and our envs' T.
_PPO = dict(policy_hidden_sizes=(32, 32, 32, 32), value_hidden_sizes=(256, 256, 256, 256, 256), gae_lambda=0.95, lr=3e-4)
_SMALL_PPO = dict(num_envs=64, batch_size=32, unroll_length=10, num_minibatches=8, updates_per_batch=4)
_TINY_PPO = dict(num_envs=4, batch_size=4, unroll_length=5, num_minibatches=2, updates_per_batch=1,
                 policy_hidden_sizes=(16,), value_hidden_sizes=(16,))
# Section 4.1: the model-free methods train "until convergence, using the equivalent of about two days of
# real-world experience": 48 h at the robot's control period (hc 17.3M steps, ant and arm 8.6M). At `small`
# the converged budget is SMALL_CONVERGED_FACTOR x the model-based runs' data (a CPU-sized stand-in).
CONVERGED_HOURS = 48.0
SMALL_CONVERGED_FACTOR = 25


def budget_steps(env: str, preset: str, budget: str) -> int:
    """Env steps of a model-free run of `budget` at `preset`: 'low_data' is the MB cell's data (Fig. 4's
    low-data regime), 'converged' two days of experience (Fig. 3's dotted lines; `small`: a multiple)."""
    mb = get_config(env, "mb", preset)
    low = mb.num_iterations * mb.num_envs * mb.episode_length
    if budget == "low_data":
        return low
    if budget != "converged":
        raise GralbError(f"unknown budget {budget!r}; choose from {list(BUDGETS)}")
    if preset == "paper":
        return int(round(CONVERGED_HOURS * 3600 / env_defaults(env).dt))
    return SMALL_CONVERGED_FACTOR * low


def steps_per_iteration(cfg: "Config") -> int:
    """Env steps one iteration of cfg uses (MAML-RL: before and after its inner step; PPO: one brax
    training step, batch_size x num_minibatches unrolls of unroll_length)."""
    if cfg.algo == "ppo":
        return cfg.batch_size * cfg.num_minibatches * cfg.unroll_length
    return (2 if cfg.algo == "maml" else 1) * cfg.num_envs * cfg.episode_length


def get_config(env: str, algo: str, preset: str = "small", **overrides) -> Config:
    """Default config of (env, algo) under `preset`, with field overrides."""
    if env not in ENVS:
        raise GralbError(f"unknown env {env!r}{did_you_mean(env, ENVS)}; choose from {list(ENVS)}")
    if algo not in ALGOS:
        raise GralbError(f"unknown algorithm {algo!r}{did_you_mean(algo, ALGOS)}; choose from {list(ALGOS)}")
    if preset not in PRESETS:
        raise GralbError(f"unknown preset {preset!r}; choose from {list(PRESETS)}")
    fields: dict[str, Any] = dict(env=env, algo=algo, preset=preset)
    if algo in MODEL_FREE:
        return _model_free_config(env, algo, preset, overrides)
    d = env_defaults(env)
    if preset == "paper":
        # MB+DE trains as MB and adapts at test time with GrBAL's M and inner LR (unused by MB).
        table = dict(d.paper_tables["mb" if algo == "mbde" else algo])
        if algo in ("mb", "mbde"):
            g = d.paper_tables["grbal"]
            table.update(M=g["M"], inner_lr=g["inner_lr"])
        fields.update(d.paper, **_PAPER_MODEL, **table)
    elif preset == "small":
        fields.update(_SMALL, **d.small)
    else:
        fields.update(_TINY, **d.tiny)
    if preset != "tiny" and algo in ("grbal", "rebal"):
        fields["batch_size"] = windows_per_batch(fields["batch_size"], fields["K"])
    cfg = Config(**fields)
    return apply_overrides(cfg, overrides)


def _model_free_config(env: str, algo: str, preset: str, overrides: dict) -> Config:
    if env in OFFLINE_ENVS:
        raise GralbError(f"{algo} learns a policy by acting in a simulated env; {env} has only recorded data")
    d = env_defaults(env)
    fields: dict[str, Any] = dict(env=env, algo=algo, preset=preset)
    if preset == "paper":
        fields.update(d.paper_model_free)
    elif preset == "small":
        fields.update(_SMALL, **d.small, **_SMALL_MODEL_FREE)
    else:
        fields.update(_TINY, **_TINY_MODEL_FREE)
    if algo == "ppo":
        fields.update(_PPO)
        if preset == "paper":
            fields.update(d.paper_ppo)
        elif preset == "small":
            fields.update(_SMALL_PPO, **{k: d.paper_ppo[k] for k in ("discount", "entropy_cost", "reward_scaling")})
        else:
            fields.update(_TINY_PPO)
    cfg = apply_overrides(Config(**fields), overrides)
    if preset != "tiny" and "num_iterations" not in overrides:
        steps = budget_steps(env, preset, cfg.budget)
        cfg = cfg.replace(num_iterations=max(1, round(steps / steps_per_iteration(cfg))))
    return cfg


def windows_per_batch(targets: int, K: int) -> int:
    """Windows per meta-gradient step whose K targets each hold at least `targets` targets in all.

    The paper's tables give one "batch size" for every algorithm (500 for half-cheetah and ant); for MB
    it counts transitions, each one a target. The presets read it as targets per step for GrBAL and
    ReBAL too: half-cheetah 500 / 32 -> 16 windows, ant 500 / 10 -> 50, `small` 64 / 16 -> 4 (rounded up
    to an even count, so that two devices can share it), and with `epoch_unit=target` an epoch counts
    windows per K, so the meta-model takes MB's gradient steps on MB's targets per step. The reference
    code's meta-batch default is 20 windows of 2 x 16 transitions, but its run script passes 10 windows
    and it stops meta-training early on a validation loss, so it settles no reading. A `batch_size=`
    override is taken as windows.
    """
    w = max(1, -(-targets // K))
    return w + (w % 2) if w > 1 else w


def _coerce(name: str, value: Any, default: Any):
    if not isinstance(value, str):
        return value
    try:
        if isinstance(default, bool):
            if value.lower() in ("1", "true", "yes", "on"):
                return True
            if value.lower() in ("0", "false", "no", "off"):
                return False
            raise ValueError
        if isinstance(default, int):
            return int(value)
        if isinstance(default, float):
            return float(value)
        if isinstance(default, tuple) and name == "train_force_range":
            return tuple(float(v) for v in value.split(",") if v)
        if isinstance(default, tuple):
            return tuple(int(v) for v in value.replace("x", ",").split(",") if v)
    except ValueError:
        raise GralbError(f"config field {name!r} expects {type(default).__name__}, got {value!r}") from None
    return value


def apply_overrides(cfg: Config, overrides: dict) -> Config:
    names = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}
    out = {}
    for k, v in overrides.items():
        if k not in names:
            raise GralbError(f"unknown config field {k!r}{did_you_mean(k, names)}")
        out[k] = _coerce(k, v, names[k])
    cfg = cfg.replace(**out)
    validate(cfg)
    for k in out:
        if k in APPLIES_TO and cfg.algo not in APPLIES_TO[k]:
            print(f"warning: {k} does not apply to {cfg.algo} (used by {', '.join(APPLIES_TO[k])}); ignored",
                  file=sys.stderr)
    return cfg


def parse_overrides(items) -> dict:
    """['a=1', 'b=x'] -> {'a': '1', 'b': 'x'}. env, algo and preset choose the defaults the overrides change,
    so they come from the command line's own options (--env, --algo, --preset), never as fields."""
    out = {}
    for item in items or ():
        if "=" not in item:
            raise GralbError(f"override {item!r} must look like field=value")
        k, v = item.split("=", 1)
        k = k.strip()
        if k in ("env", "algo", "preset"):
            raise GralbError(f"{k} is chosen with --{k}, not as an override {item!r}")
        out[k] = v.strip()
    return out


def fields_of(*groups: str) -> tuple[str, ...]:
    """Names of the Config fields in `groups`."""
    unknown = set(groups) - set(GROUPS)
    if unknown:
        raise ValueError(f"unknown field groups {sorted(unknown)}; choose from {list(GROUPS)}")
    return tuple(f.name for f in dataclasses.fields(Config) if f.metadata["group"] in groups)


# `--resume` may change these: they change how the compiled programs run, not what they compute.
RESUME_FIELDS = fields_of("execution")
# Evaluation of a checkpoint may change these: the test-time procedure and arithmetic, not the model.
EVAL_FIELDS = fields_of("adaptation", "planner", "evaluation", "numerics", "execution")


# What each field may hold, checked by `validate` before anything compiles: ("int", lo) an int >= lo;
# ("float", lo) a finite float >= lo; ("float>", lo) a finite float > lo; ("choice", values); ("bool",);
# ("sizes",) a tuple of ints >= 1; ("letter",) "" or one test task letter; ("letters",) comma-separated
# letters; ("range",) empty or two floats; ("path",) any string. tests/test_configs.py derives bad values
# of every field from this table, and fails for a field that has no entry.
TEST_LETTERS = "abcdefghijklm"
RULES: dict[str, tuple] = {
    "env": ("choice", ENVS), "algo": ("choice", ALGOS), "preset": ("choice", PRESETS), "seed": ("int", 0),
    "num_seeds": ("int", 1), "num_iterations": ("int", 1), "episode_length": ("int", 2), "num_envs": ("int", 1),
    "num_tasks": ("int", 1), "epochs": ("int", 1), "batch_size": ("int", 1), "lr": ("float>", 0.0),
    "psi_lr": ("float", 0.0), "max_grad_norm": ("float>", 0.0), "first_order": ("bool",), "learn_psi": ("bool",),
    "psi_param": ("choice", ("free", "sigmoid")), "psi_max": ("float>", 0.0), "psi_shape": ("choice", ("tensor", "parameter")),
    "clip_apart": ("bool",), "partial_windows": ("bool",), "epoch_unit": ("choice", ("target", "window")),
    "model_inputs": ("choice", ("all", "bounded")), "hidden_sizes": ("sizes",), "rnn_hidden": ("int", 1),
    "rnn_cell": ("choice", ("gru", "lstm")), "train_task": ("letter",), "train_force_range": ("range",),
    "dataset": ("path",), "dataset_minutes": ("float", 0.0), "M": ("int", 1), "K": ("int", 1),
    "inner_lr": ("float>", 0.0), "adapt_min": ("int", 0), "adapt_guard": ("bool",), "planner": ("choice", PLANNERS),
    "train_num_samples": ("int", 1), "train_horizon": ("int", 1), "test_num_samples": ("int", 1),
    "test_horizon": ("int", 1), "mppi_temperature": ("float>", 0.0),
    "mppi_temperature_scale": ("choice", ("absolute", "std")), "mppi_noise_std": ("float>", 0.0),
    "mppi_iterations": ("int", 1), "planner_unroll": ("int", 1), "planner_rollout": ("choice", ("scan", "fused")),
    "eval_tasks": ("letters",), "eval_episodes": ("int", 1), "eval_episode_length": ("int", 0),
    "matmul_precision": ("choice", ("default", "high", "highest", "bfloat16", "tensorfloat32", "float32")),
    "model_dtype": ("choice", MODEL_DTYPES), "split_timing": ("bool",), "cuda_graph_loops": ("bool",),
    "train_chunk": ("int", 1), "budget": ("choice", BUDGETS), "policy_hidden_sizes": ("sizes",),
    "policy_init_std": ("float>", 0.0), "max_kl": ("float>", 0.0), "discount": ("float>", 0.0),
    "gae_lambda": ("float", 0.0), "cg_iters": ("int", 1), "cg_damping": ("float", 0.0),
    "policy_inner_lr": ("float>", 0.0), "value_hidden_sizes": ("sizes",), "unroll_length": ("int", 1),
    "num_minibatches": ("int", 1), "updates_per_batch": ("int", 1), "entropy_cost": ("float", 0.0),
    "reward_scaling": ("float>", 0.0),
}
# Fields that only some algorithms use; a user override of one elsewhere gets a one-line warning.
APPLIES_TO = {
    "psi_lr": ("grbal",), "learn_psi": ("grbal",), "first_order": ("grbal",), "psi_param": ("grbal",),
    "psi_max": ("grbal",), "psi_shape": ("grbal",), "clip_apart": ("grbal",), "partial_windows": ("grbal", "rebal"),
    "epoch_unit": ("grbal", "rebal"),
    "rnn_hidden": ("rebal",), "rnn_cell": ("rebal",), "hidden_sizes": ("grbal", "mb", "mbde"),
    "inner_lr": ("grbal", "mb", "mbde"), "adapt_min": ("grbal", "rebal", "mbde"), "adapt_guard": ("grbal", "rebal", "mbde"),
    **{k: MODEL_FREE for k in ("budget", "policy_hidden_sizes", "discount", "gae_lambda")},
    **{k: ("trpo", "maml") for k in ("policy_init_std", "max_kl", "cg_iters", "cg_damping")},
    "policy_inner_lr": ("maml",),
    **{k: ("ppo",) for k in ("value_hidden_sizes", "unroll_length", "num_minibatches", "updates_per_batch", "entropy_cost",
                             "reward_scaling")},
    **{k: (*MODEL_BASED, "ppo") for k in ("batch_size", "lr")},
    **{k: MODEL_BASED for k in ("epochs", "M", "K", "model_inputs", "planner", "train_num_samples", "train_horizon",
                                "test_num_samples", "test_horizon", "split_timing")},
}


def _check_field(name: str, value: Any, rule: tuple) -> None:
    kind = rule[0]

    def bad(want: str):
        raise GralbError(f"config field {name}={value!r}: {want}")

    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int) or value < rule[1]:
            bad(f"must be an integer >= {rule[1]}")
    elif kind in ("float", "float>"):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            bad("must be a finite number")
        if (kind == "float" and value < rule[1]) or (kind == "float>" and value <= rule[1]):
            bad(f"must be {'>=' if kind == 'float' else '>'} {rule[1]}")
    elif kind == "choice":
        if value not in rule[1]:
            raise GralbError(f"unknown {name} {value!r}{did_you_mean(str(value), rule[1])}; choose from {list(rule[1])}")
    elif kind == "bool":
        if not isinstance(value, bool):
            bad("must be true or false")
    elif kind == "sizes":
        if not isinstance(value, tuple) or any(isinstance(v, bool) or not isinstance(v, int) or v < 1 for v in value):
            bad("must be layer widths >= 1, e.g. 64,64")
    elif kind == "letter":
        if value and (not isinstance(value, str) or len(value) != 1 or value not in TEST_LETTERS):
            bad(f"must be one test task letter of {TEST_LETTERS}")
    elif kind == "letters":
        parts = [p.strip() for p in value.split(",")] if isinstance(value, str) else [None]
        if value and (not all(parts) or any(p not in TEST_LETTERS or len(p) != 1 for p in parts)):
            bad(f"must be comma-separated test task letters of {TEST_LETTERS}")
    elif kind == "range":
        if not isinstance(value, tuple) or (value and (len(value) != 2 or not all(map(math.isfinite, value)))):
            bad("must be two numbers g_min,g_max")
    elif kind == "path" and not isinstance(value, str):
        bad("must be a path")


def _validate_model_free(cfg: Config) -> None:
    if not cfg.discount <= 1.0:
        raise GralbError(f"config field discount={cfg.discount!r}: must be in (0, 1]")
    if not cfg.gae_lambda <= 1.0:
        raise GralbError(f"config field gae_lambda={cfg.gae_lambda!r}: must be in [0, 1]")
    if cfg.algo == "ppo" and (cfg.batch_size * cfg.num_minibatches) % cfg.num_envs:
        raise GralbError(f"ppo: batch_size x num_minibatches = {cfg.batch_size * cfg.num_minibatches} must be a "
                         f"multiple of num_envs={cfg.num_envs} (brax's unrolls per training step)")
    if cfg.algo == "ppo" and (cfg.train_task or cfg.train_force_range):
        raise GralbError("ppo trains on the env's training distribution (brax's auto-reset keeps each env's first "
                         "task): train_task and train_force_range are for trpo, maml and the model-based algorithms")
    if cfg.algo == "maml" and cfg.num_envs % cfg.num_tasks:
        raise GralbError(f"maml: num_envs={cfg.num_envs} must be a multiple of num_tasks={cfg.num_tasks} "
                         "(the same rollouts per task before and after the inner step)")
    if cfg.num_seeds < 1:
        raise GralbError(f"num_seeds must be at least 1, got {cfg.num_seeds}")
    if cfg.train_force_range and cfg.env != "arm_force":
        raise GralbError(f"train_force_range={cfg.train_force_range}: arm_force only")
    if cfg.train_task and cfg.train_force_range:
        raise GralbError("train_task and train_force_range both choose the training tasks: set one")


def validate(cfg: Config) -> None:
    for f in dataclasses.fields(cfg):
        _check_field(f.name, getattr(cfg, f.name), RULES[f.name])
    if cfg.algo in MODEL_FREE:
        _validate_model_free(cfg)
        return
    if cfg.episode_length < cfg.M + cfg.K + 1:
        raise GralbError(f"episode_length={cfg.episode_length} must exceed M + K = {cfg.M + cfg.K}")
    if cfg.eval_episode_length and cfg.eval_episode_length < cfg.M + cfg.K + 1:
        raise GralbError(f"eval_episode_length={cfg.eval_episode_length} must be 0 (= T) or exceed M + K = {cfg.M + cfg.K}")
    if cfg.num_tasks < 1 or cfg.num_envs < 1 or cfg.num_iterations < 1:
        raise GralbError("num_tasks, num_envs and num_iterations must be at least 1")
    if cfg.train_force_range and (cfg.env != "arm_force" or len(cfg.train_force_range) != 2
                                  or not 0 <= cfg.train_force_range[0] <= cfg.train_force_range[1]):
        raise GralbError(f"train_force_range={cfg.train_force_range}: arm_force only, as g_min,g_max with 0 <= g_min <= g_max")
    if cfg.train_task and cfg.train_force_range:
        raise GralbError("train_task and train_force_range both choose the training tasks: set one")
    if cfg.psi_param not in ("free", "sigmoid") or cfg.psi_shape not in ("tensor", "parameter"):
        raise GralbError(f"psi_param must be free or sigmoid and psi_shape tensor or parameter, got "
                         f"{cfg.psi_param!r}, {cfg.psi_shape!r}")
    if cfg.algo == "grbal" and cfg.psi_param == "sigmoid" and not 0 < cfg.inner_lr < cfg.psi_max:
        raise GralbError(f"psi_param=sigmoid needs 0 < inner_lr ({cfg.inner_lr}) < psi_max ({cfg.psi_max})")
    if not 0 <= cfg.adapt_min <= cfg.M:
        raise GralbError(f"adapt_min={cfg.adapt_min} must be between 0 and M = {cfg.M}")
    if cfg.num_seeds < 1:
        raise GralbError(f"num_seeds must be at least 1, got {cfg.num_seeds}")
    if cfg.mppi_temperature_scale not in ("absolute", "std"):
        raise GralbError(f"unknown mppi_temperature_scale {cfg.mppi_temperature_scale!r}; choose from ['absolute', 'std']")
    if not cfg.mppi_temperature > 0:
        raise GralbError(f"mppi_temperature must be positive, got {cfg.mppi_temperature}")
    if cfg.rnn_cell not in ("gru", "lstm"):
        raise GralbError(f"unknown rnn_cell {cfg.rnn_cell!r}; choose from ['gru', 'lstm']")
    if cfg.matmul_precision not in ("default", "high", "highest", "bfloat16", "tensorfloat32", "float32"):
        raise GralbError(f"unknown matmul_precision {cfg.matmul_precision!r}")
    if cfg.train_chunk < 1:
        raise GralbError(f"train_chunk must be at least 1, got {cfg.train_chunk}")
    if cfg.planner_rollout not in ("scan", "fused"):
        raise GralbError(f"unknown planner_rollout {cfg.planner_rollout!r}; choose from ['scan', 'fused']")
    if cfg.planner_rollout == "fused" and cfg.algo == "rebal":
        raise GralbError("planner_rollout=fused is for the MLP models (grbal, mb, mbde), not rebal")
    if cfg.model_dtype not in MODEL_DTYPES:
        raise GralbError(f"unknown model_dtype {cfg.model_dtype!r}; choose from {list(MODEL_DTYPES)}")
    if cfg.model_dtype != "float32" and cfg.algo == "rebal":
        raise GralbError(f"model_dtype={cfg.model_dtype} is for the MLP models (grbal, mb, mbde), not rebal")

