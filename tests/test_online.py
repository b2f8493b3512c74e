"""Algorithm 2: the scanned rollout equals a Python-loop oracle; repeated calls compile nothing."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gralb_jax import planners
from gralb_jax.algorithms.model_based import online
from gralb_jax.configs import get_config
from gralb_jax.experiment import make_learner
from gralb_jax.models.normalizer import Normalizer
from gralb_jax.transitions import Transitions

T = 12
# A smooth MPPI weighting for both planners (see test_rollout_equals_python_loop).
SMOOTH = {f"{p}.{k}": v for p in ("train_planner", "planner") for k, v in (("temperature_scale", "absolute"),
                                                                          ("temperature", 1.0))}


def _setup(hc, algo="grbal"):
    cfg = get_config("hc_disabled", algo, "tiny")
    learner = make_learner(cfg, hc)
    params = learner.init(jax.random.PRNGKey(0))
    norm = Normalizer.identity(hc.observation_size, hc.action_size)
    return cfg, learner, params, norm


def _oracle(hc, cfg, learner, params, norm, key, task):
    """Algorithm 2 written as a plain Python loop over a Python list of transitions."""
    pcfg = cfg.train_planner
    M, K = cfg.learner.M, cfg.learner.K
    key_reset, key_steps = jax.random.split(key)
    state = jax.jit(hc.reset)(key_reset, task)
    step = jax.jit(hc.step)
    past = []
    mean = planners.init_plan(pcfg, hc.action_size)
    actions, errs = [], []

    def window(items):
        pad = M + K - len(items)
        O, A = hc.observation_size, hc.action_size
        obs = jnp.stack([x[0] for x in items] + [jnp.zeros(O)] * 0) if items else jnp.zeros((0, O))
        act = jnp.stack([x[1] for x in items]) if items else jnp.zeros((0, A))
        nxt = jnp.stack([x[2] for x in items]) if items else jnp.zeros((0, O))
        z = lambda d: jnp.zeros((pad, d))
        return Transitions(jnp.concatenate([z(O), obs]), jnp.concatenate([z(A), act]), jnp.concatenate([z(O), nxt]),
                           jnp.concatenate([jnp.zeros(pad), jnp.ones(len(items))]))

    for key_t in jax.random.split(key_steps, T):
        adapted = learner.adapt(params, norm, window(past[-M:] if M else []))
        key_plan, _ = jax.random.split(key_t)
        a, mean, _ = planners.plan(key_plan, pcfg, lambda c, o, u: learner.predict(adapted.theta, norm, c, o, u),
                                   hc.reward, state.obs, adapted.carry, mean)
        recent = past[-K:]
        older = past[:-K][-M:] if len(past) > K else []
        lagged = learner.adapt(params, norm, window(older))
        errs.append(float(learner.loss(lagged, norm, window(recent))))
        nxt = step(state, a)
        past.append((state.obs, a, nxt.obs))
        actions.append(np.asarray(a))
        state = nxt
    return np.array(actions), np.array(errs)


def test_rollout_equals_python_loop(hc):
    cfg, learner, params, norm = _setup(hc)
    # A smooth MPPI weighting: the default (0.1 x the returns' std) is near-argmax on an untrained
    # model, which turns float-order differences between the compiled scan and the eager loop into
    # different candidates after a few steps; this test is about the rollout's structure.
    cfg = cfg.replace(**SMOOTH)
    task = hc.constant_task(hc.disabled_joint(2))
    rollout = jax.jit(online.make_rollout(hc, learner, cfg.train_planner, cfg.learner.M, cfg.learner.K, T))
    out = rollout(jax.random.PRNGKey(5), params, norm, task, jnp.bool_(False))
    assert out.obs.shape == (T, 20) and out.act.shape == (T, 6) and out.err_post.shape == (T,)
    acts, errs = _oracle(hc, cfg, learner, params, norm, jax.random.PRNGKey(5), task)
    np.testing.assert_allclose(np.asarray(out.act), acts, atol=1e-4)
    np.testing.assert_allclose(np.asarray(out.err_post), errs, rtol=1e-4, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(out.err_valid), (np.arange(T) >= cfg.learner.M + cfg.learner.K).astype(np.float32))


def test_history_window_is_chronological():
    h = online.History.create(4, 1, 1)
    for t in range(6):
        h = h.push(jnp.array([float(t)]), jnp.array([0.0]), jnp.array([t + 1.0]), t)
    w = h.window(3, 6)
    np.testing.assert_array_equal(np.asarray(w.obs[:, 0]), [2, 3, 4, 5])
    np.testing.assert_array_equal(np.asarray(w.mask), [0, 1, 1, 1])


def test_batched_rollout_compiles_once(hc):
    cfg, learner, params, norm = _setup(hc, "rebal")
    traces = []
    inner = online.make_batched_rollout(hc, learner, cfg.planner, cfg.learner.M, cfg.learner.K, T)

    def counted(*args):
        traces.append(1)
        return inner(*args)

    f = jax.jit(counted)
    tasks = [hc.constant_task(hc.disabled_joint(j)) for j in (0, 3)]
    for i in range(3):
        batch = jax.tree.map(lambda *x: jnp.stack(x), *tasks[i % 2:] + tasks[:i % 2])
        params = jax.tree.map(lambda p: p * 1.01, params)
        out = f(jax.random.split(jax.random.PRNGKey(i), 2), params, norm, batch, jnp.bool_(i == 0))
        jax.block_until_ready(out)
    assert len(traces) == 1
    assert out.reward.shape == (2, T)
    assert np.isfinite(np.asarray(out.err_post)).all()
    # the batched rollout (resets and episodes in two vmaps) computes what the single-env one vmapped does
    one = online.make_rollout(hc, learner, cfg.planner, cfg.learner.M, cfg.learner.K, T)
    want = jax.jit(jax.vmap(one, in_axes=(0, None, None, 0, None)))(jax.random.split(jax.random.PRNGKey(2), 2),
                                                                   params, norm, batch, jnp.bool_(False))
    jax.tree.map(np.testing.assert_array_equal, out, want)


def test_fused_planner_rollout_drives_the_batch_as_the_scan_one(hc):
    """Algorithm 2 over two envs, each planning with its own adapted GrBAL weights, with the planner's
    rollout as the Pallas kernel (interpreted here) and as the scan: the same actions and errors."""
    cfg, learner, params, norm = _setup(hc)
    cfg = cfg.replace(**SMOOTH)
    tasks = jax.tree.map(lambda *x: jnp.stack(x), *[hc.constant_task(hc.disabled_joint(j)) for j in (1, 4)])
    keys = jax.random.split(jax.random.PRNGKey(7), 2)
    outs = {}
    for rollout in ("scan", "fused"):
        pcfg = cfg.replace(**{"train_planner.rollout": rollout}).train_planner
        assert pcfg.rollout == rollout
        run = jax.jit(online.make_batched_rollout(hc, learner, pcfg, cfg.learner.M, cfg.learner.K, 8))
        outs[rollout] = run(keys, params, norm, tasks, jnp.bool_(False))
    np.testing.assert_allclose(np.asarray(outs["fused"].act), np.asarray(outs["scan"].act), atol=1e-3)
    np.testing.assert_allclose(np.asarray(outs["fused"].err_post), np.asarray(outs["scan"].err_post), rtol=1e-3)


def test_fused_planner_rollout_needs_an_mlp(hc):
    from gralb_jax.errors import GralbError

    cfg, learner, params, norm = _setup(hc, "rebal")
    pcfg = planners.PlannerConfig(num_samples=8, horizon=3, rollout="fused")
    with pytest.raises(GralbError, match="needs an MLP model"):
        jax.eval_shape(online.make_rollout(hc, learner, pcfg, cfg.learner.M, cfg.learner.K, 4), jax.random.PRNGKey(0), params, norm,
                       hc.constant_task(hc.disabled_joint(1)), jnp.bool_(False))
    with pytest.raises(GralbError, match="not rebal"):
        get_config("hc_disabled", "rebal", "tiny", **{"planner.rollout": "fused"})
