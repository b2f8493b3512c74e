"""The options the half-cheetah diagnosis compares (issue: GrBAL vs MB at paper size): online adaptation
gated on a full window or guarded by its own loss, a bounded step size, per-parameter step sizes,
theta and psi clipped apart, and meta-training on partial windows."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax

from gralb_jax import experiment
from gralb_jax.algorithms.model_based import update_rules as ur
from gralb_jax.algorithms.model_based.meta_train import make_optimizer
from gralb_jax.configs import get_config
from gralb_jax.models.normalizer import fit_normalizer
from gralb_jax.transitions import Transitions

O, A, M, K = 4, 2, 8, 8


def _data(key, n):
    k1, k2, k3 = jax.random.split(key, 3)
    obs = jax.random.normal(k1, (n, O))
    act = jax.random.uniform(k2, (n, A), minval=-1, maxval=1)
    nxt = obs + 0.1 * jnp.tanh(obs @ jnp.ones((O, O))) + 0.05 * jnp.sum(act, -1, keepdims=True) \
        + 0.01 * jax.random.normal(k3, (n, O))
    return Transitions(obs, act, nxt, jnp.ones((n,)))


def _grbal(psi, **kw):
    learner = ur.make_grbal(O, A, (32, 32), M, K, 0.01, **kw)
    params = learner.init(jax.random.PRNGKey(0))
    return learner, {**params, "psi": jax.tree.map(lambda p: jnp.full_like(p, psi), params["psi"])}


def test_a_short_window_with_a_large_step_explodes_and_adapt_min_keeps_the_prior():
    """One transition and psi = 3.39 (the paper-size run's mean psi): the step wrecks the model's K-step
    error on the rest of the episode's data; adapt_min = M keeps the unadapted model on that window."""
    learner, params = _grbal(3.39)
    tr = _data(jax.random.PRNGKey(1), 200)
    norm = fit_normalizer(tr.obs, tr.act, tr.next_obs, tr.mask)
    window = tr[:M].with_mask(jnp.arange(M) >= M - 1)  # only the newest transition is real
    test = tr[M:]
    before = float(learner.loss(learner.unadapted(params), norm, test))
    after = float(learner.loss(ur.adapt_or_keep(learner, params, norm, window), norm, test))
    assert after > 10 * before, (before, after)
    gated = learner._replace(adapt_min=M)
    chex.assert_trees_all_equal(ur.adapt_or_keep(gated, params, norm, window).theta, params["theta"])
    full = tr[:M]  # a full window is still adapted on
    assert not np.allclose(ur.adapt_or_keep(gated, params, norm, full).theta["Dense_0"]["kernel"],
                           params["theta"]["Dense_0"]["kernel"])


def test_the_guard_refuses_a_step_that_raises_its_own_windows_loss():
    learner, params = _grbal(50.0)
    tr = _data(jax.random.PRNGKey(2), 64)
    norm = fit_normalizer(tr.obs, tr.act, tr.next_obs, tr.mask)
    window = tr[:M]
    stepped = learner.adapt(params, norm, window)
    assert float(learner.loss(stepped, norm, window)) > float(learner.loss(learner.unadapted(params), norm, window))
    guarded = learner._replace(adapt_guard=True)
    chex.assert_trees_all_equal(ur.adapt_or_keep(guarded, params, norm, window).theta, params["theta"])
    small, params_small = _grbal(1e-3)
    kept = ur.adapt_or_keep(small._replace(adapt_guard=True), params_small, norm, window)  # a small step helps
    chex.assert_trees_all_close(kept.theta, small.adapt(params_small, norm, window).theta)


def test_sigmoid_step_sizes_stay_positive_and_bounded():
    learner = ur.make_grbal(O, A, (8,), M, K, 0.01, psi_param="sigmoid", psi_max=0.5)
    params = learner.init(jax.random.PRNGKey(0))
    np.testing.assert_allclose(np.asarray(jax.tree.leaves(learner.step_sizes(params))), 0.01, rtol=1e-5)
    for raw in (-1e4, 1e4):
        sizes = np.asarray(jax.tree.leaves(learner.step_sizes({**params, "psi": jax.tree.map(
            lambda p, r=raw: jnp.full_like(p, r), params["psi"])})))
        assert np.all(sizes >= 0) and np.all(sizes <= 0.5)


def test_per_parameter_step_sizes_are_an_elementwise_step():
    learner = ur.make_grbal(O, A, (8,), M, K, 0.01, psi_shape="parameter")
    params = learner.init(jax.random.PRNGKey(0))
    chex.assert_trees_all_equal_shapes(params["psi"], params["theta"])
    psi = jax.tree.map(lambda p: jax.random.uniform(jax.random.PRNGKey(3), p.shape) * 0.1, params["psi"])
    tr = _data(jax.random.PRNGKey(4), M)
    norm = fit_normalizer(tr.obs, tr.act, tr.next_obs, tr.mask)
    grads = jax.grad(lambda th: learner.loss(ur.Adapted(th, ()), norm, tr))(params["theta"])
    want = jax.tree.map(lambda t, s, g: t - s * g, params["theta"], psi, grads)
    chex.assert_trees_all_close(learner.adapt({**params, "psi": psi}, norm, tr).theta, want, rtol=1e-5, atol=1e-7)


def test_clipping_apart_keeps_thetas_update_when_psis_gradient_explodes():
    learner = ur.make_grbal(O, A, (8,), M, K, 0.01)
    params = learner.init(jax.random.PRNGKey(0))
    g = {"theta": jax.tree.map(lambda x: jnp.full_like(x, 1e-3), params["theta"]),
         "psi": jax.tree.map(lambda x: jnp.full_like(x, 1e6), params["psi"])}
    calm = {**g, "psi": jax.tree.map(jnp.zeros_like, g["psi"])}
    updates = {}
    for apart in (False, True):
        opt = make_optimizer(params, 1e-3, 1e-3, 10.0, clip_apart=apart)
        updates[apart] = opt.update(g, opt.init(params), params)[0]["theta"]
    opt = make_optimizer(params, 1e-3, 1e-3, 10.0, clip_apart=True)
    alone = opt.update(calm, opt.init(params), params)[0]["theta"]
    chex.assert_trees_all_close(updates[True], alone)  # psi's blow-up leaves theta's Adam step as it was
    # Adam normalises magnitudes, so the joint clip shows as theta's share of the clipped norm going to ~0.
    joint = optax.clip_by_global_norm(10.0).update(g, optax.clip_by_global_norm(10.0).init(g))[0]
    assert float(optax.global_norm(joint["theta"])) < 1e-6 < float(optax.global_norm(g["theta"]))


def test_partial_windows_train_on_short_pasts(hc):
    cfg = get_config("hc_disabled", "grbal", "tiny", **{"trainer.partial_windows": True, "trainer.epochs": 3})
    exp = experiment.build(cfg)
    state, m = jax.jit(exp.trainer.iteration)(exp.trainer.init(jax.random.PRNGKey(0)[None]))
    assert np.isfinite(float(m["train_loss_post"][0]))
    plain = experiment.build(cfg.replace(**{"trainer.partial_windows": False}))
    _, m0 = jax.jit(plain.trainer.iteration)(plain.trainer.init(jax.random.PRNGKey(0)[None]))
    assert float(m["train_loss_post"][0]) != float(m0["train_loss_post"][0])  # the masks changed what was trained
