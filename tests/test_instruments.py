"""The diagnosis instruments: meta-training's adaptation and gradient statistics, evaluation's partial-window
errors, plan-return gap and failed episodes, and validation tasks drawn from the training distribution."""

import jax
import jax.numpy as jnp
import numpy as np

from gralb_jax import experiment, test_tasks
from gralb_jax.algorithms.model_based import evaluation as model_evaluation
from gralb_jax.configs import get_config


def test_meta_training_reports_the_adaptation_step(hc):
    exp = experiment.build(get_config("hc_disabled", "grbal", "tiny", **{"trainer.epochs": 3}))
    state = exp.trainer.init(jax.random.PRNGKey(0)[None])
    state, m = jax.jit(exp.trainer.iteration)(state)
    state, m = jax.tree.map(lambda x: x[0], (state, jax.device_get(m)))  # the one seed
    psi = np.asarray(jax.tree.leaves(exp.learner.step_sizes(state.params)))  # the sizes the step uses
    assert psi.min() > 0  # the default sigmoid parameterisation
    assert float(m["psi_min"]) == psi.min() and float(m["psi_max"]) == psi.max()
    assert float(m["psi_min"]) <= float(m["psi_median"]) <= float(m["psi_max"])
    assert 0 <= float(m["window_worse_share"]) <= 1 and float(m["window_ratio_median"]) <= float(m["window_ratio_p99"])
    assert float(m["grad_norm_theta_mean"]) <= float(m["grad_norm_theta_max"]) and float(m["grad_norm_psi_max"]) > 0
    assert 0 <= float(m["clipped_share"]) <= 1 and float(m["inner_grad_norm_max"]) > 0
    # Clipping counted: a bound below every gradient's norm clips every step.
    tight = experiment.build(get_config("hc_disabled", "grbal", "tiny", **{"trainer.epochs": 3, "trainer.max_grad_norm": 1e-6}))
    _, m2 = jax.jit(tight.trainer.iteration)(tight.trainer.init(jax.random.PRNGKey(0)[None]))
    assert m2["clipped_share"].tolist() == [1.0]


def test_evaluation_reports_partial_windows_plan_gap_and_failures(hc, ant):
    exp = experiment.build(get_config("hc_disabled", "grbal", "tiny"))
    state = exp.trainer.init(jax.random.PRNGKey(0)[None])
    cfg = exp.cfg
    res = experiment.evaluate(exp, state, ["a"], 2, jax.random.PRNGKey(1)[None], 24)[0]["a"]
    for key in ("err_pre_partial", "err_post_partial", "plan_return_predicted", "plan_return_obtained",
                "failed_episodes", "diverged_episodes"):
        assert key in res and np.isfinite(res[key]), key
    # The obtained return over the planner's horizon, by hand.
    pred = np.array([[1.0, 2.0, np.nan, 4.0]])
    reward = np.array([[1.0, 2.0, 3.0, 4.0]])
    p, o = model_evaluation._plan_returns(pred, reward, 2)  # t = 0, 1, 2; t = 2's prediction is NaN
    np.testing.assert_array_equal(p, [1.0, 2.0])
    np.testing.assert_array_equal(o, [3.0, 5.0])
    assert cfg.learner.M + cfg.learner.K < 24
    # A flipped cheetah and an upside-down ant are failures; upright ones are not.
    obs = np.zeros((2, hc.observation_size), np.float32)
    obs[1, 1] = 2.0
    np.testing.assert_array_equal(np.asarray(hc.failed(jnp.asarray(obs))), [False, True])
    upright = ant.reset(jax.random.PRNGKey(0), ant.constant_task()).obs
    flipped = upright.at[29:38].set(jnp.diag(jnp.array([1.0, -1.0, -1.0])).reshape(-1))  # rolled by pi
    np.testing.assert_array_equal(np.asarray(ant.failed(jnp.stack([upright, flipped]))), [False, True])


def test_validation_tasks_come_from_the_training_distribution(hc):
    table = test_tasks.validation_tasks(hc, 4)
    assert list(table) == ["v0", "v1", "v2", "v3"]
    masks = np.stack([np.asarray(t.params.action_mask[0]) for _, t in table.values()])
    disabled = [int(np.flatnonzero(m == 0)[0]) for m in masks]
    assert all(j in (1, 2, 3, 4, 5) for j in disabled)  # training joints, never joint 0 (task b)
    again = test_tasks.validation_tasks(hc, 4)  # the same draws for every run
    np.testing.assert_array_equal(masks, np.stack([np.asarray(t.params.action_mask[0]) for _, t in again.values()]))
