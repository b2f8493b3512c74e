"""Shift families (`envs.shifts`): parity with MuJoCo's C engine at each level's extreme, the level as data
(one program for every level), named tasks with their levels; the paper's free per-parameter psi and how it
moves; the planner's open-loop error against a loop written by hand."""

import functools

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from test_envs import _c_engine_rollout, float64, vmapped_episodes  # the C reference of the env tests

from experiments import model_check, reproduce
from experiments.cells import Cell
from gralb_jax import envs
from gralb_jax.algorithms.model_based import update_rules as ur
from gralb_jax.algorithms.model_based.meta_train import make_optimizer
from gralb_jax.configs import get_config
from gralb_jax.errors import GralbError
from gralb_jax.models.normalizer import fit_normalizer
from gralb_jax.transitions import Transitions

STEPS = 100
# |MJX - C| over 100 float64 steps (qpos, qvel) at the extremes below, vmapped, with the action map in float64 on
# both sides: the engines agree to rounding (measured: hc_mass_damping 4e-11 / 4e-9 at m 1.6, d 0.4; ant_mass
# 9e-14 / 7e-13; hc_unseen_joint 1e-12 / 6e-11).
TOL64 = {"hc_mass_damping": (1e-9, 1e-7), "ant_mass": (1e-12, 1e-11), "hc_unseen_joint": (1e-9, 1e-7)}
# Each level's extremes: the corners of its sets.
EXTREMES = {
    "hc_mass_damping": lambda e: [e.scaled(m, d) for m, d in ((0.75, 1.25), (1.25, 0.75), (0.4, 1.6), (1.6, 0.4),
                                                               (0.2, 1.8), (1.8, 0.2))],
    "ant_mass": lambda e: [envs.shifts.LegMassParams(scale=jnp.float32(s)) for s in (0.85, 0.4, 0.2)],
    "hc_unseen_joint": lambda e: [e.disabled_joints(j) for j in ((3,), (5,), (4, 5))],
}
CLASSES = {"hc_mass_damping": envs.HalfCheetahMassDampingEnv, "ant_mass": envs.AntMassEnv,
           "hc_unseen_joint": envs.HalfCheetahUnseenJointEnv}


def _actions(nu):
    t = np.arange(STEPS)[:, None]
    return (0.8 * np.sin(0.1 * t + np.arange(nu)[None])).astype(np.float32)


@pytest.mark.parametrize("name", sorted(CLASSES))
def test_shift_extremes_match_c_engine_float64(name):
    """Every level's extreme tasks in one vmapped float64 program, each against C's mj_step with the task's
    model fields written in: the scaled masses and dampings are the physics both engines run."""
    with float64():
        env = CLASSES[name]()
        plist = EXTREMES[name](env)
        tasks = jax.tree.map(lambda *x: jnp.stack(x), *[env.constant_task(p) for p in plist])
        acts = jnp.asarray(_actions(env.action_size))

        def body(s, a):
            s = env.step(s, a)
            return s, jnp.concatenate([s.data.qpos, s.data.qvel])

        n = len(plist)
        s0, traj = vmapped_episodes(env.reset, body)((jnp.stack([jax.random.PRNGKey(3)] * n), tasks),
                                                    jnp.stack([acts] * n))
        q0, v0, traj = (np.asarray(x) for x in (s0.data.qpos, s0.data.qvel, traj))
        assert traj.dtype == np.float64
        nq = env.mj_model.nq
        finals = []
        for i, p in enumerate(plist):
            # in the float64 context: the task's model fields written into C as MJX computes them
            ref = _c_engine_rollout(env, p, q0[i], v0[i], np.asarray(acts))
            assert np.abs(ref[-1] - ref[0]).max() > 0.1  # not at rest
            err = np.abs(traj[i] - ref)
            assert err[:, :nq].max() < TOL64[name][0] and err[:, nq:].max() < TOL64[name][1], (
                p, err[:, :nq].max(), err[:, nq:].max())
            finals.append(ref[-1])
    # The shifts change the physics: no two extremes end in the same state.
    assert min(np.abs(a - b).max() for i, a in enumerate(finals) for b in finals[i + 1:]) > 1e-3


@functools.lru_cache(maxsize=None)
def _sampler(name):
    traces = []
    env = envs.make(name)

    def f(keys, level):
        traces.append(1)
        return jax.vmap(env.sample_task, in_axes=(0, None))(keys, level)

    return env, jax.jit(f), traces


SETS = {"hc_mass_damping": envs.shifts.HC_SCALES, "ant_mass": envs.shifts.ANT_SCALES}


@pytest.mark.parametrize("name", sorted(CLASSES))
def test_levels_are_data_one_program_draws_every_value_of_each_level(name):
    env, f, traces = _sampler(name)
    keys = jax.random.split(jax.random.PRNGKey(0), 400)
    for level in range(3):
        t = f(keys, jnp.int32(level))
        if name == "hc_unseen_joint":
            got = {tuple(np.flatnonzero(m == 0)) for m in np.asarray(t.params.action_mask[:, 0])}
            assert got == set(envs.shifts.JOINT_SETS[level])
        else:
            leaves = ([t.params.mass_scale, t.params.damping_scale] if name == "hc_mass_damping" else [t.params.scale])
            for x in leaves:
                np.testing.assert_allclose(sorted(set(np.round(np.asarray(x[:, 0]), 4))), SETS[name][level], rtol=1e-6)
    assert len(traces) == 1  # the level is data: one trace serves all three
    # The training distribution is level 0.
    train = jax.vmap(env.sample_train_task)(keys[:50])
    lvl0 = f(keys[:50], jnp.int32(0))
    jax.tree.map(np.testing.assert_array_equal, train.params, lvl0.params)


def test_named_tasks_carry_their_levels():
    md, uj, ant = (envs.make(n) for n in ("hc_mass_damping", "hc_unseen_joint", "ant_mass"))
    assert sorted(md.test_tasks(150)) == [f"{lvl}{c}" for lvl in range(3) for c in "abcd"]
    assert sorted(uj.test_tasks(150)) == ["0a", "0b", "0c", "0d", "1a", "1b", "2a"]
    assert [ant.task_level(k) for k in sorted(ant.test_tasks(150))] == [0, 0, 0, 0, 1, 1, 1, 2, 2]
    p = md.test_tasks(150)["2b"][1].params
    assert float(p.mass_scale[0]) == pytest.approx(0.3) and float(p.damping_scale[0]) == pytest.approx(1.8)
    mask = np.asarray(uj.test_tasks(150)["2a"][1].params.action_mask[0])
    assert list(np.flatnonzero(mask == 0)) == [4, 5]
    # Each level's hc tasks cover the four quadrants (light or heavy, weak or strong damping).
    for lvl in range(3):
        ps = [md.test_tasks(150)[f"{lvl}{c}"][1].params for c in "abcd"]
        assert {(float(q.mass_scale[0]) > 1, float(q.damping_scale[0]) > 1) for q in ps} == {
            (False, False), (False, True), (True, False), (True, True)}
    assert md.task_level("v3") == 0
    with pytest.raises(GralbError, match="no test task named '3a'"):
        md.task_level("3a")
    with pytest.raises(GralbError, match="shift level must be 0, 1 or 2"):
        md.sample_task(jax.random.PRNGKey(0), 3)
    # The ant's legs 0-1 get s, legs 2-3 1/s, the torso its own mass.
    m = ant._apply_task(ant.model, envs.shifts.LegMassParams(scale=jnp.float32(0.5))).body_mass
    ratio = np.asarray(m) / np.maximum(ant.mj_model.body_mass, 1e-12)
    legs = {int(ant.mj_model.jnt_bodyid[ant.mj_model.actuator_trnid[a, 0]]): a // 2 for a in range(8)}
    for body, leg in legs.items():
        assert ratio[body] == pytest.approx(0.5 if leg < 2 else 2.0)
    assert ratio[1] == pytest.approx(1.0)  # the torso
    # A results file records each task's level; other envs have none.
    assert reproduce.task_levels(uj) == {"task_levels": {"0a": 0, "0b": 0, "0c": 0, "0d": 0, "1a": 1, "1b": 1, "2a": 2}}
    assert reproduce.task_levels(envs.make("hc_disabled")) == {}


def test_cells_option_names_cells_in_order():
    cells = reproduce.parse_cells("hc_mass_damping__rebal, hc_unseen_joint__grbal_paper,hc_disabled__mb_oracle_a")
    assert cells == [Cell("hc_mass_damping", "rebal"), Cell("hc_unseen_joint", "grbal_paper"),
                     Cell("hc_disabled", "oracle", "a")]
    for bad, msg in (("hc_mass_damping", "is not <env>__<cell>"), ("nope__mb", "is not <env>__<cell>"),
                     ("hc_disabled__mbde", "written by hc_disabled__mb"), (",", "no cell"),
                     ("hc_disabled__bogus", "unknown cell kind")):
        with pytest.raises(GralbError, match=msg):
            reproduce.parse_cells(bad)
    paper = Cell("hc_mass_damping", "grbal_paper").config("tiny", 1, 0)
    ours = Cell("hc_mass_damping", "grbal").config("tiny", 1, 0)
    assert (paper.algo, paper.learner.psi_param, paper.learner.psi_shape) == ("grbal", "free", "parameter")
    assert (ours.learner.psi_param, ours.learner.psi_shape) == ("sigmoid", "tensor")
    assert paper.replace(**{"learner.psi_param": "sigmoid", "learner.psi_shape": "tensor"}) == ours


# ---- the paper's psi ----------------------------------------------------------------------------------
O, A = 3, 2


def _window(key, n):
    k1, k2, k3 = jax.random.split(key, 3)
    obs = jax.random.normal(k1, (n, O))
    act = jax.random.uniform(k2, (n, A), minval=-1, maxval=1)
    nxt = obs + 0.1 * jax.random.normal(k3, (n, O)) + 0.05 * jnp.sum(act, -1, keepdims=True)
    return Transitions(obs, act, nxt, jnp.ones((n,)))


def test_paper_psi_is_one_free_step_size_per_parameter_moved_by_algorithm_1_line_14():
    """psi_param=free, psi_shape=parameter: psi has every weight's shape and starts at inner_lr; the inner step
    is theta - psi * grad elementwise (closed form on a linear model); one meta step moves psi by Adam's step
    on d(meta-loss)/d(psi), which finite differences confirm, by about psi_lr per step: 10% of a step size of
    0.01, where the sigmoid's step size moves by about 0.1% of itself."""
    with jax.enable_x64(True):
        learner = ur.make_grbal(O, A, hidden_sizes=(), M=4, K=3, inner_lr=0.01, psi_param="free", psi_shape="parameter")
        params = jax.tree.map(lambda x: x.astype(jnp.float64), learner.init(jax.random.PRNGKey(0)))
        assert jax.tree.map(jnp.shape, params["psi"]) == jax.tree.map(jnp.shape, params["theta"])
        assert all(np.allclose(np.asarray(p), 0.01, rtol=1e-6) for p in jax.tree.leaves(params["psi"]))
        rng = np.random.default_rng(1)
        params["psi"] = jax.tree.map(lambda p: jnp.asarray(rng.uniform(0.005, 0.05, p.shape)), params["psi"])
        win = jax.tree.map(lambda x: x.astype(jnp.float64), _window(jax.random.PRNGKey(1), 7))
        norm = jax.tree.map(lambda x: x.astype(jnp.float64), fit_normalizer(win.obs, win.act, win.next_obs, win.mask))
        # Inner step, elementwise: linear model y = x W + b, MSE over the window's first M = 4.
        past = win[:4]
        adapted = learner.adapt(params, norm, past)
        x, y = np.asarray(norm.inputs(past.obs, past.act)), np.asarray(norm.delta(past.obs, past.next_obs))
        W, b = (np.asarray(params["theta"]["Dense_0"][k]) for k in ("kernel", "bias"))
        c = 2.0 * (x @ W + b - y) / (4 * O)
        psi = params["psi"]["Dense_0"]
        np.testing.assert_allclose(adapted.theta["Dense_0"]["kernel"], W - np.asarray(psi["kernel"]) * (x.T @ c),
                                   rtol=1e-10)
        np.testing.assert_allclose(adapted.theta["Dense_0"]["bias"], b - np.asarray(psi["bias"]) * c.sum(0), rtol=1e-10)

        def f(p):
            return learner.train_loss(p, norm, win)[0]

        g = jax.grad(f)(params)["psi"]
        flat, unravel = jax.flatten_util.ravel_pytree(params["psi"])
        g_flat = np.asarray(jax.flatten_util.ravel_pytree(g)[0])
        for i in range(0, flat.size, 2):
            e = jnp.zeros_like(flat).at[i].set(1e-6)
            fd = (f({**params, "psi": unravel(flat + e)}) - f({**params, "psi": unravel(flat - e)})) / 2e-6
            np.testing.assert_allclose(g_flat[i], float(fd), rtol=1e-5, atol=1e-10)
        # One step of the meta-optimiser (Adam, psi_lr): psi - psi_lr * g / (|g| + eps), each parameter its own.
        psi_lr = 1e-3
        opt = make_optimizer(params, 1e-3, psi_lr, max_grad_norm=1e9)
        grads = jax.grad(f)(params)
        updates, _ = opt.update(grads, opt.init(params), params)
        new = optax.apply_updates(params, updates)["psi"]
        want = jax.tree.map(lambda p, gg: p - psi_lr * gg / (jnp.abs(gg) + 1e-8), params["psi"], grads["psi"])
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12), new, want)
        moved = np.abs(np.asarray(jax.flatten_util.ravel_pytree(new)[0]) - np.asarray(flat))
        assert np.all(moved > 0.99 * psi_lr) and len(np.unique(np.sign(g_flat))) == 2  # each by its own sign
    # The bounded parameterisation from the same start: the step size moves by psi_lr * sigmoid'(raw).
    sig = ur.make_grbal(O, A, hidden_sizes=(), M=4, K=3, inner_lr=0.01, psi_param="sigmoid")
    raw = float(jax.tree.leaves(sig.init(jax.random.PRNGKey(0))["psi"])[0])
    step = lambda r: float(jax.nn.sigmoid(r))  # noqa: E731
    assert abs(step(raw + psi_lr) - step(raw)) / step(raw) == pytest.approx(psi_lr * (1 - 0.01), rel=1e-2)
    assert psi_lr / 0.01 == pytest.approx(0.1)  # the free psi: 10% of its start per step


# ---- the planner's open-loop error ------------------------------------------------------------------------
@pytest.mark.parametrize("algo", ["grbal", "rebal", "mb"])
def test_open_loop_error_matches_a_loop_written_by_hand(algo):
    """make_open_loop_scorer over every start step at once against plain Python: for each t, adapt on the M
    transitions before t, feed each prediction back for H steps under the episode's actions, and average the
    scaled squared state errors."""
    cfg = get_config("hc_disabled", algo, "tiny", **{"learner.M": 3, "learner.K": 2, "learner.hidden_sizes": "8"})
    learner = ur.make_learner(cfg.learner, O, A)
    params = learner.init(jax.random.PRNGKey(2))
    N, T, M, H = 2, 9, 3, 3
    k1, k2 = jax.random.split(jax.random.PRNGKey(4))
    act = np.asarray(jax.random.uniform(k1, (N, T, A), minval=-1, maxval=1), np.float32)
    obs = np.zeros((N, T + 1, O), np.float32)
    obs[:, 0] = np.asarray(jax.random.normal(k2, (N, O)))
    for t in range(T):  # some smooth dynamics
        obs[:, t + 1] = 0.9 * obs[:, t] + 0.2 * np.tanh(act[:, t, :1] + obs[:, t, ::-1][:, :O])
    data = {"obs": obs[:, :-1], "act": act, "next_obs": obs[:, 1:]}
    norm = fit_normalizer(jnp.asarray(data["obs"].reshape(-1, O)), jnp.asarray(act.reshape(-1, A)),
                          jnp.asarray(data["next_obs"].reshape(-1, O)), jnp.ones((N * T,)))
    scale = np.asarray([0.5, 1.0, np.inf], np.float32)  # the third entry is left out
    got = np.asarray(model_check.make_open_loop_scorer(learner, scale)(
        params, norm, *model_check.open_loop_windows(data, M, H)))
    assert got.shape == (N, T)
    inv = np.array([2.0, 1.0, 0.0])
    for n in range(N):
        for t in range(T - H + 1):
            lo = max(0, t - M)
            k = t - lo
            past = Transitions(jnp.asarray(np.concatenate([np.zeros((M - k, O)), data["obs"][n, lo:t]]), jnp.float32),
                               jnp.asarray(np.concatenate([np.zeros((M - k, A)), act[n, lo:t]]), jnp.float32),
                               jnp.asarray(np.concatenate([np.zeros((M - k, O)), data["next_obs"][n, lo:t]]), jnp.float32),
                               jnp.asarray([0.0] * (M - k) + [1.0] * k))
            model = ur.adapt_or_keep(learner, params, norm, past)
            o, carry, errs = jnp.asarray(data["obs"][n, t]), model.carry, []
            for h in range(H):
                o, carry = learner.predict(model.theta, norm, carry, o, jnp.asarray(act[n, t + h]))
                errs.append(float(np.sum(np.square((np.asarray(o) - data["next_obs"][n, t + h]) * inv)) / 2))
            np.testing.assert_allclose(got[n, t], np.mean(errs), rtol=2e-4, atol=1e-7)
    steps = model_check.open_loop_steps(T, M, 2, H)
    assert list(np.flatnonzero(steps)) == [5, 6]  # t >= M + K and t + H <= T


def test_own_episode_groups_average_within_seed_and_skip_diverged():
    """own_groups: per task and seed, the mean return and the geometric mean errors over scored steps; a
    diverged episode leaves the errors but not the return."""
    S, N, T, M, K, H = 2, 4, 10, 2, 2, 3
    rng = np.random.default_rng(0)
    episodes = {"tasks": np.asarray(["0a", "0a", "1a", "1a"]), "reward": rng.normal(size=(S, N, T)),
                "diverged": np.zeros((S, N, T), bool)}
    episodes["diverged"][1, 1, 4] = True
    errors = {"kstep": np.exp(rng.normal(size=(S, N, T))), "open_loop": np.exp(rng.normal(size=(S, N, T)))}
    out = model_check.own_groups(episodes, errors, T, M, K, H)
    np.testing.assert_allclose(out["1a"]["return"], episodes["reward"][:, 2:].sum(-1).mean(1))
    k = np.arange(1, T + 1) >= M + K
    o = model_check.open_loop_steps(T, M, K, H)
    np.testing.assert_allclose(out["0a"]["kstep"][1], np.exp(np.log(errors["kstep"][1, 0, k]).mean()))
    np.testing.assert_allclose(out["0a"]["open_loop"][0], np.exp(np.log(errors["open_loop"][0, :2][:, o]).mean()))


@pytest.mark.parametrize("name", sorted(CLASSES))
def test_every_test_task_and_a_training_draw_step_in_float32(name):
    env = envs.make(name)
    tasks = [t for _, t in env.test_tasks(60).values()] + [env.sample_train_task(jax.random.PRNGKey(1))]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *tasks)
    acts = jnp.asarray(_actions(env.action_size)[:60])

    def body(s, a):
        s = env.step(s, a)
        return s, s.obs

    keys = jax.random.split(jax.random.PRNGKey(0), len(tasks))
    obs = np.asarray(vmapped_episodes(env.reset, body)((keys, batch), jnp.stack([acts] * len(tasks)))[1])
    assert obs.dtype == np.float32 and np.isfinite(obs).all()
    assert np.abs(obs[:-1, -1] - obs[1:, -1]).max() > 1e-3  # the tasks differ


def test_an_overflowed_prediction_counts_at_the_ceiling():
    err = np.ones((2, 1, 4))
    err[1, 0, 2] = np.inf
    g = model_check.geo(err, np.ones((1, 4)))
    assert g[0] == 1.0 and g[1] == pytest.approx(model_check.ERROR_CEILING ** 0.25)
