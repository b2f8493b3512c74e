"""Configs: a run's settings as one nested `Config` of typed sections, with named presets `small` (CPU),
`paper` and `tiny` (tests) for every (env, algorithm).

    cfg = get_config("ant_crippled", "grbal", "small", **{"learner.M": 8})
    cfg.learner.M, cfg.trainer.num_iterations, cfg.planner.horizon    # sections are the library's configs
    cfg.replace(**{"trainer.num_iterations": 3})                       # a new, checked Config

A section is the typed config the library takes (`LearnerConfig`, `MetaTrainerConfig`, the training and test
`PlannerConfig`s, `PolicyConfig`, `PPOConfig`, ...); which sections a run has is its algorithm's
(`algorithms.ALGORITHMS`), plus `eval` and `execution` (and `data` where the algorithm takes data). Each
section checks its own fields when built; `Config` checks what spans sections. Command lines set a field
as `section.field=value`.

A preset is laid in layers (`preset_layers`): what every algorithm shares (`COMMON_PRESETS`), the env's facts
(`envs.base.EnvFacts`: T, an offline env's dataset), then the algorithm family's table, a row per robot,
beside the family's code (`algorithms.model_based.presets`; `algorithms.trpo` for TRPO and MAML-RL;
`algorithms.ppo`). `paper` holds the appendix values (Tables 3-5). `resolve` also says where each value comes
from; `python -m gralb_jax.train ... --show-config` prints it.
"""

from __future__ import annotations

import dataclasses
import sys
from typing import Any

from gralb_jax import algorithms
from gralb_jax.algorithms.base import merge
from gralb_jax.algorithms.model_based.update_rules import MODEL_DTYPES
from gralb_jax.envs.registry import ENV_NAMES, REGISTRY
from gralb_jax.envs.registry import OFFLINE_ENVS as REGISTERED_OFFLINE_ENVS
from gralb_jax.envs.registry import facts as env_facts
from gralb_jax.errors import GralbError, did_you_mean
from gralb_jax.fields import Checked, FieldError, check_value, parse, setting, to_plain

# The env names are the registry's; OFFLINE_ENVS train from recorded data instead of collecting in MJX.
ENVS, OFFLINE_ENVS = ENV_NAMES, REGISTERED_OFFLINE_ENVS
ALGOS = tuple(algorithms.ALGORITHMS)
MODEL_BASED = tuple(n for n, a in algorithms.ALGORITHMS.items() if a.model_based)
MODEL_FREE = tuple(n for n, a in algorithms.ALGORITHMS.items() if not a.model_based)
BUDGETS = ("converged", "low_data")
PRESETS = ("small", "paper", "tiny")
MATMUL_PRECISIONS = ("default", "high", "highest", "bfloat16", "tensorfloat32", "float32")


@dataclasses.dataclass(frozen=True)
class DataConfig(Checked):
    """What training collects on or reads: the training tasks, or an offline env's dataset."""

    train_task: str = setting("", ("letter",), "a test task letter: collect on that task alone (the MB oracle)")
    train_force_range: tuple = setting((), ("range",), "arm_force: (g_min, g_max) of the training forces (Fig. 7)")
    dataset: str = setting("", ("path",), "offline envs: folder of the dataset (millirobot: data/millirobot)")
    dataset_minutes: float = setting(0.0, ("float", 0.0), "offline envs: minutes per terrain collected if the "
                                     "folder is empty")

    def check(self):
        if self.train_task and self.train_force_range:
            raise FieldError("train_task", "data.train_task and data.train_force_range both choose the training "
                                           "tasks: set one")


@dataclasses.dataclass(frozen=True)
class EvalConfig(Checked):
    """The evaluation at the end of training (and `gralb_jax.eval`'s defaults)."""

    tasks: str = setting("", ("letters",), "comma-separated test task letters; empty = all test tasks of the env")
    episodes: int = setting(1, ("int", 1), "episodes per task and seed")
    episode_length: int = setting(0, ("int", 0), "0 = the training T")


@dataclasses.dataclass(frozen=True)
class ExecutionConfig(Checked):
    """How the programs compute and run, not what: the matmul precision, the split of an iteration into two
    programs, and CUDA graphs' conditional nodes."""

    matmul_precision: str = setting("default", ("choice", MATMUL_PRECISIONS),
                                    "jax_default_matmul_precision (GPU float32: TF32 by default)")
    split_timing: bool = setting(False, ("bool",), "collection and meta-training as two programs, timed apart",
                                 only=MODEL_BASED)
    # GPU: the iteration's loops (meta-training steps, rollout steps) inside the CUDA graph as conditional
    # nodes, so the host neither waits on each trip's loop condition nor launches each trip's body.
    cuda_graph_loops: bool = setting(False, ("bool",), "the iteration's loops as CUDA graph conditional nodes")


COMMON_SECTIONS = {"eval": EvalConfig, "execution": ExecutionConfig}
SECTION_NAMES = ("data", "learner", "trainer", "train_planner", "planner", "policy", "eval", "execution")


def sections_of(algo: str) -> dict[str, type]:
    """The config sections of `algo`'s runs: section name -> typed config class."""
    a = algorithms.get(algo)
    return {**({"data": DataConfig} if a.takes_data else {}), **a.sections, **COMMON_SECTIONS}


@dataclasses.dataclass(frozen=True)
class Config(Checked):
    """Every setting of a run: the run's own fields, and its algorithm's sections (`sections_of`); a section
    it does not have is None. Build one with `get_config`; change it with `replace` or `apply_overrides`."""

    env: str = setting("hc_disabled", ("choice", ENVS))
    algo: str = setting("grbal", ("choice", lambda: tuple(algorithms.ALGORITHMS)))
    preset: str = setting("small", ("choice", PRESETS))
    seed: int = setting(0, ("int", 0, 2**31 - 1))
    num_seeds: int = setting(1, ("int", 1), "seeds seed, seed + 1, ... trained as one program (a leading seed axis)")
    budget: str = setting("converged", ("choice", BUDGETS), "model-free: env steps 'converged' (the paper's two days "
                          "of experience) or 'low_data' (the model-based runs' data); sets trainer.num_iterations",
                          only=MODEL_FREE)
    data: DataConfig | None = None
    learner: Any = None
    trainer: Any = None
    train_planner: Any = None
    planner: Any = None
    policy: Any = None
    eval: EvalConfig | None = None
    execution: ExecutionConfig | None = None

    # ---- checks --------------------------------------------------------------------------------------

    def check(self):
        want = sections_of(self.algo)
        for name in SECTION_NAMES:
            value = getattr(self, name)
            if name in want and not isinstance(value, want[name]):
                raise GralbError(f"config section {name} of {self.algo} must be a {want[name].__name__}, got "
                                 f"{type(value).__name__}")
            if name not in want and value is not None:
                raise GralbError(f"{self.algo} has no config section {name} (its sections: {', '.join(want)})")
        if self.learner is not None and self.learner.algo != self.algo:
            raise GralbError(f"learner.algo={self.learner.algo!r} differs from the run's algo {self.algo!r}")
        if not algorithms.get(self.algo).model_based and self.env in OFFLINE_ENVS:
            raise GralbError(f"{self.algo} learns a policy by acting in a simulated env; {self.env} has only recorded "
                             "data")
        if self.data is not None:
            self._check_data()
        if self.learner is not None:
            self._check_model_based()

    def _check_data(self):
        d = self.data
        if d.train_force_range and self.env != "arm_force":
            raise GralbError(f"config field data.train_force_range={d.train_force_range}: arm_force only")
        if d.train_task and self.env in OFFLINE_ENVS:
            raise GralbError(f"config field data.train_task={d.train_task!r}: {self.env} trains from recorded data, "
                             "not on a task")

    def _check_model_based(self):
        M, K = self.learner.M, self.learner.K
        if self.trainer.episode_length < M + K + 1:
            raise GralbError(f"config field trainer.episode_length={self.trainer.episode_length}: must exceed "
                             f"learner.M + learner.K = {M + K}")
        if self.eval.episode_length and self.eval.episode_length < M + K + 1:
            raise GralbError(f"config field eval.episode_length={self.eval.episode_length}: must be 0 (= T) or exceed "
                             f"learner.M + learner.K = {M + K}")
        T, T_eval = self.trainer.episode_length, self.eval.episode_length or self.trainer.episode_length
        for name, length, what in (("train_planner", T, "trainer.episode_length"),
                                   ("planner", T_eval, "the evaluation's episode length")):
            if getattr(self, name).horizon > length:
                raise GralbError(f"config field {name}.horizon={getattr(self, name).horizon}: must be at most "
                                 f"{what} ({length}): a plan beyond the episode is never used")
        if self.algo == "rebal":
            for name in ("train_planner", "planner"):
                if getattr(self, name).rollout == "fused":
                    raise GralbError(f"config field {name}.rollout=fused: for the MLP models (grbal, mb, mbde), "
                                     "not rebal")

    # ---- reading ---------------------------------------------------------------------------------------

    def sections(self) -> dict:
        """{name: typed config} of the run's sections."""
        return {name: getattr(self, name) for name in SECTION_NAMES if getattr(self, name) is not None}

    def get(self, name: str):
        """The value of a field by its dotted name ('learner.M', 'seed')."""
        section, field = _split(self, name)
        return getattr(getattr(self, section) if section else self, field)

    def flat(self) -> dict:
        """{dotted name: value} of every field."""
        out = {f.name: getattr(self, f.name) for f in _own_fields()}
        for name, sec in self.sections().items():
            out.update({f"{name}.{f.name}": getattr(sec, f.name) for f in dataclasses.fields(sec)})
        return out

    @property
    def steps_per_iteration(self) -> int:
        """Env steps of one iteration (the trainer section's count: MAML-RL's before and after its inner
        step, PPO's brax training step)."""
        return self.trainer.steps_per_iteration

    # ---- changing --------------------------------------------------------------------------------------

    def replace(self, **changes) -> "Config":
        """A new Config with `changes`: run fields, whole sections, or dotted fields ('trainer.epochs'). A
        change of algo between two algorithms with the same sections (mb <-> mbde) carries the sections over."""
        top, per_section = {}, {}
        for name, value in changes.items():
            if "." in name or name not in {f.name for f in dataclasses.fields(Config)}:
                section, field = _split(self, name)
                per_section.setdefault(section, {})[field] = value
            else:
                top[name] = value
        if "algo" in top and self.learner is not None and "learner" not in top:
            per_section.setdefault("learner", {})["algo"] = top["algo"]
        for section, fields in per_section.items():
            base = top.get(section, getattr(self, section))
            try:
                top[section] = dataclasses.replace(base, **fields)
            except FieldError as e:
                raise e.within(section) from None
        return dataclasses.replace(self, **top)

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in _own_fields()}
        d.update({name: to_plain(sec) for name, sec in self.sections().items()})
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Config":
        """The Config of `to_dict`'s form, or of the flat form runs saved before the sections (migrated:
        each old field to its section's, and the meaning old runs had for fields added since)."""
        d = dict(d)
        if not any(isinstance(d.get(name), dict) for name in SECTION_NAMES):
            d = _migrate_flat(d)
        unknown = set(d) - {f.name for f in _own_fields()} - set(SECTION_NAMES)
        if unknown:
            raise GralbError(f"config has unknown fields {sorted(unknown)}")
        top = {f.name: d[f.name] for f in _own_fields() if f.name in d}
        algo = top.get("algo", cls.algo)
        if algo not in algorithms.ALGORITHMS:
            raise GralbError(f"config has unknown algo {algo!r}")
        return cls(**top, **_build_sections(algo, {k: d[k] for k in SECTION_NAMES if k in d}))


def _own_fields():
    return [f for f in dataclasses.fields(Config) if f.name not in SECTION_NAMES]


def _split(cfg: Config, name: str) -> tuple[str, str]:
    """(section, field) of a dotted name, or ('', field) for a run field; a one-line error for a name cfg
    does not have, naming the new name of an old flat one."""
    own = [f.name for f in _own_fields()]
    if "." not in name:
        if name in own:
            return "", name
        new = [n for n in LEGACY.get(name, ()) if _has(cfg, n)]
        if new:
            raise GralbError(f"config field {name!r} is now {' and '.join(repr(n) for n in new)}")
        if name in SECTION_NAMES and getattr(cfg, name) is not None:
            raise GralbError(f"{name} is a config section: set one of its fields, e.g. "
                             f"{name}.{dataclasses.fields(getattr(cfg, name))[0].name}=VALUE")
        raise GralbError(f"unknown config field {name!r}{did_you_mean(name, list(cfg.flat()))}")
    section, field = name.split(".", 1)
    if section not in SECTION_NAMES or getattr(cfg, section) is None:
        raise GralbError(f"{cfg.algo} has no config section {section!r}{did_you_mean(section, cfg.sections())} "
                         f"(its sections: {', '.join(cfg.sections())})")
    names = [f.name for f in dataclasses.fields(getattr(cfg, section))]
    if field not in names:
        raise GralbError(f"unknown config field {name!r}{did_you_mean(field, names)}; {section} has "
                         f"{', '.join(names)}")
    return section, field


def _has(cfg: Config, name: str) -> bool:
    section, field = name.split(".", 1)
    sec = getattr(cfg, section)
    return sec is not None and field in {f.name for f in dataclasses.fields(sec)}


def _build_sections(algo: str, values: dict) -> dict:
    """{name: typed config} of algo's sections from {name: {field: value}} (missing fields: the class's
    defaults; the learner's algo: the run's)."""
    out = {}
    for name, cls in sections_of(algo).items():
        fields = dict(values.get(name, {}))
        known = {f.name: f for f in dataclasses.fields(cls)}
        bad = set(fields) - set(known)
        if bad:
            field = sorted(bad)[0]
            raise GralbError(f"unknown config field {name}.{field!r}{did_you_mean(field, known)}")
        if "algo" in known:
            fields["algo"] = algo
        fields = {k: parse(f"{name}.{k}", v, known[k].metadata["rule"]) if isinstance(v, list) else v
                  for k, v in fields.items()}
        try:
            out[name] = cls(**fields)
        except FieldError as e:
            raise e.within(name) from None
    return out


# ---- presets -----------------------------------------------------------------------------------------

# Section 4.1: the model-free methods train "until convergence, using the equivalent of about two days of
# real-world experience": 48 h at the robot's control period (hc 17.3M steps, ant and arm 8.6M). At `small`
# the converged budget is SMALL_CONVERGED_FACTOR x the model-based runs' data (a CPU-sized stand-in).
CONVERGED_HOURS = 48.0
SMALL_CONVERGED_FACTOR = 25


def budget_steps(env: str, preset: str, budget: str) -> int:
    """Env steps of a model-free run of `budget` at `preset`: 'low_data' is the MB cell's data (Fig. 4's
    low-data regime), 'converged' two days of experience (Fig. 3's dotted lines; `small`: a multiple)."""
    mb = get_config(env, "mb", preset).trainer
    low = mb.num_iterations * mb.num_envs * mb.episode_length
    if budget == "low_data":
        return low
    if budget != "converged":
        raise GralbError(f"unknown budget {budget!r}; choose from {list(BUDGETS)}")
    if preset == "paper":
        return int(round(CONVERGED_HOURS * 3600 / env_facts(env).dt))
    return SMALL_CONVERGED_FACTOR * low


# What every algorithm's presets share: the evaluation's episodes, and the tests' run at `tiny`.
COMMON_PRESETS = {"small": {"eval": {"episodes": 2}}, "paper": {"eval": {"episodes": 4}},
                  "tiny": {"trainer": {"num_iterations": 2, "episode_length": 24}}}


def _env_layer(env: str, preset: str) -> dict:
    """The env's facts as config fields: T at `small` and `paper`, an offline env's dataset."""
    facts = env_facts(env)
    layer: dict = {}
    if preset in facts.episode_length:
        layer["trainer"] = {"episode_length": facts.episode_length[preset]}
    if preset in facts.data:
        layer["data"] = dict(facts.data[preset])
    return layer


def preset_layers(env: str, algo: str, preset: str) -> list[tuple[str, dict]]:
    """[(source, {section: {field: value}})] that make the preset of (env, algo), in the order they are laid:
    what every algorithm shares, the env's facts, then the algorithm family's table. Only the sections and
    fields the algorithm's config has are kept."""
    a = algorithms.get(algo)
    have = sections_of(algo)
    owner = next(c for c in REGISTRY[env][0].__mro__ if "facts" in vars(c))
    env_source = f"env fact ({owner.__module__}.{owner.__name__}.facts)"
    shared = [("configs.COMMON_PRESETS", COMMON_PRESETS[preset]), (env_source, _env_layer(env, preset))]
    family = a.presets(env_facts(env), preset)
    if isinstance(family, dict):
        family = [(f"{algo}'s presets", family)]
    fields = {name: {f.name for f in dataclasses.fields(cls)} for name, cls in have.items()}
    out = []
    for source, layer in shared:  # of these, only what the algorithm's sections have
        out.append((source, {section: kept for section, values in layer.items() if section in have
                             and (kept := {k: v for k, v in values.items() if k in fields[section]})}))
    # the family's own table: a field its sections lack is an error (`_build_sections`)
    out += [(source, {section: values for section, values in layer.items() if section in have})
            for source, layer in family]
    return out


def resolve(env: str, algo: str, preset: str = "small", overrides: dict | None = None) -> tuple["Config", dict]:
    """(`get_config`'s Config, {dotted field: where its value comes from}): a preset layer's name (the family
    table, an env fact, the shared one), "command line", the model-free "budget", or "default (ClassName)"."""
    if env not in ENVS:
        raise GralbError(f"unknown env {env!r}{did_you_mean(env, ENVS)}; choose from {list(ENVS)}")
    a = algorithms.get(algo)
    if preset not in PRESETS:
        raise GralbError(f"unknown preset {preset!r}; choose from {list(PRESETS)}")
    if not a.model_based and env in OFFLINE_ENVS:
        raise GralbError(f"{algo} learns a policy by acting in a simulated env; {env} has only recorded data")
    overrides = dict(overrides or {})
    layers = preset_layers(env, algo, preset)
    cfg = Config(env=env, algo=algo, preset=preset, **_build_sections(algo, merge(*(layer for _, layer in layers))))
    sources = {name: f"default ({type(getattr(cfg, name.split('.')[0])).__name__})" if "." in name else "default (Config)"
               for name in cfg.flat()}
    sources.update({"env": "--env", "algo": "--algo", "preset": "--preset"})
    for source, layer in layers:
        sources.update({f"{section}.{field}": source for section, values in layer.items() for field in values})
    cfg = apply_overrides(cfg, overrides)
    sources.update({name: "command line" for name in overrides})
    if not a.model_based and preset != "tiny" and "trainer.num_iterations" not in overrides:
        steps = budget_steps(env, preset, cfg.budget)
        cfg = cfg.replace(**{"trainer.num_iterations": max(1, round(steps / cfg.steps_per_iteration))})
        sources["trainer.num_iterations"] = f"budget {cfg.budget} (configs.budget_steps: {steps} env steps)"
    return cfg, sources


def get_config(env: str, algo: str, preset: str = "small", **overrides) -> Config:
    """Default config of (env, algo) under `preset` (`preset_layers`: the shared settings, the env's facts, the
    algorithm family's table), then `overrides` (dotted names, e.g. **{"learner.M": 8}; values or command-line
    strings). A model-free run's trainer.num_iterations follows its budget unless overridden."""
    return resolve(env, algo, preset, overrides)[0]


def show(cfg: "Config", sources: dict) -> str:
    """The resolved config as text, a field per line with where its value comes from."""
    flat = cfg.flat()
    width = max(len(f"{k} = {_text(v)}") for k, v in flat.items())
    lines = [f"# {cfg.env} / {cfg.algo} / {cfg.preset}: every field, and where its value comes from"]
    lines += [f"{f'{k} = {_text(v)}':<{width}}  # {sources.get(k, 'default')}" for k, v in flat.items()]
    return "\n".join(lines)


def _text(v) -> str:
    return ",".join(str(x) for x in v) if isinstance(v, tuple) else str(v)


# ---- overrides ---------------------------------------------------------------------------------------

def _rule(cfg: Config, name: str):
    section, field = _split(cfg, name)
    cls = type(getattr(cfg, section)) if section else Config
    return {f.name: f for f in dataclasses.fields(cls)}[field].metadata


def apply_overrides(cfg: Config, overrides: dict) -> Config:
    """cfg with `overrides` {dotted name: value or command-line string}; a one-line error for an unknown or
    bad one, a one-line warning for a field the run's algorithm does not use."""
    changes = {}
    for name, value in overrides.items():
        meta = _rule(cfg, name)
        if meta.get("fixed"):
            raise GralbError(f"config field {name} is set by the run (--algo), not as an override")
        changes[name] = parse(name, value, meta["rule"])
        check_value(name, changes[name], meta["rule"])
        only = meta.get("only") or ()
        if only and cfg.algo not in only:
            print(f"warning: {name} does not apply to {cfg.algo} (used by {', '.join(only)}); ignored", file=sys.stderr)
    return cfg.replace(**changes)


def parse_overrides(items) -> dict:
    """['learner.M=4', 'seed=1'] -> {'learner.M': '4', 'seed': '1'}. env, algo and preset choose the defaults
    the overrides change, so they come from the command line's own options (--env, --algo, --preset)."""
    out = {}
    for item in items or ():
        if "=" not in item:
            raise GralbError(f"override {item!r} must look like section.field=value (or seed=, num_seeds=, budget=)")
        k, v = item.split("=", 1)
        k = k.strip()
        if k in ("env", "algo", "preset"):
            raise GralbError(f"{k} is chosen with --{k}, not as an override {item!r}")
        if k in out and out[k] != v.strip():
            print(f"warning: {k} is given twice ({out[k]}, then {v.strip()}): the last one counts", file=sys.stderr)
        out[k] = v.strip()
    return out


# `--resume` may change these: they change how the compiled programs run, not what they compute.
RESUME_FIELDS = ("execution.split_timing", "execution.cuda_graph_loops", "trainer.train_chunk",
                 "trainer.num_iterations")
# Evaluation of a checkpoint may change these: the test-time procedure and arithmetic, not the model.
EVAL_FIELDS = ("learner.M", "learner.K", "learner.inner_lr", "learner.adapt_min", "learner.adapt_guard",
               "learner.model_dtype", "planner.*", "eval.*", "execution.*")


def matches(name: str, patterns) -> bool:
    """Whether a dotted name is one of `patterns` ('section.*': every field of the section)."""
    return any(name == p or (p.endswith(".*") and name.startswith(p[:-1])) for p in patterns)


# ---- the flat fields of runs saved before the sections -----------------------------------------------

def _both_planners(field: str) -> tuple[str, str]:
    return f"planner.{field}", f"train_planner.{field}"


# Old flat name -> the new names it goes to (every one the run's algorithm has).
LEGACY: dict[str, tuple[str, ...]] = {
    **{k: (f"trainer.{k}",) for k in ("num_iterations", "episode_length", "num_envs", "num_tasks", "epochs",
                                      "batch_size", "psi_lr", "max_grad_norm", "clip_apart", "partial_windows",
                                      "epoch_unit", "train_chunk", "unroll_length", "num_minibatches",
                                      "entropy_cost", "reward_scaling", "value_hidden_sizes")},
    **{k: (f"learner.{k}",) for k in ("first_order", "learn_psi", "psi_param", "psi_max", "psi_shape", "model_inputs",
                                      "hidden_sizes", "rnn_hidden", "rnn_cell", "M", "K", "inner_lr", "adapt_min",
                                      "adapt_guard", "model_dtype")},
    **{k: (f"data.{k}",) for k in ("train_task", "train_force_range", "dataset", "dataset_minutes")},
    **{k: (f"policy.{k}",) for k in ("max_kl", "cg_iters", "cg_damping")},
    **{k: (f"execution.{k}",) for k in ("matmul_precision", "split_timing", "cuda_graph_loops")},
    "lr": ("trainer.lr", "trainer.learning_rate"),
    "updates_per_batch": ("trainer.num_updates_per_batch",),
    "policy_hidden_sizes": ("policy.hidden_sizes", "trainer.policy_hidden_sizes"),
    "policy_init_std": ("policy.init_std",),
    "policy_inner_lr": ("policy.inner_lr",),
    "discount": ("policy.discount", "trainer.discounting"),
    "gae_lambda": ("policy.gae_lambda", "trainer.gae_lambda"),
    "planner": _both_planners("kind"),
    "train_num_samples": ("train_planner.num_samples",),
    "train_horizon": ("train_planner.horizon",),
    "test_num_samples": ("planner.num_samples",),
    "test_horizon": ("planner.horizon",),
    "mppi_temperature": _both_planners("temperature"),
    "mppi_temperature_scale": _both_planners("temperature_scale"),
    "mppi_noise_std": _both_planners("noise_std"),
    "mppi_iterations": _both_planners("num_iterations"),
    "planner_unroll": _both_planners("unroll"),
    "planner_rollout": _both_planners("rollout"),
    "eval_tasks": ("eval.tasks",),
    "eval_episodes": ("eval.episodes",),
    "eval_episode_length": ("eval.episode_length",),
}


def _migrate_flat(d: dict) -> dict:
    """A flat config dict (runs saved before the sections) in the nested form; fields its algorithm does not
    read are dropped (they did nothing)."""
    d = dict(d)
    if "mppi_temperature" in d and "mppi_temperature_scale" not in d:
        d["mppi_temperature_scale"] = "absolute"  # saved before the scale existed: keep its meaning
    # Saved before these existed: the model saw every input, an epoch counted whole windows, psi was free.
    d.setdefault("model_inputs", "all")
    d.setdefault("epoch_unit", "window")
    d.setdefault("psi_param", "free")
    algo = d.get("algo", Config.algo)
    if algo not in algorithms.ALGORITHMS:
        raise GralbError(f"config has unknown algo {algo!r}")
    have = sections_of(algo)
    out: dict = {f.name: d.pop(f.name) for f in _own_fields() if f.name in d}
    for name, value in d.items():
        if name not in LEGACY:
            raise GralbError(f"config has unknown fields {[name]}")
        for new in LEGACY[name]:
            section, field = new.split(".", 1)
            if section in have and field in {f.name for f in dataclasses.fields(have[section])}:
                out.setdefault(section, {})[field] = value
    return out


__all__ = ["ALGOS", "BUDGETS", "Config", "DataConfig", "ENVS", "EVAL_FIELDS", "EvalConfig", "ExecutionConfig",
           "LEGACY", "MODEL_BASED", "MODEL_DTYPES", "MODEL_FREE", "OFFLINE_ENVS", "PRESETS", "RESUME_FIELDS",
           "apply_overrides", "budget_steps", "get_config", "matches", "parse_overrides", "preset_layers", "resolve",
           "sections_of", "show"]
