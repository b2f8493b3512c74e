"""GrBAL's meta-model defaults, each against the failure it prevents: the meta-batch (MB's targets per
step at MB's number of steps), the model's input without absolute positions, checkpoints saved before
either, and the reference code's settings still reachable."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.ablate import REFERENCE, _resolve, reference_windows
from gralb_jax import dataset as ds_lib
from gralb_jax import envs, experiment, planners
from gralb_jax.configs import get_config
from gralb_jax.models.normalizer import fit_normalizer
from gralb_jax.transitions import Transitions


@pytest.mark.parametrize("env,preset", [("hc_disabled", "small"), ("ant_crippled", "small"),
                                        ("hc_disabled", "paper"), ("ant_crippled", "paper")])
def test_grbal_takes_mbs_targets_per_step_at_mbs_number_of_steps(env, preset):
    mb, grbal = get_config(env, "mb", preset), get_config(env, "grbal", preset)
    assert grbal.trainer.batch_size * grbal.learner.K >= mb.trainer.batch_size  # targets per meta-gradient step
    ds = ds_lib.Dataset.create(40, 150, 2, 1).replace(num_paths=jnp.int32(40))  # 6000 transitions
    steps_mb = int(ds_lib.steps_per_epoch(ds, mb.trainer.batch_size, 1))
    steps_grbal = int(ds_lib.steps_per_epoch(ds, grbal.trainer.batch_size, grbal.learner.K))  # epoch_unit=target
    # Equal where K divides MB's batch (hc: 64 / 16; paper ant: 500 / 10); small ant rounds 6.4 windows up to 8.
    assert grbal.trainer.epoch_unit == "target" and 0.78 * steps_mb <= steps_grbal <= steps_mb + 1
    # The reading it replaces: windows of M + K holding MB's transitions, an epoch counted per window.
    old = reference_windows(grbal)
    if preset == "small":
        assert old * grbal.learner.K < mb.trainer.batch_size  # half of MB's targets per step (2 windows x 16 at hc)
    assert old * (grbal.learner.M + grbal.learner.K) <= 1.1 * mb.trainer.batch_size + grbal.learner.M + grbal.learner.K


def test_meta_training_counts_an_epoch_in_targets(hc):
    """The train_steps metric of one iteration: epochs x ceil(N / K / B) steps per target epoch, x ceil(N / (M + K) / B)
    per window epoch."""
    for unit, per in (("target", 4), ("window", 8)):
        cfg = get_config("hc_disabled", "grbal", "tiny", **{"trainer.epoch_unit": unit, "trainer.epochs": 2})
        exp = experiment.build(cfg)
        _, m = jax.jit(exp.trainer.iteration)(exp.trainer.init(jax.random.PRNGKey(0)[None]))
        n = cfg.trainer.num_envs * cfg.trainer.episode_length
        assert int(m["train_steps"][0]) == cfg.trainer.epochs * -(-(n // per) // cfg.trainer.batch_size), unit


def _hc_window(env, key, n=24):
    k1, k2, k3 = jax.random.split(key, 3)
    obs = jax.random.normal(k1, (n, env.observation_size))
    act = jax.random.uniform(k2, (n, env.action_size), minval=-1, maxval=1)
    nxt = obs + 0.05 * jax.random.normal(k3, obs.shape)
    return Transitions(obs, act, nxt, jnp.ones((n,)))


@pytest.mark.parametrize("algo", ["grbal", "mb", "rebal"])
def test_bounded_inputs_make_the_model_blind_to_absolute_position(hc, algo):
    """Shift the torso's x (obs entry 17) by 50 m: under model_inputs=bounded the predicted change of state,
    and GrBAL's adapted weights, stay the same; with every input they move."""
    tr = _hc_window(hc, jax.random.PRNGKey(0))
    far = tr.replace(obs=tr.obs.at[:, 17].add(50.0), next_obs=tr.next_obs.at[:, 17].add(50.0))
    norm = fit_normalizer(tr.obs, tr.act, tr.next_obs, tr.mask)
    for inputs, same in (("bounded", True), ("all", False)):
        cfg = get_config("hc_disabled", algo, "tiny", **{"learner.model_inputs": inputs})
        learner = experiment.make_learner(cfg, hc)
        params = learner.init(jax.random.PRNGKey(1))
        adapted = {w: learner.adapt(params, norm, x[:8]) for w, x in (("near", tr), ("far", far))}

        def delta(a, x):
            carry = a.carry
            nxt, _ = learner.predict(a.theta, norm, carry, x.obs[8], x.act[8])
            return nxt - x.obs[8]

        d_near, d_far = delta(adapted["near"], tr), delta(adapted["far"], far)
        if same:
            np.testing.assert_allclose(d_far, d_near, rtol=1e-5, atol=1e-5)
            chex.assert_trees_all_close(adapted["far"].theta, adapted["near"].theta, rtol=1e-5, atol=1e-6)
        else:
            assert float(jnp.max(jnp.abs(d_far - d_near))) > 1e-3


def test_bounded_inputs_in_the_fused_planner_rollout(hc):
    """The fused kernel drops the same inputs as the scan rollout (interpreted on the CPU)."""
    cfg = get_config("hc_disabled", "grbal", "tiny", **{"learner.model_inputs": "bounded"})
    learner = experiment.make_learner(cfg, hc)
    theta = learner.init(jax.random.PRNGKey(0))["theta"]
    tr = _hc_window(hc, jax.random.PRNGKey(2))
    norm = fit_normalizer(tr.obs, tr.act, tr.next_obs, tr.mask)
    acts = jax.random.uniform(jax.random.PRNGKey(3), (16, 3, hc.action_size), minval=-1, maxval=1)
    obs0 = tr.obs[0].at[17].add(30.0)
    step = lambda c, x, a: learner.predict(theta, norm, c, x, a)  # noqa: E731
    want = planners.rollout_returns(step, hc.reward, obs0, (), acts)
    got = jax.jit(lambda o, a: learner.fused_rollout(theta, norm, hc.reward, block_rows=16, chunk=16)(o, (), a))(obs0, acts)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-3)


def test_each_env_names_positions_that_grow_and_only_those():
    hc, ant = envs.make("hc_disabled"), envs.make("ant_crippled")
    assert hc.unbounded_obs == (17,) and ant.unbounded_obs == (0, 1, 38, 39)
    # Where x locates the task's terrain or blocks, it stays an input.
    assert envs.make("hc_slope").unbounded_obs == () and envs.make("hc_pier").unbounded_obs == ()
    state = jax.jit(hc.reset)(jax.random.PRNGKey(0), hc.constant_task())
    step = jax.jit(hc.step)
    for _ in range(60):
        state = step(state, jnp.ones((hc.action_size,)))
    # obs 17 is the torso subtree's com x: it follows qpos[0] (the root's x), which obs leaves out
    np.testing.assert_allclose(float(state.obs[17]) - float(state.data.qpos[0]), 0.0, atol=0.3)


def test_the_reference_meta_model_is_reachable():
    cfg = get_config("hc_disabled", "grbal", "small")
    over = _resolve(REFERENCE, cfg)
    assert over == {"learner.model_inputs": "all", "trainer.epoch_unit": "window", "trainer.batch_size": 2,
                    "learner.psi_param": "free"}
    assert (cfg.learner.psi_param, cfg.trainer.partial_windows, cfg.learner.adapt_min) == ("sigmoid", False, 0)  # the other defaults


@pytest.mark.parametrize("psi_param", ["free", "sigmoid"])
def test_a_step_that_hurts_drives_a_free_psi_negative_and_a_bounded_one_to_zero(psi_param):
    """Past and future of a window disagree (the past's state change is +x, the future's -x): the meta-gradient
    pushes the step size down. A free psi crosses zero (gradient ascent on that tensor: the defect); the sigmoid
    one stays in (0, psi_max)."""
    import optax

    from gralb_jax.algorithms.model_based import update_rules as ur

    O, A, M, K = 2, 1, 8, 8
    learner = ur.make_grbal(O, A, (8,), M, K, 0.05, psi_param=psi_param, psi_max=1.0)
    params = learner.init(jax.random.PRNGKey(0))
    x = jax.random.normal(jax.random.PRNGKey(1), (M + K, O))
    sign = jnp.where(jnp.arange(M + K) < M, 1.0, -1.0)[:, None]
    window = Transitions(x, jnp.zeros((M + K, A)), x + 0.5 * sign * x, jnp.ones((M + K,)))
    norm = fit_normalizer(x, window.act, window.next_obs, window.mask)
    opt = optax.adam(0.05)

    def step(carry, _):
        psi, state = carry
        g = jax.grad(lambda p: learner.train_loss({**params, "psi": p}, norm, window)[0])(psi)
        upd, state = opt.update(g, state)
        return (optax.apply_updates(psi, upd), state), None

    (psi, _), _ = jax.jit(lambda c: jax.lax.scan(step, c, None, length=200))((params["psi"], opt.init(params["psi"])))
    sizes = np.asarray(jax.tree.leaves(learner.step_sizes({**params, "psi": psi})))
    if psi_param == "free":
        assert sizes.min() < 0
    else:
        assert sizes.min() > 0 and sizes.max() < 1.0


def test_small_ant_meta_batch_differs_from_mbs_as_stated():
    """K = 10 does not divide MB's 64 targets: the small ant's GrBAL takes 8 windows (6.4 rounded up to an even
    count), 80 targets per step at 0.8x MB's steps, the same targets per epoch (docs/definitions.md states it)."""
    mb, grbal = get_config("ant_crippled", "mb", "small"), get_config("ant_crippled", "grbal", "small")
    assert (grbal.trainer.batch_size, grbal.learner.K, mb.trainer.batch_size) == (8, 10, 64)
    assert grbal.trainer.batch_size * grbal.learner.K / mb.trainer.batch_size == 1.25
    ds = ds_lib.Dataset.create(40, 150, 2, 1).replace(num_paths=jnp.int32(40))  # 6000 transitions
    steps_mb = int(ds_lib.steps_per_epoch(ds, mb.trainer.batch_size, 1))
    steps_grbal = int(ds_lib.steps_per_epoch(ds, grbal.trainer.batch_size, grbal.learner.K))
    assert (steps_grbal, steps_mb) == (75, 94) and round(steps_grbal / steps_mb, 2) == 0.8
    assert steps_grbal * 80 == pytest.approx(steps_mb * 64, rel=0.01)  # each transition once a target per epoch
