"""The experiment builder: from a `Config` to the objects that run it, and from a checkpoint back to
them. Every entry point (train, eval, render, the robot, the benchmarks) builds and loads runs here, and
this is the only module that reads a `Config` into the library's small typed configs.

    exp = build(get_config("ant_crippled", "grbal", "small"))   # env, learner, trainer
    exp, state = load("runs/ant_crippled_grbal_small_s0")       # and the trained TrainState, leaves [S, ...]
    results = evaluate(exp, state, ["h", "j"], 2, init_keys(exp.cfg, offset=1))   # one {letter: stats} per seed

Every run carries a leading seed axis [S] (S = num_seeds, 1 included): its trainer is a `SeedBatch`,
its states, checkpoints and results are per seed. The model-free baselines (algo trpo, maml, ppo) build
a policy trainer and its policy in place of the trainer and the learner, and evaluate their policy on
the same test tasks.
"""

from __future__ import annotations

import dataclasses
import os

import jax

from gralb_jax import checkpoint as ckpt
from gralb_jax import envs, evaluation, planners, runtime
from gralb_jax.brax_ppo import PPOConfig, PPOTrainer
from gralb_jax.configs import MODEL_FREE, Config, apply_overrides
from gralb_jax.errors import GralbError
from gralb_jax.meta_train import OfflineTrainer, SeedBatch, Trainer, TrainerConfig, TrainState
from gralb_jax.model_free import PolicyTrainer, PolicyTrainerConfig
from gralb_jax.policy_gradient import Policy, PolicyConfig
from gralb_jax.robot.collect import collect_sim
from gralb_jax.robot.controller import ModelPolicy
from gralb_jax.update_rules import Learner, LearnerConfig
from gralb_jax.update_rules import make_learner as _make_learner


@dataclasses.dataclass(frozen=True)
class Experiment:
    """A run's config and the objects built from it."""

    cfg: Config
    env: envs.EnvSpec
    learner: Learner | Policy  # the model's update rule, or a model-free algorithm's policy
    trainer: SeedBatch  # the algorithm's trainer over a leading seed axis [S] (S = num_seeds, 1 included)

    @property
    def seeds(self) -> tuple[int, ...]:
        return seeds_of(self.cfg)

    @property
    def model_free(self) -> bool:
        return self.cfg.algo in MODEL_FREE


# ---- Config -> the library's configs -------------------------------------------------------------

def learner_config(cfg: Config, env: envs.EnvSpec) -> LearnerConfig:
    drop = tuple(env.unbounded_obs) if cfg.model_inputs == "bounded" else ()
    return LearnerConfig(algo=cfg.algo, hidden_sizes=tuple(cfg.hidden_sizes), M=cfg.M, K=cfg.K, inner_lr=cfg.inner_lr,
                         first_order=cfg.first_order, learn_psi=cfg.learn_psi, rnn_hidden=cfg.rnn_hidden,
                         rnn_cell=cfg.rnn_cell, model_dtype=cfg.model_dtype, psi_param=cfg.psi_param,
                         psi_max=cfg.psi_max, psi_shape=cfg.psi_shape, adapt_min=cfg.adapt_min,
                         adapt_guard=cfg.adapt_guard, drop_inputs=drop)


def make_learner(cfg: Config, env: envs.EnvSpec) -> Learner:
    """The update rule and model of cfg.algo for env (its sizes, and the inputs cfg.model_inputs keeps)."""
    return _make_learner(learner_config(cfg, env), env.observation_size, env.action_size)


def planner_config(cfg: Config, test: bool) -> planners.PlannerConfig:
    """The test-time (n_A, H of the tables' test columns) or the training planner of cfg."""
    return planners.PlannerConfig(
        kind=cfg.planner,
        num_samples=cfg.test_num_samples if test else cfg.train_num_samples,
        horizon=cfg.test_horizon if test else cfg.train_horizon,
        temperature=cfg.mppi_temperature,
        temperature_scale=cfg.mppi_temperature_scale,
        noise_std=cfg.mppi_noise_std,
        num_iterations=cfg.mppi_iterations,
        unroll=cfg.planner_unroll,
        rollout=cfg.planner_rollout,
    )


def trainer_config(cfg: Config) -> TrainerConfig:
    return TrainerConfig(num_iterations=cfg.num_iterations, episode_length=cfg.episode_length, num_envs=cfg.num_envs,
                         num_tasks=cfg.num_tasks, epochs=cfg.epochs, batch_size=cfg.batch_size, lr=cfg.lr,
                         psi_lr=cfg.psi_lr, max_grad_norm=cfg.max_grad_norm, M=cfg.M, K=cfg.K,
                         train_chunk=cfg.train_chunk, planner=planner_config(cfg, test=False),
                         clip_apart=cfg.clip_apart, partial_windows=cfg.partial_windows, epoch_unit=cfg.epoch_unit)


def policy_config(cfg: Config) -> PolicyConfig:
    return PolicyConfig(hidden_sizes=tuple(cfg.policy_hidden_sizes), init_std=cfg.policy_init_std, max_kl=cfg.max_kl,
                        discount=cfg.discount, gae_lambda=cfg.gae_lambda, cg_iters=cfg.cg_iters,
                        cg_damping=cfg.cg_damping, inner_lr=cfg.policy_inner_lr)


def policy_trainer_config(cfg: Config) -> PolicyTrainerConfig:
    return PolicyTrainerConfig(algo=cfg.algo, num_iterations=cfg.num_iterations, episode_length=cfg.episode_length,
                               num_envs=cfg.num_envs, num_tasks=cfg.num_tasks, policy=policy_config(cfg))


def ppo_config(cfg: Config) -> PPOConfig:
    return PPOConfig(num_iterations=cfg.num_iterations, episode_length=cfg.episode_length, num_envs=cfg.num_envs,
                     unroll_length=cfg.unroll_length, batch_size=cfg.batch_size, num_minibatches=cfg.num_minibatches,
                     num_updates_per_batch=cfg.updates_per_batch, discounting=cfg.discount, learning_rate=cfg.lr,
                     entropy_cost=cfg.entropy_cost, reward_scaling=cfg.reward_scaling, gae_lambda=cfg.gae_lambda,
                     policy_hidden_sizes=tuple(cfg.policy_hidden_sizes),
                     value_hidden_sizes=tuple(cfg.value_hidden_sizes))


def compiler_options(cfg: Config) -> dict:
    """XLA compile options of cfg's training and evaluation programs."""
    return runtime.compiler_options(cfg.cuda_graph_loops)


def eval_episode_length(cfg: Config) -> int:
    return cfg.eval_episode_length or cfg.episode_length


def seeds_of(cfg: Config) -> tuple[int, ...]:
    """The seeds of cfg's run: seed, seed + 1, ..., seed + num_seeds - 1."""
    return tuple(range(cfg.seed, cfg.seed + cfg.num_seeds))


def init_keys(cfg: Config, offset: int = 0):
    """The PRNG keys [S, 2] of cfg's seeds: PRNGKey(seed + offset) for each."""
    return jax.numpy.stack([jax.random.PRNGKey(s + offset) for s in seeds_of(cfg)])


# ---- building and loading ------------------------------------------------------------------------

def _sample_task(cfg: Config, env: envs.Env):
    """The training tasks of cfg: one test task's schedule (train_task, the MB oracle), a force range
    (train_force_range, Fig. 7), or None for the env's training distribution."""
    if cfg.train_task:
        task = envs.test_task(env, cfg.train_task, cfg.episode_length)
        return lambda key: task
    if cfg.train_force_range:
        g_min, g_max = cfg.train_force_range
        return lambda key: env.sample_force_task(key, g_min, g_max)
    return None


def make_trainer(cfg: Config, env: envs.EnvSpec, learner: Learner, mesh=None, arrays=None,
                 num_paths: int | None = None) -> SeedBatch:
    """Algorithm 1 for cfg: on-policy collection in the env, or (offline envs) meta-training on `arrays`
    (obs, act, next_obs) [N, T, ...], or on `num_paths` paths' worth of structure (restoring)."""
    if cfg.model_dtype == "float16":
        # float16's exponent range is narrow and meta-training has no loss scaling: small gradients
        # would flush to zero. bf16 keeps float32's range.
        raise GralbError("model_dtype=float16 is for evaluation and planning, not training (no loss scaling): "
                         "train in float32 or bfloat16, then evaluate with "
                         "`python -m gralb_jax.eval --checkpoint DIR model_dtype=float16`")
    tcfg = trainer_config(cfg)
    if env.offline:
        if cfg.train_task:
            raise GralbError(f"train_task={cfg.train_task!r}: {cfg.env} trains from recorded data, not on a task")
        trainer = OfflineTrainer(env, learner, tcfg, arrays=arrays, num_paths=num_paths, mesh=mesh)
    else:
        trainer = Trainer(env, learner, tcfg, mesh=mesh, sample_task=_sample_task(cfg, env))
    return SeedBatch(trainer, cfg.num_seeds)


def build(cfg: Config, num_paths: int | None = None, collect_sim_data: bool = False, mesh=None) -> Experiment:
    """The experiment of cfg. Offline envs (the millirobot) read cfg.dataset, or take only its size
    `num_paths` (to restore a checkpoint); collect_sim_data first fills an empty dataset folder from the
    simulated robot."""
    env = envs.make(cfg.env)
    if cfg.algo == "ppo":
        trainer = PPOTrainer(env, ppo_config(cfg), mesh=mesh)
        return Experiment(cfg, env, trainer.policy, SeedBatch(trainer, cfg.num_seeds))
    if cfg.algo in MODEL_FREE:
        trainer = PolicyTrainer(env, policy_trainer_config(cfg), mesh=mesh, sample_task=_sample_task(cfg, env))
        return Experiment(cfg, env, trainer.policy, SeedBatch(trainer, cfg.num_seeds))
    learner = make_learner(cfg, env)
    if not env.offline:
        return Experiment(cfg, env, learner, make_trainer(cfg, env, learner, mesh))
    if num_paths is not None:
        return Experiment(cfg, env, learner, make_trainer(cfg, env, learner, mesh, num_paths=num_paths))
    if not cfg.dataset:
        raise GralbError(f"{cfg.env} trains from data: set dataset=FOLDER")
    if collect_sim_data and not os.path.exists(os.path.join(cfg.dataset, "schema.json")):
        print(f"no dataset in {cfg.dataset}: collecting {cfg.dataset_minutes:g} min per terrain from the simulated robot")
        collect_sim(cfg.dataset, cfg.dataset_minutes)
    obs, act, nxt, info = env.read_dataset(cfg.dataset, cfg.episode_length)
    print(f"dataset {cfg.dataset}: {info['minutes']:.1f} min, {info['chunks']} chunks of {cfg.episode_length}, "
          f"{info['per_condition']}")
    return Experiment(cfg, env, learner, make_trainer(cfg, env, learner, mesh, arrays=(obs, act, nxt)))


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
    if exp.model_free:
        return dataclasses.replace(exp, cfg=cfg)
    learner = exp.learner if learner_config(cfg, exp.env) == learner_config(exp.cfg, exp.env) else \
        make_learner(cfg, exp.env)
    return dataclasses.replace(exp, cfg=cfg, learner=learner)


def evaluate(exp: Experiment, state: TrainState, letters: list[str], episodes: int, keys,
             episode_length: int | None = None, detail: bool = False, explore: bool = False) -> list[dict]:
    """Algorithm 2 with cfg's test-time planner on test tasks `letters` for every seed of the state (its
    leading [S] axis): a list of S {letter: stats}, seed s's episodes from keys[s] (e.g. `init_keys(cfg,
    offset=1)`)."""
    return make_evaluator(exp, letters, episodes, episode_length, detail)(keys, state, explore)


def make_evaluator(exp: Experiment, letters: list[str], episodes: int, episode_length: int | None = None,
                   detail: bool = False):
    """`evaluate_fn(keys, state, explore=False)`: `evaluate` from one program compiled once (for an
    evaluation after every iteration)."""
    if not isinstance(exp.env, envs.Env):
        raise GralbError(f"{exp.cfg.env} is evaluated on its simulated robot: python -m gralb_jax.robot evaluate")
    cfg = exp.cfg
    if exp.model_free:
        R = cfg.num_envs // cfg.num_tasks if cfg.algo == "maml" else 0
        pfn = evaluation.make_policy_evaluator(exp.env, exp.learner, letters, episodes,
                                               episode_length or eval_episode_length(cfg), R, compiler_options(cfg),
                                               detail)
        return lambda keys, state, explore=False: pfn(keys, state.params, state.obs_norm)
    fn = evaluation.make_evaluator(exp.env, exp.learner, planner_config(cfg, test=True), cfg.M, cfg.K, letters,
                                   episodes, episode_length or eval_episode_length(cfg), compiler_options(cfg), detail)
    return lambda keys, state, explore=False: fn(keys, state.params, state.norm, explore)


def table_title(cfg: Config) -> str:
    return f"evaluation: env={cfg.env} algo={cfg.algo} preset={cfg.preset}"


def format_tables(exp: Experiment, results) -> str:
    """The evaluation tables of `evaluate`'s results, one per seed."""
    title = table_title(exp.cfg)
    return "\n".join(evaluation.format_table(f"{title} seed={seed}", r) for seed, r in zip(exp.seeds, results, strict=True))


def load_policy(checkpoint: str, trajectory: str = "straight", algo: str | None = None, seed: int = 0) -> ModelPolicy:
    """The robot controller of a millirobot checkpoint (GrBAL, MB, or MB as MB+DE with algo='mbde')."""
    exp, state = load(checkpoint)
    if not exp.env.offline or exp.env.name != "millirobot":
        raise GralbError(f"{checkpoint} was trained on {exp.cfg.env}; the bridge runs millirobot checkpoints")
    if exp.cfg.num_seeds != 1:
        raise GralbError(f"{checkpoint} holds {exp.cfg.num_seeds} seeds; a robot runs one: train it with num_seeds=1")
    exp = for_test_time(exp, algo)
    params, norm = jax.tree.map(lambda x: x[0], (state.params, state.norm))
    return ModelPolicy(exp.learner, params, norm, planner_config(exp.cfg, test=True), exp.cfg.M,
                       trajectory, seed)


__all__ = ["Experiment", "build", "compiler_options", "evaluate", "for_test_time", "learner_config", "load",
           "load_policy", "make_learner", "make_trainer", "planner_config", "saved_config", "trainer_config",
           "workdir_of"]
