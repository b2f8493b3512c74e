"""Update rules: GrBAL's inner step against its closed form, meta-gradients against finite
differences, first-order option, ReBAL masking, MB+DE, and the NaN guard."""

import chex
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from gralb_jax.algorithms.model_based import update_rules as ur
from gralb_jax.algorithms.model_based.meta_train import make_optimizer
from gralb_jax.configs import get_config
from gralb_jax.models.normalizer import Normalizer, fit_normalizer
from gralb_jax.transitions import Transitions

O, A = 3, 2


def _window(key, n, mask=None):
    k1, k2, k3 = jax.random.split(key, 3)
    obs = jax.random.normal(k1, (n, O))
    act = jax.random.uniform(k2, (n, A), minval=-1, maxval=1)
    nxt = obs + 0.1 * jax.random.normal(k3, (n, O)) + 0.05 * jnp.sum(act, -1, keepdims=True)
    return Transitions(obs, act, nxt, jnp.ones((n,)) if mask is None else mask)


def _norm(tr):
    return fit_normalizer(tr.obs, tr.act, tr.next_obs, tr.mask)


def test_grbal_inner_step_closed_form_linear_model():
    """With no hidden layer the model is linear, y = x W + b, and grad of the MSE is closed form."""
    learner = ur.make_grbal(O, A, hidden_sizes=(), M=6, K=4, inner_lr=0.3)
    params = learner.init(jax.random.PRNGKey(0))
    tr = _window(jax.random.PRNGKey(1), 6, mask=jnp.array([0, 1, 1, 1, 1, 1.0]))
    norm = _norm(tr)
    adapted = learner.adapt(params, norm, tr)
    # Closed form: L = sum_i m_i/(sum m) * mean_d (x_i W + b - y_i)_d^2
    x = np.asarray(norm.inputs(tr.obs, tr.act))
    y = np.asarray(norm.delta(tr.obs, tr.next_obs))
    m = np.asarray(tr.mask)
    W = np.asarray(params["theta"]["Dense_0"]["kernel"])
    b = np.asarray(params["theta"]["Dense_0"]["bias"])
    r = x @ W + b - y
    c = 2.0 * m[:, None] / (m.sum() * O)
    gW, gb = x.T @ (c * r), (c * r).sum(0)
    np.testing.assert_allclose(adapted.theta["Dense_0"]["kernel"], W - 0.3 * gW, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(adapted.theta["Dense_0"]["bias"], b - 0.3 * gb, rtol=1e-5, atol=1e-6)


def _fd_check(first_order):
    with jax.enable_x64(True):
        learner = ur.make_grbal(O, A, hidden_sizes=(5,), M=4, K=3, inner_lr=0.05, first_order=first_order)
        params = jax.tree.map(lambda x: x.astype(jnp.float64), learner.init(jax.random.PRNGKey(2)))
        win = jax.tree.map(lambda x: x.astype(jnp.float64), _window(jax.random.PRNGKey(3), 7))
        norm = jax.tree.map(lambda x: x.astype(jnp.float64), _norm(win))

        def f(p):
            return learner.train_loss(p, norm, win)[0]

        grads = jax.grad(f)(params)
        flat, unravel = jax.flatten_util.ravel_pytree(params)
        g_flat = jax.flatten_util.ravel_pytree(grads)[0]
        rng = np.random.default_rng(0)
        idx = rng.choice(flat.size, 12, replace=False)
        eps = 1e-6
        fd = []
        for i in idx:
            e = jnp.zeros_like(flat).at[i].set(eps)
            fd.append((f(unravel(flat + e)) - f(unravel(flat - e))) / (2 * eps))
        return np.asarray(g_flat)[idx], np.array(fd), grads, learner, params, norm, win


def test_meta_gradient_matches_finite_differences():
    g, fd, grads, *_ = _fd_check(first_order=False)
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-8)
    # psi gets a gradient (Algorithm 1, line 14).
    assert all(abs(float(v)) > 0 for v in jax.tree.leaves(grads["psi"]))


def test_first_order_option_is_gradient_at_adapted_params():
    g, fd, grads, learner, params, norm, win = _fd_check(first_order=True)
    with jax.enable_x64(True):
        adapted = learner.adapt(params, norm, win[:4])
        direct = jax.grad(lambda th: learner.loss(ur.Adapted(th, ()), norm, win[4:]))(adapted.theta)
    chex.assert_trees_all_close(grads["theta"], direct, rtol=1e-6, atol=1e-10)
    assert not np.allclose(g, fd, rtol=1e-3)  # first order differs from the exact meta-gradient


def test_mbde_step_uses_fixed_step_and_mb_does_not_adapt():
    mb = ur.make_mb(O, A, (8,))
    de = ur.make_mb(O, A, (8,), dynamic_eval=True, M=5, inner_lr=0.1)
    params = mb.init(jax.random.PRNGKey(0))
    tr = _window(jax.random.PRNGKey(1), 5)
    norm = _norm(tr)
    chex.assert_trees_all_equal(mb.adapt(params, norm, tr).theta, params["theta"])
    g = jax.grad(lambda th: mb.loss(ur.Adapted(th, ()), norm, tr))(params["theta"])
    expect = jax.tree.map(lambda p, gg: p - 0.1 * gg, params["theta"], g)
    chex.assert_trees_all_close(de.adapt(params, norm, tr).theta, expect, rtol=1e-6)
    assert de.loss(de.adapt(params, norm, tr), norm, tr) < mb.loss(mb.adapt(params, norm, tr), norm, tr)


@pytest.mark.parametrize("cell", ["gru", "lstm"])
def test_rebal_masked_entries_leave_hidden_state(cell):
    learner = ur.make_rebal(O, A, 6, cell, M=4, K=3)
    params = learner.init(jax.random.PRNGKey(0))
    tr = _window(jax.random.PRNGKey(1), 4)
    norm = _norm(tr)
    padded = jax.tree.map(lambda x: jnp.concatenate([jnp.zeros_like(x[:2]) + 7.0, x]), tr)
    padded = padded.with_mask(jnp.array([0, 0, 1, 1, 1, 1.0]))
    chex.assert_trees_all_close(learner.adapt(params, norm, tr).carry, learner.adapt(params, norm, padded).carry, atol=1e-6)
    # The hidden state after the window changes the predictions (it is the adaptation).
    a = learner.adapt(params, norm, tr)
    p0, _ = learner.predict(params["theta"], norm, learner.unadapted(params).carry, tr.obs[0], tr.act[0])
    p1, _ = learner.predict(params["theta"], norm, a.carry, tr.obs[0], tr.act[0])
    assert np.abs(np.asarray(p0 - p1)).max() > 1e-6


def test_nan_guard_skips_nonfinite_updates():
    cfg = get_config("hc_disabled", "rebal", "tiny")
    learner = ur.make_rebal(O, A, 4, "gru", 2, 2)
    params = learner.init(jax.random.PRNGKey(0))
    opt = make_optimizer(params, cfg.trainer.lr, cfg.trainer.psi_lr, cfg.trainer.max_grad_norm)
    state = opt.init(params)
    bad = jax.tree.map(lambda x: jnp.full_like(x, jnp.nan), params)
    upd, state = opt.update(bad, state, params)
    new = optax.apply_updates(params, upd)
    chex.assert_trees_all_equal(new, params)
    assert int(state.total_notfinite) == 1
    # Huge gradients are clipped to max_grad_norm.
    huge = jax.tree.map(lambda x: jnp.full_like(x, 1e8), params)
    upd, _ = opt.update(huge, state, params)
    assert all(np.isfinite(np.asarray(u)).all() for u in jax.tree.leaves(upd))


def test_normalizer_round_trip():
    tr = _window(jax.random.PRNGKey(5), 50)
    norm = _norm(tr)
    d = norm.delta(tr.obs, tr.next_obs)
    np.testing.assert_allclose(norm.next_obs(tr.obs, d), tr.next_obs, atol=1e-5)
    np.testing.assert_allclose(np.asarray(d.mean(0)), 0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(d.std(0)), 1, atol=1e-3)
    ident = Normalizer.identity(O, A)
    np.testing.assert_allclose(ident.inputs(tr.obs, tr.act), jnp.concatenate([tr.obs, tr.act], -1))


def test_make_learner_unknown_algo():
    from gralb_jax.errors import GralbError

    with pytest.raises(GralbError, match="unknown algo 'grbl'.*did you mean 'grbal'"):
        ur.make_learner(ur.LearnerConfig(algo="grbl"), O, A)


def test_bfloat16_model_is_float32_within_bf16_rounding():
    """model_dtype=bfloat16 computes the same network in bf16: float32 weights and output, predictions
    off by about bf16's 8-bit mantissa (2^-8 relative), and adaptation still a float32 step."""
    O2, A2 = 20, 6
    f32 = ur.make_grbal(O2, A2, (64, 64), M=4, K=4, inner_lr=0.01)
    bf16 = ur.make_grbal(O2, A2, (64, 64), M=4, K=4, inner_lr=0.01, dtype=jnp.bfloat16)
    params = f32.init(jax.random.PRNGKey(0))
    chex.assert_trees_all_equal_shapes_and_dtypes(params, bf16.init(jax.random.PRNGKey(0)))
    k1, k2 = jax.random.split(jax.random.PRNGKey(1))
    obs, act = jax.random.normal(k1, (256, O2)), jax.random.uniform(k2, (256, A2), minval=-1, maxval=1)
    norm = Normalizer.identity(O2, A2)
    p32 = f32.predict(params["theta"], norm, (), obs, act)[0]
    p16 = bf16.predict(params["theta"], norm, (), obs, act)[0]
    assert p16.dtype == jnp.float32
    d32, d16 = np.asarray(p32 - obs), np.asarray(p16 - obs)
    rel = np.abs(d16 - d32).max() / np.abs(d32).max()
    assert 0 < rel < 0.05, rel
    win = Transitions(obs[:8], act[:8], obs[:8] + 0.1, jnp.ones((8,)))
    adapted = bf16.adapt(params, norm, win)
    chex.assert_trees_all_equal_dtypes(adapted.theta, params["theta"])
    chex.assert_tree_all_finite(adapted.theta)


def test_float16_model_is_nearer_float32_than_bfloat16():
    """model_dtype=float16: fp16's 10-bit mantissa (TF32's) against bf16's 7 bits puts predictions
    several times nearer float32's; weights, outputs and the adaptation step stay float32."""
    O2, A2 = 20, 6
    nets = {dt: ur.make_grbal(O2, A2, (64, 64), M=4, K=4, inner_lr=0.01, dtype=dt)
            for dt in (None, jnp.bfloat16, jnp.float16)}
    params = nets[None].init(jax.random.PRNGKey(0))
    k1, k2 = jax.random.split(jax.random.PRNGKey(1))
    obs, act = jax.random.normal(k1, (256, O2)), jax.random.uniform(k2, (256, A2), minval=-1, maxval=1)
    norm = Normalizer.identity(O2, A2)
    deltas = {dt: np.asarray(n.predict(params["theta"], norm, (), obs, act)[0] - obs) for dt, n in nets.items()}
    assert nets[jnp.float16].predict(params["theta"], norm, (), obs, act)[0].dtype == jnp.float32
    err = {dt: np.abs(deltas[dt] - deltas[None]).max() / np.abs(deltas[None]).max() for dt in (jnp.bfloat16, jnp.float16)}
    assert 0 < err[jnp.float16] < err[jnp.bfloat16] / 3 and err[jnp.float16] < 0.01, err
    win = Transitions(obs[:8], act[:8], obs[:8] + 0.1, jnp.ones((8,)))
    adapted = nets[jnp.float16].adapt(params, norm, win)
    chex.assert_trees_all_equal_dtypes(adapted.theta, params["theta"])
    chex.assert_tree_all_finite(adapted.theta)


def test_model_dtype_config_is_checked():
    from gralb_jax.errors import GralbError

    assert get_config("hc_disabled", "grbal", "tiny", **{"learner.model_dtype": "bfloat16"}).learner.model_dtype == "bfloat16"
    assert get_config("hc_disabled", "grbal", "tiny", **{"learner.model_dtype": "float16"}).learner.model_dtype == "float16"
    with pytest.raises(GralbError, match="unknown learner.model_dtype 'float64'"):
        get_config("hc_disabled", "grbal", "tiny", **{"learner.model_dtype": "float64"})
    with pytest.raises(GralbError, match="not rebal"):
        get_config("hc_disabled", "rebal", "tiny", **{"learner.model_dtype": "bfloat16"})


def test_online_adaptation_falls_back_when_the_step_diverges():
    """adapt_or_keep: the adapted model when finite, the unadapted one when the step is not (here an
    enormous step size on a window of huge values overflows float32)."""
    learner = ur.make_grbal(O, A, (8,), M=4, K=4, inner_lr=0.01)
    params = learner.init(jax.random.PRNGKey(0))
    tr = _window(jax.random.PRNGKey(1), 4)
    norm = _norm(tr)
    good = ur.adapt_or_keep(learner, params, norm, tr)
    chex.assert_trees_all_close(good.theta, learner.adapt(params, norm, tr).theta)
    assert not np.allclose(good.theta["Dense_0"]["kernel"], params["theta"]["Dense_0"]["kernel"])
    wild = jax.tree.map(lambda x: jnp.full_like(x, 1e30), params["psi"])
    huge = tr.replace(obs=tr.obs * 1e20)
    bad_params = {**params, "psi": wild}
    assert not all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(learner.adapt(bad_params, norm, huge).theta))
    kept = ur.adapt_or_keep(learner, bad_params, norm, huge)
    chex.assert_trees_all_equal(kept.theta, params["theta"])
