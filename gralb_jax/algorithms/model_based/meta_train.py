"""Algorithm 1: model-based meta-RL training, one compiled iteration.

iteration(state) = meta_train(collect(state)):
- collect: Algorithm 2 on `num_envs` parallel envs, each with a task sampled from the training
  distribution (random actions at iteration 0), appended to the on-device dataset;
  normalisation statistics refitted on all stored data.
- meta_train: `epochs` passes over the data in windows of M + K transitions (MB: single transitions),
  an epoch counting each transition once as a target (`epoch_unit`); each step takes vmapped inner
  updates and one Adam step on theta and psi.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct

from gralb_jax import dataset as ds_lib
from gralb_jax import planners
from gralb_jax import sharding as shd
from gralb_jax.algorithms.model_based import online
from gralb_jax.fields import Checked, setting
from gralb_jax.models.normalizer import Normalizer
from gralb_jax.numerics import all_finite

# Windows of the data drawn after each meta-training phase to measure the adaptation step (metrics).
DIAGNOSTIC_WINDOWS = 256


@struct.dataclass
class TrainState:
    params: dict
    opt_state: optax.OptState
    norm: Normalizer
    data: ds_lib.Dataset
    iteration: jax.Array  # int32, completed iterations
    key: jax.Array


@dataclasses.dataclass(frozen=True)
class MetaTrainerConfig(Checked):
    """What Algorithm 1 needs besides the env, the learner (its M and K) and the training planner.

    num_iterations x num_envs paths of episode_length steps is the dataset's capacity.
    """

    num_iterations: int = setting(3, ("int", 1))
    episode_length: int = setting(100, ("int", 2), "T")
    num_envs: int = setting(8, ("int", 1), "rollouts per iteration (# TS/itr = num_envs * T)")
    num_tasks: int = setting(8, ("int", 1), "tasks sampled per iteration; env i gets task i % num_tasks")
    epochs: int = setting(5, ("int", 1))
    batch_size: int = setting(64, ("int", 1), "per gradient step: windows of M + K (GrBAL/ReBAL) or transitions (MB)")
    lr: float = setting(1e-3, ("float>", 0.0), "Adam's step size on theta")
    psi_lr: float = setting(1e-3, ("float", 0.0), "eta, Algorithm 1 line 14: Adam's step size on psi",
                           only=("grbal",))
    max_grad_norm: float = setting(10.0, ("float>", 0.0))
    clip_apart: bool = setting(False, ("bool",), "clip theta's and psi's meta-gradients each to max_grad_norm, "
                               "not jointly", only=("grbal",))
    partial_windows: bool = setting(False, ("bool",), "mask a random prefix (0 to M - 1) of each window's past M: "
                                    "train short windows", only=("grbal", "rebal"))
    # 'target': windows counted per K, so GrBAL takes MB's steps at MB's targets per step.
    epoch_unit: str = setting("target", ("choice", ("target", "window")),
                              "an epoch: each stored transition once as one of a window's K targets ('target') or "
                              "once inside a window ('window')", only=("grbal", "rebal"))
    # Meta-training steps per trip of the outer loop. The step count grows with the data, so the loop's
    # length is only known on the device and the host reads its condition back after every trip; an
    # inner loop of train_chunk steps has a known length. The same steps run in the same order either way.
    train_chunk: int = setting(1, ("int", 1), "meta-training steps per trip of the outer loop")

    @property
    def capacity(self) -> int:
        """Paths the on-device dataset of an online run holds: every rollout of every iteration."""
        return self.num_iterations * self.num_envs

    @property
    def steps_per_iteration(self) -> int:
        """Env steps one iteration collects."""
        return self.num_envs * self.episode_length


def make_optimizer(params, lr: float, psi_lr: float, max_grad_norm: float,
                   clip_apart: bool = False) -> optax.GradientTransformation:
    """Adam with lr on theta and psi_lr on psi, global-norm clipping (of both together, or each apart), and a
    skip of non-finite steps."""
    labels = {k: k for k in params}
    if clip_apart:
        clip = lambda: optax.clip_by_global_norm(max_grad_norm)  # noqa: E731
        inner = optax.multi_transform({"theta": optax.chain(clip(), optax.adam(lr)),
                                       "psi": optax.chain(clip(), optax.adam(psi_lr))}, labels)
    else:
        inner = optax.chain(
            optax.clip_by_global_norm(max_grad_norm),
            optax.multi_transform({"theta": optax.adam(lr), "psi": optax.adam(psi_lr)}, labels),
        )
    # NaN guard (the reference's ReBAL loss went to NaN): non-finite updates are dropped.
    return optax.apply_if_finite(inner, max_consecutive_errors=1_000_000)


class MetaTrainer:
    """The pure functions of Algorithm 1 for one env, learner (its M and K) and MetaTrainerConfig: init, collect,
    meta_train, iteration; `planner` is the training planner (n_A, H of the tables' training columns).

    mesh: devices to spread the env batch and the window batch over (default: all visible).
    sample_task(key) -> Task: the tasks collection runs on (default: the env's training distribution,
    `env.sample_train_task`; the MB oracle passes one test task's schedule).
    """

    checkpoint_extra: dict = {}

    def __init__(self, env, learner, cfg: MetaTrainerConfig, planner: planners.PlannerConfig | None = None,
                 mesh=None, sample_task=None):
        planner = planner if planner is not None else planners.PlannerConfig()
        self.cfg, self.env, self.learner, self.planner = cfg, env, learner, planner
        self.sample_task = sample_task if sample_task is not None else env.sample_train_task
        self.mesh = mesh if mesh is not None else shd.data_mesh()
        shd.check_divisible("num_envs", cfg.num_envs, self.mesh)
        shd.check_divisible("batch_size", cfg.batch_size, self.mesh)
        self.rollout = online.make_batched_rollout(env, learner, planner, learner.M, learner.K, cfg.episode_length)

    def _optimizer(self, params) -> optax.GradientTransformation:
        return make_optimizer(params, self.cfg.lr, self.cfg.psi_lr, self.cfg.max_grad_norm, self.cfg.clip_apart)

    def init(self, key) -> TrainState:
        key_params, key = jax.random.split(key)
        params = self.learner.init(key_params)
        opt_state = self._optimizer(params).init(params)
        data, norm = self._initial_data()
        state = TrainState(params, opt_state, norm, data, jnp.int32(0), key)
        return shd.place(state, key, self.mesh)

    def _initial_data(self) -> tuple[ds_lib.Dataset, Normalizer]:
        """(dataset, normaliser) of iteration 0: room for every path the run collects, and no statistics yet."""
        cfg, env = self.cfg, self.env
        data = ds_lib.Dataset.create(cfg.capacity, cfg.episode_length, env.observation_size, env.action_size)
        return data, Normalizer.identity(env.observation_size, env.action_size)

    def collect(self, state: TrainState):
        """Algorithm 2 on num_envs training tasks; returns (state with data added, metrics)."""
        cfg = self.cfg
        key, key_task, key_roll = jax.random.split(state.key, 3)
        task_pool = jax.vmap(self.sample_task)(jax.random.split(key_task, cfg.num_tasks))
        tasks = jax.tree.map(lambda x: x[jnp.arange(cfg.num_envs) % cfg.num_tasks], task_pool)
        keys, tasks = shd.shard_leading((jax.random.split(key_roll, cfg.num_envs), tasks), self.mesh)
        explore = state.iteration == 0
        roll = self.rollout(keys, state.params, state.norm, tasks, explore)
        data = ds_lib.add_paths(state.data, roll.obs, roll.act, roll.next_obs, roll.diverged)
        norm = ds_lib.fit(data)
        # Metrics of the paths kept in the dataset; a non-finite or diverged path is counted, not averaged.
        kept = ds_lib.finite_paths(roll.obs, roll.act, roll.next_obs, roll.diverged)
        w = jnp.where(kept[:, None], roll.err_valid, 0.0)
        pre_mean, pre_median = online.masked_mean_median(roll.err_pre, w)
        post_mean, post_median = online.masked_mean_median(roll.err_post, w)
        metrics = {
            "return": jnp.sum(jnp.where(kept, jnp.sum(roll.reward, axis=-1), 0.0)) / jnp.maximum(jnp.sum(kept), 1),
            "collect_err_pre": pre_mean,
            "collect_err_post": post_mean,
            # A few windows far from the data can dominate the mean by orders of magnitude.
            "collect_err_pre_median": pre_median,
            "collect_err_post_median": post_median,
            "dropped_paths": jnp.sum(~kept).astype(jnp.float32),
            "explore": explore.astype(jnp.float32),
        }
        return state.replace(data=data, norm=norm, key=key), metrics

    def meta_train(self, state: TrainState):
        """`epochs` passes of meta-training over the dataset; returns (state, metrics)."""
        cfg, learner = self.cfg, self.learner
        opt = self._optimizer(state.params)
        L = learner.train_window
        counted = learner.K if cfg.epoch_unit == "target" and L > 1 else L
        num_steps = cfg.epochs * ds_lib.steps_per_epoch(state.data, cfg.batch_size, counted)
        key, key_train = jax.random.split(state.key)

        def batch_loss(params, norm, windows):
            loss, aux = jax.vmap(learner.train_loss, in_axes=(None, None, 0))(params, norm, windows)
            return jnp.mean(loss), jax.tree.map(jnp.mean, aux)

        def body(i, carry):
            params, opt_state, sums = carry
            key_i = jax.random.fold_in(key_train, i)
            windows = ds_lib.sample_windows(state.data, key_i, cfg.batch_size, L)
            if cfg.partial_windows and L > 1:
                # Start-up windows, as an episode's first M steps present them to online adaptation.
                cut = jax.random.randint(jax.random.fold_in(key_i, 1), (cfg.batch_size, 1), 0, learner.M)
                windows = windows.with_mask(jnp.where(jnp.arange(L)[None] < cut, 0.0, windows.mask))
            windows = shd.shard_leading(windows, self.mesh)
            (_, aux), grads = jax.value_and_grad(batch_loss, has_aux=True)(params, state.norm, windows)
            updates, opt_state = opt.update(grads, opt_state, params)
            params = optax.apply_updates(params, updates)
            # The meta-gradient's norms before clipping (theta and psi share one global-norm clip).
            g_theta = optax.global_norm(grads["theta"])
            g_psi = optax.global_norm(grads["psi"]) if "psi" in grads else jnp.float32(0.0)
            if cfg.clip_apart:
                clipped = (g_theta > cfg.max_grad_norm) | (g_psi > cfg.max_grad_norm)
            else:
                clipped = jnp.sqrt(jnp.square(g_theta) + jnp.square(g_psi)) > cfg.max_grad_norm
            step = {**aux, "grad_norm_theta": g_theta, "grad_norm_psi": g_psi, "clipped": clipped.astype(jnp.float32)}
            sums = {k: (v + step[k] if not k.endswith("_max") else jnp.maximum(v, step[k[:-4]]))
                    for k, v in sums.items()}
            return params, opt_state, sums

        zero = {k: jnp.float32(0.0) for k in ("loss_pre", "loss_post", "grad_norm_theta", "grad_norm_psi", "clipped",
                                               "grad_norm_theta_max", "grad_norm_psi_max")}
        carry, k, done = (state.params, state.opt_state, zero), cfg.train_chunk, 0
        if k > 1:
            # Trips of k steps (an inner loop of static length), then the remainder one by one.
            chunk = lambda j, c: jax.lax.fori_loop(0, k, lambda t, cc: body(j * k + t, cc), c)
            carry, done = jax.lax.fori_loop(0, num_steps // k, chunk, carry), (num_steps // k) * k
        params, opt_state, sums = jax.lax.fori_loop(done, num_steps, body, carry)
        n = num_steps.astype(jnp.float32)
        metrics = {
            "train_loss_pre": sums["loss_pre"] / n,
            "train_loss_post": sums["loss_post"] / n,
            "train_steps": num_steps,
            "skipped_nonfinite": opt_state.total_notfinite.astype(jnp.float32),
            "data_size": state.data.num_transitions(),
            "grad_norm_theta_mean": sums["grad_norm_theta"] / n,
            "grad_norm_theta_max": sums["grad_norm_theta_max"],
            "clipped_share": sums["clipped"] / n,
            # 1 where every weight (and psi) is finite: the driver refuses to checkpoint anything else
            "params_finite": all_finite(params).astype(jnp.float32),
        }
        if "psi" in params:
            # The step sizes the inner step uses, one per weight tensor (or per parameter).
            sizes = learner.step_sizes(params) if learner.step_sizes is not None else params["psi"]
            psi = jnp.concatenate([jnp.ravel(x) for x in jax.tree.leaves(sizes)])
            metrics.update(psi_mean=jnp.mean(psi), psi_min=jnp.min(psi), psi_median=jnp.median(psi), psi_max=jnp.max(psi),
                           grad_norm_psi_mean=sums["grad_norm_psi"] / n, grad_norm_psi_max=sums["grad_norm_psi_max"])
        if L > 1:
            # The adaptation step on fresh windows of the data (a key of its own: training draws no fewer
            # windows): how often it helps, and how far its worst cases go.
            w = ds_lib.sample_windows(state.data, jax.random.fold_in(key_train, 2**31 - 1), DIAGNOSTIC_WINDOWS, L)
            _, aux = jax.vmap(learner.train_loss, in_axes=(None, None, 0))(params, state.norm, w)
            ratio = aux["loss_post"] / jnp.maximum(aux["loss_pre"], 1e-12)
            metrics.update(window_ratio_median=jnp.median(ratio), window_ratio_p90=jnp.percentile(ratio, 90),
                           window_ratio_p99=jnp.percentile(ratio, 99), window_worse_share=jnp.mean(ratio > 1.0))
            if learner.inner_grad_norm is not None:
                g = jax.vmap(learner.inner_grad_norm, in_axes=(None, None, 0))(params, state.norm, w)
                metrics.update(inner_grad_norm_median=jnp.median(g), inner_grad_norm_max=jnp.max(g))
        new = state.replace(params=params, opt_state=opt_state, key=key, iteration=state.iteration + 1)
        return new, metrics

    def iteration(self, state: TrainState):
        state, m1 = self.collect(state)
        state, m2 = self.meta_train(state)
        return state, {**m1, **m2}


class OfflineMetaTrainer(MetaTrainer):
    """Algorithm 1 on a fixed dataset (robot data, e.g. the millirobot's random-policy runs of
    Appendix C): no collection; each iteration is `epochs` passes of meta-training.

    arrays: (obs, act, next_obs) [N, T, ...] with T = cfg.episode_length; or None with `num_paths`
    to build the state's structure only (restoring a checkpoint).
    """

    def __init__(self, env, learner, cfg: MetaTrainerConfig, arrays=None, num_paths: int | None = None, mesh=None):
        self.cfg, self.env, self.learner = cfg, env, learner
        self.mesh = mesh if mesh is not None else shd.data_mesh()
        shd.check_divisible("batch_size", cfg.batch_size, self.mesh)
        self.arrays = arrays
        self.num_paths = int(arrays[0].shape[0]) if arrays is not None else int(num_paths)
        self.checkpoint_extra = {"dataset_paths": self.num_paths}

    def _initial_data(self) -> tuple[ds_lib.Dataset, Normalizer]:
        """(dataset, normaliser) of the recorded paths, or of their size alone (restoring a checkpoint)."""
        cfg, env = self.cfg, self.env
        data = ds_lib.Dataset.create(self.num_paths, cfg.episode_length, env.observation_size, env.action_size)
        if self.arrays is None:
            return data, Normalizer.identity(env.observation_size, env.action_size)
        data = ds_lib.add_paths(data, *(jnp.asarray(a, jnp.float32) for a in self.arrays))
        return data, ds_lib.fit(data)

    def collect(self, state: TrainState):
        return state, {}

    def iteration(self, state: TrainState):
        return self.meta_train(state)


__all__ = ["DIAGNOSTIC_WINDOWS", "MetaTrainer", "MetaTrainerConfig", "OfflineMetaTrainer", "TrainState", "make_optimizer"]
