"""The model-free baselines: TRPO's pieces against independent references (a direct linear solve, a
hand-computed GAE, the KL bound, finite differences), MAML-RL's inner step against its closed form on a
linear-Gaussian policy, learning on a toy point-goal env, and the CLI on a real env at tiny size."""

from __future__ import annotations

import importlib
import json
import subprocess
import sys

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

from gralb_jax import envs, experiment, render
from gralb_jax import policy_gradient as pg
from gralb_jax.algorithms.maml import MAMLConfig, MAMLTrainer
from gralb_jax.algorithms.ppo import PPOConfig, PPOTrainer
from gralb_jax.algorithms.trpo import PolicyTrainerConfig, TRPOTrainer
from gralb_jax.configs import get_config
from gralb_jax.envs.base import EnvState, make_schedule
from gralb_jax.errors import GralbError
from gralb_jax.models import policy as pol


class PointGoal(envs.Env):
    """A point in the plane steered towards a goal it does not observe: obs = position [2], action [2]
    moves it by 0.1 * action, reward -|position' - goal|. The task is the goal (MAML-RL's 2-D navigation)."""

    name = "point_goal"

    @property
    def observation_size(self):
        return 2

    @property
    def action_size(self):
        return 2

    @property
    def dt(self):
        return 0.1

    @staticmethod
    def reward(obs, action, next_obs):
        raise NotImplementedError  # the goal is task data: step computes the reward

    def reset(self, key, task):
        return EnvState(data=None, obs=jnp.zeros(2), reward=jnp.float32(0.0), step=jnp.int32(0), task=task,
                        diverged=jnp.bool_(False))

    def step(self, state, action):
        goal = state.task.at(state.step)
        pos = state.obs + 0.1 * jnp.clip(action, -1.0, 1.0)
        return state.replace(obs=pos, reward=-jnp.linalg.norm(pos - goal), step=state.step + 1)

    def goal_task(self, goal):
        return make_schedule([(0, jnp.asarray(goal, jnp.float32))], 1)

    def sample_train_task(self, key):
        return self.goal_task(jax.random.uniform(key, (2,), minval=-0.5, maxval=0.5))

    def test_tasks(self, episode_length):
        return {"a": ("goal (0.4, -0.3)", self.goal_task([0.4, -0.3]))}

    def highlight_geoms(self, m, params):
        return np.zeros(0, int)


# ---- TRPO's pieces --------------------------------------------------------------------------------

def test_conjugate_gradient_matches_a_direct_solve():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(12, 12))
    spd = a @ a.T + 0.5 * np.eye(12)
    b = rng.normal(size=12)
    x = pg.conjugate_gradient(lambda v: jnp.asarray(spd, jnp.float32) @ v, jnp.asarray(b, jnp.float32), iters=40)
    np.testing.assert_allclose(np.asarray(x), np.linalg.solve(spd, b), rtol=1e-3, atol=1e-3)
    # a few iterations are a partial solve: the residual shrinks but is not yet zero
    x3 = pg.conjugate_gradient(lambda v: jnp.asarray(spd, jnp.float32) @ v, jnp.asarray(b, jnp.float32), iters=3)
    r0, r3 = np.linalg.norm(b), np.linalg.norm(spd @ np.asarray(x3) - b)
    assert 0 < r3 < r0


def test_gae_matches_a_hand_computed_case():
    r = jnp.array([1.0, 0.0, 2.0])
    v = jnp.array([0.5, 1.0, 0.2, 0.0])  # the episode ends after step 2: V = 0 there
    g, lam = 0.9, 0.5
    d = [1.0 + g * 1.0 - 0.5, 0.0 + g * 0.2 - 1.0, 2.0 + 0.0 - 0.2]  # TD residuals
    want = [d[0] + g * lam * d[1] + (g * lam) ** 2 * d[2], d[1] + g * lam * d[2], d[2]]
    np.testing.assert_allclose(np.asarray(pg.gae(r, v, g, lam)), want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(pg.discounted_returns(r, g)), [1 + 0.81 * 2, 0.9 * 2, 2.0], rtol=1e-6)
    # lambda = 1 with V = 0: advantages are the discounted returns
    np.testing.assert_allclose(np.asarray(pg.gae(r, jnp.zeros(4), g, 1.0)), np.asarray(pg.discounted_returns(r, g)))


def test_linear_baseline_fits_a_linear_target():
    """The ridge fit recovers weights of a target that is linear in the features."""
    rng = np.random.default_rng(1)
    feats = jnp.asarray(rng.normal(size=(500, 6)), jnp.float32)
    w = jnp.asarray(rng.normal(size=6), jnp.float32)
    np.testing.assert_allclose(np.asarray(pol.fit_linear_baseline(feats, feats @ w)), np.asarray(w), atol=1e-3)


def test_cholesky_solve_matches_numpy():
    rng = np.random.default_rng(4)
    a = rng.normal(size=(30, 9))
    spd = a.T @ a + 1e-3 * np.eye(9)
    b = rng.normal(size=9)
    np.testing.assert_allclose(np.asarray(pol.cholesky_solve(jnp.asarray(spd), jnp.asarray(b))), np.linalg.solve(spd, b),
                               rtol=1e-3, atol=1e-4)
    assert not np.all(np.isfinite(np.asarray(pol.cholesky_solve(-jnp.eye(3), jnp.ones(3)))))  # not positive definite


def _batch(policy, key, n=256):
    k1, k2, k3, k4 = jax.random.split(key, 4)
    obs = jax.random.normal(k1, (n, policy.obs_size))
    params = policy.init(k2)
    norm = pol.ObsNormalizer.create(policy.obs_size)
    mean, log_std = policy.dist(params, norm, obs)
    act = mean + jnp.exp(log_std) * jax.random.normal(k3, mean.shape)
    adv = pg.centred(jnp.sum(act * jax.random.normal(k4, (policy.action_size,)), -1) + 0.1 * obs[:, 0])
    return params, norm, pg.Paths(obs, act, jnp.zeros(n)), adv


@pytest.mark.parametrize("max_kl", [0.05, 0.002])
def test_trpo_step_keeps_the_kl_bound_and_improves_the_surrogate(max_kl):
    cfg = pg.PolicyConfig(hidden_sizes=(8,), max_kl=max_kl, cg_iters=10)
    policy = pg.Policy(cfg, 3, 2)
    params, norm, paths, adv = _batch(policy, jax.random.PRNGKey(0))
    surrogate, kl = pg.surrogate_and_kl(policy, norm, paths, adv, params)
    new, info = jax.jit(lambda p: pg.trpo_step(surrogate, kl, p, cfg))(params)
    # the KL recomputed from the distributions themselves, not the step's own bookkeeping
    m0, s0 = policy.dist(params, norm, paths.obs)
    m1, s1 = policy.dist(new, norm, paths.obs)
    kl_new = float(jnp.mean(pol.kl(m0, s0, m1, s1)))
    assert info["accepted"] == 1.0
    assert 0 < kl_new <= max_kl * (1 + 1e-4)
    assert abs(kl_new - float(info["kl"])) < 1e-5
    assert float(surrogate(new)) > float(surrogate(params)) + 1e-4
    # the quadratic model of the KL is close to the truth at the full step (no backtracking needed here)
    assert kl_new > 0.3 * max_kl


def test_trpo_step_refuses_a_step_that_cannot_improve():
    """With zero advantages no step improves the surrogate: the parameters are kept."""
    cfg = pg.PolicyConfig(hidden_sizes=(8,))
    policy = pg.Policy(cfg, 3, 2)
    params, norm, paths, adv = _batch(policy, jax.random.PRNGKey(1))
    surrogate, kl = pg.surrogate_and_kl(policy, norm, paths, jnp.zeros_like(adv), params)
    new, info = pg.trpo_step(surrogate, kl, params, cfg)
    assert info["accepted"] == 0.0
    for a, b in zip(jax.tree.leaves(new), jax.tree.leaves(params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


# ---- MAML-RL's inner step --------------------------------------------------------------------------

def test_inner_step_matches_its_closed_form_on_a_linear_gaussian_policy():
    """mean = W s + b (no hidden layer), std exp(log_std); with A the quadratic reward -|a - c|^2 the
    gradient of mean(log pi(a|s) A) is mean(A (a - mu) / sigma^2 s^T) for W, ... for b and log_std."""
    cfg = pg.PolicyConfig(hidden_sizes=(), init_std=0.7, inner_lr=0.3)
    policy = pg.Policy(cfg, 3, 2)
    key = jax.random.PRNGKey(2)
    params = policy.init(key)
    params = {**params, "Dense_0": {"kernel": jax.random.normal(key, (3, 2)) * 0.5, "bias": jnp.array([0.1, -0.2])}}
    norm = pol.ObsNormalizer.create(3)
    obs = jax.random.uniform(jax.random.fold_in(key, 1), (400, 3), minval=-1, maxval=1)
    mu = obs @ params["Dense_0"]["kernel"] + params["Dense_0"]["bias"]
    sigma = jnp.exp(params["log_std"])
    act = mu + sigma * jax.random.normal(jax.random.fold_in(key, 2), mu.shape)
    adv = -jnp.sum(jnp.square(act - jnp.array([0.5, -0.5])), -1)
    new = pg.inner_step(policy, params, norm, pg.Paths(obs, act, jnp.zeros(400)), adv, cfg.inner_lr)
    z = (act - mu) / sigma**2  # d log pi / d mu
    g_w = jnp.mean(adv[:, None, None] * obs[:, :, None] * z[:, None, :], 0)
    g_b = jnp.mean(adv[:, None] * z, 0)
    g_s = jnp.mean(adv[:, None] * (jnp.square(act - mu) / sigma**2 - 1.0), 0)
    np.testing.assert_allclose(np.asarray(new["Dense_0"]["kernel"]), np.asarray(params["Dense_0"]["kernel"] + 0.3 * g_w),
                               rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(new["Dense_0"]["bias"]), np.asarray(params["Dense_0"]["bias"] + 0.3 * g_b),
                               rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(new["log_std"]), np.asarray(params["log_std"] + 0.3 * g_s), rtol=1e-4, atol=1e-5)


def test_maml_meta_gradient_matches_finite_differences():
    """d/d theta of the post-update surrogate through the inner step (second order), against central
    differences in float64 along random directions."""
    with jax.enable_x64(True):
        cfg = pg.PolicyConfig(hidden_sizes=(5,), inner_lr=0.5)
        policy = pg.Policy(cfg, 3, 2)
        key = jax.random.PRNGKey(3)
        params = jax.tree.map(lambda x: x.astype(jnp.float64) + 0.3 * jax.random.normal(key, x.shape, jnp.float64),
                              policy.init(key))
        norm = jax.tree.map(lambda x: x.astype(jnp.float64), pol.ObsNormalizer.create(3))
        ks = jax.random.split(key, 6)
        pre = pg.Paths(jax.random.normal(ks[0], (64, 3), jnp.float64), jax.random.normal(ks[1], (64, 2), jnp.float64),
                       jnp.zeros(64))
        post = pg.Paths(jax.random.normal(ks[2], (64, 3), jnp.float64), jax.random.normal(ks[3], (64, 2), jnp.float64),
                        jnp.zeros(64))
        adv_pre, adv_post = jax.random.normal(ks[4], (64,), jnp.float64), jax.random.normal(ks[5], (64,), jnp.float64)
        adapt = lambda p: pg.inner_step(policy, p, norm, pre, adv_pre, cfg.inner_lr)  # noqa: E731
        surrogate, _ = pg.surrogate_and_kl(policy, norm, post, adv_post, params, adapt=adapt)
        grad = jax.grad(surrogate)(params)
        flat_g, unravel = jax.flatten_util.ravel_pytree(grad)
        flat_p, _ = jax.flatten_util.ravel_pytree(params)
        # first-order MAML: the post-update surrogate's gradient at theta', the inner step's Jacobian dropped
        theta1 = adapt(params)
        plain, _ = pg.surrogate_and_kl(policy, norm, post, adv_post, theta1)
        first_order = jax.flatten_util.ravel_pytree(jax.grad(plain)(theta1))[0]
        for i in range(3):
            d = jax.random.normal(jax.random.fold_in(key, 10 + i), flat_p.shape, jnp.float64)
            eps = 1e-5
            fd = (surrogate(unravel(flat_p + eps * d)) - surrogate(unravel(flat_p - eps * d))) / (2 * eps)
            np.testing.assert_allclose(float(flat_g @ d), float(fd), rtol=1e-6, atol=1e-9)
        # the second-order term matters: dropping it changes the gradient
        assert float(jnp.linalg.norm(first_order - flat_g)) > 1e-3 * float(jnp.linalg.norm(flat_g))


# ---- learning on a toy -----------------------------------------------------------------------------

def _train(env, trainer_cls, cfg, policy, iterations, sample_task=None):
    trainer = trainer_cls(env, cfg, policy, sample_task=sample_task)
    state = trainer.init(jax.random.PRNGKey(0))
    step = jax.jit(trainer.iteration)
    rows = []
    for _ in range(iterations):
        state, m = step(state)
        rows.append(jax.device_get(m))
    return trainer, state, rows


def test_batched_policy_rollout_is_the_single_rollout_vmapped():
    """`make_batched_policy_rollout` (resets and episodes in two vmaps) against `make_policy_rollout` vmapped, with
    parameters shared and per env, sampled and mean actions."""
    env = PointGoal()
    policy = pg.Policy(pg.PolicyConfig(hidden_sizes=(8,)), env.observation_size, env.action_size)
    params = policy.init(jax.random.PRNGKey(0))
    norm = pg.init_state(policy, jax.random.PRNGKey(0)).obs_norm
    tasks = jax.vmap(env.sample_train_task)(jax.random.split(jax.random.PRNGKey(1), 3))
    keys = jax.random.split(jax.random.PRNGKey(2), 3)
    one = pg.make_policy_rollout(env, policy, 5)
    per_env = jax.tree.map(lambda p: jnp.stack([p, 2 * p, -p]), params)
    for axis, p in ((None, params), (0, per_env)):
        batched = pg.make_batched_policy_rollout(env, policy, 5, params_axis=axis)
        for det in (False, True):
            want = jax.vmap(one, in_axes=(0, axis, None, 0, None))(keys, p, norm, tasks, det)
            jax.tree.map(np.testing.assert_array_equal, batched(keys, p, norm, tasks, det), want)


def test_trpo_learns_to_reach_a_fixed_goal():
    env = PointGoal()
    task = env.goal_task([0.6, -0.4])
    cfg = PolicyTrainerConfig(episode_length=20, num_envs=16, num_tasks=1)
    policy = pg.PolicyConfig(hidden_sizes=(16,), max_kl=0.05, init_std=0.5)
    _, state, rows = _train(env, TRPOTrainer, cfg, policy, 25, sample_task=lambda key: task)
    ret = [float(r["return"]) for r in rows]
    assert all(r["kl"] <= 0.05 * (1 + 1e-4) for r in rows)
    assert np.mean(ret[-3:]) > np.mean(ret[:3]) + 2.0, ret  # 20 steps: about 0.7 per step at the start
    assert float(rows[-1]["env_steps"]) == 25 * 16 * 20


def test_maml_learns_to_adapt_to_unseen_goals():
    """On goals it cannot observe, MAML-RL's post-update return rises above its pre-update return."""
    env = PointGoal()
    cfg = MAMLConfig(episode_length=20, num_envs=32, num_tasks=8)
    policy = pg.PolicyConfig(hidden_sizes=(16,), max_kl=0.02, init_std=0.5, inner_lr=0.5)
    _, _, rows = _train(env, MAMLTrainer, cfg, policy, 30)
    post = [float(r["return"]) for r in rows]
    pre = [float(r["return_pre"]) for r in rows]
    assert np.mean(post[-5:]) > np.mean(post[:5]) + 0.5, post
    assert np.mean(post[-5:]) > np.mean(pre[-5:]), (pre[-5:], post[-5:])
    assert float(rows[-1]["env_steps"]) == 30 * 2 * 32 * 20


class FixedGoal(PointGoal):
    """PointGoal whose training distribution is one goal."""

    def sample_train_task(self, key):
        return self.goal_task([0.6, -0.4])


def test_brax_ppo_learns_to_reach_a_fixed_goal():
    env = FixedGoal()
    cfg = PPOConfig(episode_length=20, num_envs=16, unroll_length=10, batch_size=16, num_minibatches=4,
                    num_updates_per_batch=4, discounting=0.95, learning_rate=3e-3, entropy_cost=1e-3,
                    policy_hidden_sizes=(16,), value_hidden_sizes=(16,))
    trainer = PPOTrainer(env, cfg)
    state = trainer.init(jax.random.PRNGKey(0))
    step = jax.jit(trainer.iteration)
    ret = []
    for _ in range(30):
        state, m = step(state)
        ret.append(float(m["return"]))
    assert all(np.isfinite(ret)), ret  # 640 steps per iteration: every iteration ends 32 episodes
    assert np.mean(ret[-3:]) > np.mean(ret[:3]) + 2.0, ret
    assert float(state.env_steps) == 30 * 16 * 4 * 10


def test_trpo_scores_an_iterations_paths_with_the_previous_iterations_baseline(monkeypatch):
    """rllab's order: the baseline predicts an iteration's values before it is refitted on that iteration's
    paths (zeros at the first), and a fit keeps the normaliser its features were computed under."""
    env = PointGoal()
    trainer = TRPOTrainer(env, PolicyTrainerConfig(episode_length=10, num_envs=8, num_tasks=2),
                          pg.PolicyConfig(hidden_sizes=(8,), cg_iters=3))
    used, original = [], pg.baseline_advantages
    monkeypatch.setattr(pg, "baseline_advantages", lambda norm, paths, w, *a: used.append((norm, w)) or
                        original(norm, paths, w, *a))
    s0 = trainer.init(jax.random.PRNGKey(0))
    s1, _ = trainer.iteration(s0)  # eager: `used` holds the concrete weights each iteration predicted with
    s2, _ = trainer.iteration(s1)
    np.testing.assert_array_equal(np.asarray(used[0][1]), 0.0)
    np.testing.assert_array_equal(np.asarray(used[1][1]), np.asarray(s1.baseline))
    assert float(jnp.abs(s1.baseline).max()) > 0 and float(jnp.abs(s2.baseline - s1.baseline).max()) > 0
    np.testing.assert_array_equal(np.asarray(used[1][0].mean), np.asarray(s0.obs_norm.mean))  # s1's fit's normaliser
    np.testing.assert_array_equal(np.asarray(s1.baseline_norm.mean), np.asarray(s0.obs_norm.mean))
    assert float(jnp.abs(s1.obs_norm.mean - s0.obs_norm.mean).max()) > 0


def test_ppo_envs_draw_a_new_task_every_episode():
    """brax's own auto-reset would return each env to its first task; the training wrappers reset afresh, so
    every episode of T = 3 steps has a goal of its own."""
    from gralb_jax.brax_adapter import BraxAdapter, wrap_for_training

    env = wrap_for_training(BraxAdapter(PointGoal()), episode_length=3)
    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), 4))
    step = jax.jit(env.step)
    goals = []
    for _ in range(9):
        goals.append(np.asarray(jax.vmap(lambda s: s.task.at(0))(state.pipeline_state)))
        state = step(state, jnp.zeros((4, 2)))
    episodes = [goals[i:i + 3] for i in (0, 3, 6)]
    for ep in episodes:
        assert all(np.array_equal(g, ep[0]) for g in ep)  # one goal through an episode
    firsts = np.stack([ep[0] for ep in episodes])  # [episode, env, 2]
    assert len({tuple(np.round(g, 6)) for g in firsts.reshape(-1, 2)}) == 12  # a new goal per episode and env
    np.testing.assert_array_equal(np.asarray(state.obs), 0.0)  # the fresh reset's observation


def test_maml_before_and_after_its_step_act_by_the_same_rule():
    """At test time the return before the inner step is an episode of theta's mean action, as the one after it
    is of theta''s: on an env whose reset ignores the key it is the same whatever the adaptation rollouts drew."""
    from gralb_jax.algorithms.maml import adapt_before_episode

    env = PointGoal()
    policy = pg.Policy(pg.PolicyConfig(hidden_sizes=(8,), init_std=0.5), 2, 2)
    rollout = pg.make_policy_rollout(env, policy, 10)
    params, norm = policy.init(jax.random.PRNGKey(0)), pol.ObsNormalizer.create(2)
    task = env.goal_task([0.3, 0.2])
    prepare = jax.jit(adapt_before_episode(policy, rollout, 3))
    (adapted_1, before_1), (adapted_2, before_2) = (prepare(jax.random.PRNGKey(k), params, norm, task) for k in (1, 2))
    want = float(jnp.sum(rollout(jax.random.PRNGKey(9), params, norm, task, True).reward))
    assert float(before_1) == pytest.approx(want, rel=1e-6) and float(before_2) == pytest.approx(want, rel=1e-6)
    assert float(jnp.abs(adapted_1["log_std"] - adapted_2["log_std"]).max()) > 0  # the stochastic rollouts differ


# ---- configs and the CLI -----------------------------------------------------------------------------

def test_model_free_configs_follow_the_tables():
    cfg = get_config("hc_disabled", "trpo", "paper")
    hc = cfg.trainer
    assert (cfg.policy.max_kl, hc.num_envs * hc.episode_length, hc.num_tasks) == (0.05, 50000, 50)  # Table 3
    assert hc.num_iterations * 50000 == pytest.approx(48 * 3600 / 0.01, rel=0.01)  # two days at dt 0.01
    ant = get_config("ant_crippled", "trpo", "paper").trainer
    assert ant.num_envs * ant.episode_length == 50000 and ant.num_iterations * 50000 == pytest.approx(48 * 3600 / 0.02,
                                                                                                      rel=0.01)
    low = get_config("hc_disabled", "trpo", "paper", budget="low_data").trainer
    mb = get_config("hc_disabled", "mb", "paper").trainer
    assert low.num_iterations * 50000 == pytest.approx(mb.num_iterations * mb.num_envs * mb.episode_length, rel=0.05)
    maml = get_config("ant_crippled", "maml", "paper").trainer
    assert maml.num_iterations * maml.steps_per_iteration == pytest.approx(ant.num_iterations * 50000, rel=0.01)
    assert maml.steps_per_iteration == 2 * maml.num_envs * maml.episode_length
    assert get_config("hc_disabled", "trpo", "small", **{"trainer.num_iterations": 7}).trainer.num_iterations == 7
    # brax's PPO: its training notebook's halfcheetah settings; 327680 steps per training step
    ppo = get_config("hc_disabled", "ppo", "paper").trainer
    assert (ppo.num_envs, ppo.batch_size, ppo.unroll_length, ppo.num_minibatches, ppo.num_updates_per_batch) == (
        2048, 512, 20, 32, 8)
    assert (ppo.discounting, ppo.learning_rate, ppo.entropy_cost) == (0.95, 3e-4, 1e-3)
    assert ppo.num_iterations * 327680 == pytest.approx(48 * 3600 / 0.01, rel=0.05)


def test_each_envs_default_dt_is_its_step():
    """The dt of an env's facts (the converged budget counts in it, read without building the env) is the
    built env's step."""
    for name in envs.ENV_NAMES:
        assert envs.registry.facts(name).dt == pytest.approx(envs.make(name).dt), name


@pytest.mark.parametrize("field,value,message", [
    ("policy.max_kl", "-0.1", "policy.max_kl"), ("trainer.num_envs", "0", "trainer.num_envs"),
    ("policy.discount", "1.5", "policy.discount"), ("policy.gae_lambda", "-1", "policy.gae_lambda"),
    ("policy.cg_iters", "0", "policy.cg_iters"), ("policy.hidden_sizes", "0", "policy.hidden_sizes"),
])
def test_bad_model_free_values_fail_with_one_line(field, value, message):
    with pytest.raises(GralbError, match=message):
        get_config("hc_disabled", "trpo", "tiny", **{field: value})


def test_maml_needs_whole_rollouts_per_task_and_a_simulator():
    with pytest.raises(GralbError, match="multiple of num_tasks"):
        get_config("hc_disabled", "maml", "tiny", **{"trainer.num_envs": 3, "trainer.num_tasks": 2})
    with pytest.raises(GralbError, match="simulated env"):
        get_config("millirobot", "trpo", "small")


def test_trpo_and_maml_train_resume_and_evaluate_through_the_cli(tmp_path):
    """`train` with a checkpoint per iteration, `--resume` to more iterations and the evaluation on the test
    tasks; MAML-RL's reports the adaptation rollouts' return as well; PPO's checkpoint holds env states. (A
    policy's seed axis: the grid's TRPO cell, two seeds, in tests/test_grid.py.) The first run is a real process
    (what a user runs); the others call the same main in this one, which shares its imports and built envs."""
    def run(*args, process=False):
        if process:
            out = subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=900)
            assert out.returncode == 0, out.stderr[-2000:]
            return out.stdout
        assert args[0] == "-m"
        importlib.import_module(args[1]).main(list(args[2:]))
        return ""

    wd = tmp_path / "trpo"
    run("-m", "gralb_jax.train", "--env", "hc_disabled", "--algo", "trpo", "--preset", "tiny", "--workdir", str(wd),
        "--no-progress", "--no-eval", "trainer.num_iterations=1", process=True)
    run("-m", "gralb_jax.train", "--env", "hc_disabled", "--algo", "trpo", "--preset", "tiny", "--workdir", str(wd),
        "--no-progress", "--resume")
    rows = [json.loads(line) for line in open(wd / "metrics.jsonl")]
    assert [r["iteration"] for r in rows] == [0, 1] and rows[1]["env_steps"] == [2 * 4 * 24]
    res, = json.load(open(wd / "eval.json"))["results"]  # one seed
    assert set(res) >= {"a", "b", "c"} and all(np.isfinite(res[k]["return_mean"]) for k in "abc")
    # The picture of a trained policy: its mean actions, replayed here one step at a time.
    env = envs.make("hc_disabled")
    task = envs.test_task(env, "c", 6)
    qpos = render.rollout_qpos(env, task, 6, jax.random.PRNGKey(4), str(wd))
    exp, state = experiment.load(str(wd))
    state = jax.tree.map(lambda x: x[0], state)

    def replay(key):  # each step under the mean action at the observation it reached, in one program
        def body(s, _):
            s = env.step(s, jnp.clip(exp.policy.dist(state.params, state.obs_norm, s.obs)[0], -1.0, 1.0))
            return s, s.data.qpos

        return jax.lax.scan(body, env.reset(key, task), None, length=6)[1]

    want = jax.jit(replay)(jax.random.split(jax.random.PRNGKey(4))[0])
    np.testing.assert_allclose(qpos[1:], np.asarray(want), rtol=1e-4, atol=1e-5)
    wm = tmp_path / "maml"
    out = run("-m", "gralb_jax.train", "--env", "hc_disabled", "--algo", "maml", "--preset", "tiny", "--workdir",
              str(wm), "--no-progress")
    res, = json.load(open(wm / "eval.json"))["results"]
    assert all(np.isfinite(res[k]["return_pre_mean"]) for k in "abc"), out
    # brax's PPO: its env states (MJX Data with empty arrays) in the checkpoint, restored to resume
    wp = tmp_path / "ppo"
    run("-m", "gralb_jax.train", "--env", "hc_disabled", "--algo", "ppo", "--preset", "tiny", "--workdir", str(wp),
        "--no-progress", "--no-eval", "trainer.num_iterations=1")
    run("-m", "gralb_jax.train", "--env", "hc_disabled", "--algo", "ppo", "--preset", "tiny", "--workdir", str(wp),
        "--no-progress", "--resume")
    rows = [json.loads(line) for line in open(wp / "metrics.jsonl")]
    assert [r["env_steps"] for r in rows] == [[40], [80]]
    assert set(json.load(open(wp / "eval.json"))["results"][0]) >= {"a", "b", "c"}
