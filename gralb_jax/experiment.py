"""The experiment builder: from a `Config` to the objects that run it, and from a checkpoint back to
them. Every entry point (train, eval, render, the robot, the benchmarks) builds and loads runs here; the
algorithm's registry entry (`algorithms.ALGORITHMS`) builds its trainer from the config's sections.

    exp = build(get_config("ant_crippled", "grbal", "small"))   # env, learner, trainer
    exp, state = load("runs/ant_crippled_grbal_small_s0")       # and the trained TrainState, leaves [S, ...]
    results = evaluate(exp, state, ["h", "j"], 2, init_keys(exp.cfg, offset=1))   # one {letter: stats} per seed

Every run carries a leading seed axis [S] (S = num_seeds, 1 included): its trainer is a `SeedBatch`,
its states, checkpoints and results are per seed. The model-free baselines (algo trpo, maml, ppo) build a
policy (`exp.policy`) where the model-based algorithms build a learner (`exp.learner`), and evaluate it
on the same test tasks.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import jax

from gralb_jax import algorithms, envs, runtime, test_tasks
from gralb_jax import checkpoint as ckpt
from gralb_jax.algorithms.base import SeedBatch
from gralb_jax.algorithms.model_based import update_rules
from gralb_jax.algorithms.model_based.meta_train import TrainState
from gralb_jax.configs import Config, apply_overrides
from gralb_jax.errors import GralbError


@dataclasses.dataclass(frozen=True)
class Experiment:
    """A run's config and the objects built from it: the env, the trainer over a leading seed axis [S]
    (S = num_seeds, 1 included), and the learner (model-based) or the policy (model-free)."""

    cfg: Config
    env: envs.EnvSpec
    trainer: SeedBatch
    learner: Any = None
    policy: Any = None

    @property
    def seeds(self) -> tuple[int, ...]:
        return seeds_of(self.cfg)

    @property
    def algorithm(self) -> algorithms.Algorithm:
        return algorithms.get(self.cfg.algo)

    @property
    def model_free(self) -> bool:
        return not self.algorithm.model_based

    @property
    def agent(self):
        """What the trained state's parameters drive: the learner or the policy."""
        return self.learner if self.algorithm.model_based else self.policy


def compiler_options(cfg: Config) -> dict:
    """XLA compile options of cfg's training and evaluation programs."""
    return runtime.compiler_options(cfg.execution.cuda_graph_loops)


def eval_episode_length(cfg: Config) -> int:
    return cfg.eval.episode_length or cfg.trainer.episode_length


def seeds_of(cfg: Config) -> tuple[int, ...]:
    """The seeds of cfg's run: seed, seed + 1, ..., seed + num_seeds - 1."""
    return tuple(range(cfg.seed, cfg.seed + cfg.num_seeds))


def init_keys(cfg: Config, offset: int = 0):
    """The PRNG keys [S, 2] of cfg's seeds: PRNGKey(seed + offset) for each."""
    return jax.numpy.stack([jax.random.PRNGKey(s + offset) for s in seeds_of(cfg)])


# ---- building and loading ------------------------------------------------------------------------

def _sample_task(cfg: Config, env: envs.EnvSpec):
    """The training tasks of cfg: one test task's schedule (data.train_task, the MB oracle), a force range
    (data.train_force_range, Fig. 7), or None for the env's training distribution."""
    data = cfg.data
    if data is None or env.offline:
        return None
    if data.train_task:
        task = envs.test_task(env, data.train_task, cfg.trainer.episode_length)
        return lambda key: task
    if data.train_force_range:
        g_min, g_max = data.train_force_range
        return lambda key: env.sample_force_task(key, g_min, g_max)
    return None


def _offline_data(cfg: Config, env, fill_dataset=None):
    """(obs, act, next_obs) [N, T, ...] of an offline env's dataset folder (data.dataset); fill_dataset(folder,
    minutes per condition) first fills an empty folder (the simulated robot's `robot.collect.collect_sim`)."""
    data = cfg.data
    if not data.dataset:
        raise GralbError(f"{cfg.env} trains from data: set data.dataset=FOLDER")
    if fill_dataset is not None and not os.path.exists(os.path.join(data.dataset, "schema.json")):
        print(f"no dataset in {data.dataset}: collecting {data.dataset_minutes:g} min per terrain from the simulated robot")
        fill_dataset(data.dataset, data.dataset_minutes)
    obs, act, nxt, info = env.read_dataset(data.dataset, cfg.trainer.episode_length)
    print(f"dataset {data.dataset}: {info['minutes']:.1f} min, {info['chunks']} chunks of {cfg.trainer.episode_length}, "
          f"{info['per_condition']}")
    return obs, act, nxt


def memory_estimate(cfg: Config, env: envs.EnvSpec) -> dict:
    """{what (the fields that set it): bytes} of the largest arrays a run of cfg holds at once, all seeds: the
    physics state of its env batch, the paths it collects, the stored dataset, the planner's candidates of one
    control step (training and evaluation). A lower bound: XLA's own buffers come on top."""
    S, F = cfg.num_seeds, 4
    O, A = env.observation_size, env.action_size
    data0 = getattr(env, "_data0", None)
    physics = sum(x.nbytes for x in jax.tree.leaves(data0)) if data0 is not None else 0
    tr = cfg.trainer
    E, T = getattr(tr, "num_envs", 0), getattr(tr, "episode_length", 0)  # an algorithm's trainer may have neither
    out = {"the env batch's physics (trainer.num_envs)": S * E * physics,
           "the collected paths (trainer.num_envs x trainer.episode_length)": S * E * T * (2 * O + A + 8) * F}
    if cfg.learner is not None:
        out["the dataset (trainer.num_iterations x trainer.num_envs x trainer.episode_length)"] = (
            S * tr.num_iterations * E * T * (2 * O + A + 2) * F)
        tp, p = cfg.train_planner, cfg.planner
        out["training plans (trainer.num_envs x train_planner.num_samples x horizon)"] = (
            S * E * tp.num_samples * tp.horizon * (O + A) * F)
        n_eval = cfg.eval.episodes * len(env.test_tasks(eval_episode_length(cfg))) if isinstance(env, envs.Env) else 1
        out["evaluation plans (eval.episodes x test tasks x planner.num_samples x horizon)"] = (
            S * n_eval * (p.num_samples * p.horizon * (O + A) * F + physics))
        out["evaluation episodes (eval.episodes x test tasks x eval.episode_length)"] = (
            S * n_eval * eval_episode_length(cfg) * (2 * O + A + 8) * F)
    return out


def available_memory() -> tuple[int | None, str]:
    """(bytes, where) the first device can hold: the accelerator's limit, or the host's available memory."""
    dev = jax.devices()[0]
    if dev.platform != "cpu":
        try:
            stats = dev.memory_stats() or {}
        except Exception:  # noqa: BLE001 - a backend without memory statistics
            stats = {}
        limit = stats.get("bytes_limit")
        return (int(limit) * jax.device_count() if limit else None), f"{jax.device_count()} x {dev.device_kind}"
    try:
        with open("/proc/meminfo") as f:
            info = dict(line.split(":", 1) for line in f)
        return int(info["MemAvailable"].split()[0]) * 1024, "this machine's available memory"
    except (OSError, KeyError, ValueError):
        return None, "this machine"


def check_memory(cfg: Config, env: envs.EnvSpec) -> None:
    """One line, before anything compiles, where cfg's arrays (`memory_estimate`) exceed what the devices hold."""
    parts = memory_estimate(cfg, env)
    need = sum(parts.values())
    have, where = available_memory()
    if have is None or need <= have:
        return
    what, biggest = max(parts.items(), key=lambda kv: kv[1])
    raise GralbError(f"this run needs at least {need / 2**30:.1f} GiB, more than {where} ({have / 2**30:.1f} GiB): "
                     f"{what} alone take {biggest / 2**30:.1f} GiB; make those smaller")


# The agents and trainers of this process's latest builds, newest last: {key: (agent, SeedBatch, the trainer's
# methods)}. A trainer is pure functions, so a build of the same config shares one, and with it the programs it has
# traced and compiled (`SeedBatch.programs`): a second run of a config in a process neither traces nor compiles.
_BUILT: dict = {}
_BUILT_MAX = 8


def _methods(trainer) -> tuple:
    """The functions a trainer's programs trace, as its class holds them now (a patched one is another build)."""
    return tuple(getattr(type(trainer), n, None) for n in ("init", "iteration", "collect", "meta_train"))


def build(cfg: Config, num_paths: int | None = None, fill_dataset=None, mesh=None, reuse: bool = True) -> Experiment:
    """The experiment of cfg: its algorithm's (`algorithms.ALGORITHMS`) agent and trainer for cfg.env.
    Offline envs (the millirobot) read data.dataset, or take only its size `num_paths` (to restore a
    checkpoint); fill_dataset(folder, minutes) first fills an empty dataset folder (`_offline_data`). A run whose
    arrays cannot fit the devices is refused here (`check_memory`).

    reuse: an earlier build in this process of the same config but for its seed (one of the last 8) gives its
    agent and trainer, with the programs that trainer has compiled (`SeedBatch.programs`); False builds anew (to
    time tracing). A build that reads a dataset is never reused: the folder may have changed."""
    env = envs.make(cfg.env)
    check_memory(cfg, env)
    algo = algorithms.get(cfg.algo)
    role = "learner" if algo.model_based else "policy"
    arrays = None
    if env.offline and num_paths is None:
        arrays = _offline_data(cfg, env, fill_dataset)
    key = (cfg.replace(seed=0), num_paths, mesh, algo.build) if reuse and arrays is None else None
    hit = _BUILT.get(key) if key is not None else None
    if hit is not None and hit[2] == _methods(hit[1].trainer):
        _BUILT[key] = _BUILT.pop(key)  # newest last
        return Experiment(cfg, env, hit[1], **{role: hit[0]})
    agent, trainer = algo.build(env, cfg.sections(), mesh=mesh, sample_task=_sample_task(cfg, env), arrays=arrays,
                                num_paths=num_paths)
    batch = SeedBatch(trainer, cfg.num_seeds)
    if key is not None:
        _BUILT.pop(key, None)
        _BUILT[key] = (agent, batch, _methods(trainer))
        while len(_BUILT) > _BUILT_MAX:
            _BUILT.pop(next(iter(_BUILT)))
    return Experiment(cfg, env, batch, **{role: agent})


def workdir_of(checkpoint: str) -> tuple[str, int | None]:
    """(training workdir, step or None for the latest) of a workdir, its checkpoints/ or checkpoints/N."""
    path = os.path.abspath(checkpoint)
    step = None
    if os.path.basename(path).isdigit() and os.path.basename(os.path.dirname(path)) == "checkpoints":
        step, path = int(os.path.basename(path)), os.path.dirname(os.path.dirname(path))
    elif os.path.basename(path) == "checkpoints":
        path = os.path.dirname(path)
    return path, step


def saved_config(workdir: str, step: int | None = None) -> tuple[int, dict, Config]:
    """(step, metadata, Config) of a workdir's latest (or given) checkpoint."""
    step, meta = ckpt.read_meta(workdir, step)
    try:
        cfg = Config.from_dict(meta["config"])
    except (TypeError, GralbError) as e:
        raise GralbError(f"corrupt checkpoint {workdir}: bad config ({e})") from None
    return step, meta, cfg


def load(checkpoint: str) -> tuple[Experiment, TrainState]:
    """The experiment and TrainState saved in a workdir, its checkpoints/ folder or a step folder."""
    if not os.path.exists(os.path.abspath(checkpoint)):
        raise GralbError(f"checkpoint {checkpoint!r} does not exist")
    workdir, step = workdir_of(checkpoint)
    _, meta, cfg = saved_config(workdir, step)
    exp = build(cfg, num_paths=meta.get("dataset_paths"))
    abstract = jax.eval_shape(exp.trainer.init, init_keys(cfg))
    _, state, _ = ckpt.restore(workdir, abstract, step)
    return exp, state


def for_test_time(exp: Experiment, algo: str | None = None, overrides: dict | None = None) -> Experiment:
    """The experiment with test-time changes: `algo` switches MB <-> MB+DE (they share training),
    `overrides` set test-time fields (configs.EVAL_FIELDS); the learner is rebuilt where they change it."""
    cfg = apply_overrides(exp.cfg, overrides or {})
    if algo and algo != cfg.algo:
        if {algo, cfg.algo} != {"mb", "mbde"}:
            raise GralbError(f"cannot evaluate a {cfg.algo} checkpoint as {algo} (only mb <-> mbde)")
        cfg = cfg.replace(algo=algo)
    if exp.model_free or cfg.learner == exp.cfg.learner:
        return dataclasses.replace(exp, cfg=cfg)
    learner = exp.trainer.shared(("learner", cfg.learner), lambda: make_learner(cfg, exp.env))
    return dataclasses.replace(exp, cfg=cfg, learner=learner)


def make_learner(cfg: Config, env: envs.EnvSpec):
    """The update rule and model of cfg's learner section for env (its sizes, and the inputs it keeps)."""
    return update_rules.make_learner(cfg.learner, env.observation_size, env.action_size, tuple(env.unbounded_obs))


def evaluate(exp: Experiment, state: TrainState, letters: list[str], episodes: int, keys,
             episode_length: int | None = None, detail: bool = False, explore: bool = False) -> list[dict]:
    """The algorithm's evaluation (Algorithm 2 with cfg's test-time planner, or the policy's episodes) on
    test tasks `letters` for every seed of the state (its leading [S] axis): a list of S {letter: stats},
    seed s's episodes from keys[s] (e.g. `init_keys(cfg, offset=1)`)."""
    return make_evaluator(exp, letters, episodes, episode_length, detail)(keys, state, explore)


def make_evaluator(exp: Experiment, letters: list[str], episodes: int, episode_length: int | None = None,
                   detail: bool = False):
    """`evaluate_fn(keys, state, explore=False)`: `evaluate` from one program compiled once (for an
    evaluation after every iteration)."""
    if not isinstance(exp.env, envs.Env):
        raise GralbError(f"{exp.cfg.env} is evaluated on its simulated robot: python -m gralb_jax.robot evaluate")
    cfg = exp.cfg
    T = episode_length or eval_episode_length(cfg)
    make = lambda d=detail: exp.algorithm.evaluator(exp.env, exp.agent, cfg.sections(), letters, episodes, T,  # noqa: E731
                                                    compiler_options(cfg), d)
    if isinstance(letters, dict):  # a task table of the caller's own
        return make()
    # One evaluator per (test-time config, tasks, sizes) on the trainer, which a build of the same config shares:
    # its program is compiled once in a process. detail only changes what the host keeps of the results, so
    # the evaluators with and without it run one program (`with_detail`, where the algorithm's evaluator has it).
    key = ("evaluator", cfg.replace(seed=0), id(exp.agent), tuple(letters), episodes, T)
    plain = exp.trainer.shared(key, lambda: make(False))
    if not detail:
        return plain
    return exp.trainer.shared((*key, "detail"), lambda: plain.with_detail(True) if hasattr(plain, "with_detail")
                              else make(True))


def table_title(cfg: Config) -> str:
    return f"evaluation: env={cfg.env} algo={cfg.algo} preset={cfg.preset}"


def format_tables(exp: Experiment, results) -> str:
    """The evaluation tables of `evaluate`'s results, one per seed."""
    title = table_title(exp.cfg)
    return "\n".join(test_tasks.format_table(f"{title} seed={seed}", r) for seed, r in zip(exp.seeds, results, strict=True))


def load_for_robot(checkpoint: str, algo: str | None = None) -> tuple[Experiment, Any, Any]:
    """(exp for test time, params, norm) of a millirobot checkpoint's one seed: what a robot controller
    (`robot.controller.ModelPolicy`) runs; algo='mbde' evaluates an MB checkpoint as MB+DE."""
    exp, state = load(checkpoint)
    if not exp.env.offline or exp.env.name != "millirobot":
        raise GralbError(f"{checkpoint} was trained on {exp.cfg.env}; the bridge runs millirobot checkpoints")
    if exp.cfg.num_seeds != 1:
        raise GralbError(f"{checkpoint} holds {exp.cfg.num_seeds} seeds; a robot runs one: train it with num_seeds=1")
    exp = for_test_time(exp, algo)
    params, norm = jax.tree.map(lambda x: x[0], (state.params, state.norm))
    return exp, params, norm


def __getattr__(name: str):
    if name == "load_policy":  # the old path of the robot's controller from a checkpoint
        import importlib  # noqa: PLC0415
        import warnings  # noqa: PLC0415

        warnings.warn("experiment.load_policy moved to gralb_jax.robot.__main__.load_policy (the builder does not "
                      "import the robot path); import it from there", DeprecationWarning, stacklevel=2)
        return importlib.import_module("gralb_jax.robot.__main__").load_policy
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["available_memory", "check_memory", "memory_estimate", "Experiment", "build", "compiler_options", "eval_episode_length", "evaluate", "for_test_time", "init_keys",
           "load", "load_for_robot", "make_evaluator", "make_learner", "saved_config", "seeds_of", "workdir_of"]
