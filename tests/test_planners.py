"""Planners: scan rollouts against a Python loop, MPPI against the optimum of a linear-quadratic
problem, random shooting against brute force over its own candidates."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gralb_jax import planners
from gralb_jax.errors import GralbError

A_MAT = jnp.array([[1.0, 0.1], [0.0, 1.0]])
B_MAT = jnp.array([[0.0], [0.5]])
Q, R = jnp.diag(jnp.array([1.0, 0.1])), 0.5
X0 = jnp.array([1.0, -0.5])
H = 6


def lq_step(carry, x, u):
    return A_MAT @ x + B_MAT @ u, carry


def lq_reward(x, u, x_next):
    return -(x_next @ Q @ x_next) - R * jnp.sum(u**2)


def lq_optimum(x0, horizon):
    """Closed-form open-loop optimum: stack x_{t+1} = Phi_t x0 + sum_s Gamma_ts u_s, solve the QP."""
    A, B = np.asarray(A_MAT), np.asarray(B_MAT)
    n, m = B.shape
    Phi = np.zeros((horizon * n, n))
    G = np.zeros((horizon * n, horizon * m))
    for t in range(horizon):
        Phi[t * n:(t + 1) * n] = np.linalg.matrix_power(A, t + 1)
        for s in range(t + 1):
            G[t * n:(t + 1) * n, s * m:(s + 1) * m] = np.linalg.matrix_power(A, t - s) @ B
    Qb = np.kron(np.eye(horizon), np.asarray(Q))
    Rb = R * np.eye(horizon * m)
    u = -np.linalg.solve(G.T @ Qb @ G + Rb, G.T @ Qb @ Phi @ np.asarray(x0))
    return u.reshape(horizon, m)


@pytest.mark.parametrize("unroll", [1, 4, H])
def test_rollout_returns_equals_python_loop(unroll):
    acts = jax.random.uniform(jax.random.PRNGKey(0), (5, H, 1), minval=-1, maxval=1)
    got = planners.rollout_returns(lq_step, lq_reward, X0, (), acts, unroll=unroll)
    for i in range(5):
        x, total = X0, 0.0
        for t in range(H):
            xn, _ = lq_step((), x, acts[i, t])
            total += float(lq_reward(x, acts[i, t], xn))
            x = xn
        np.testing.assert_allclose(got[i], total, rtol=1e-5)


@pytest.mark.parametrize("scale,temperature", [("absolute", 0.01), ("std", 0.1)])
def test_mppi_approaches_lq_optimum(scale, temperature):
    u_star = lq_optimum(X0, H)
    assert np.abs(u_star).max() < 1.0  # inside the action bounds, so the optimum is feasible
    best = float(planners.rollout_returns(lq_step, lq_reward, X0, (), jnp.asarray(u_star)[None])[0])
    zero = float(planners.rollout_returns(lq_step, lq_reward, X0, (), jnp.zeros((1, H, 1)))[0])
    cfg = planners.PlannerConfig(kind="mppi", num_samples=2000, horizon=H, temperature=temperature,
                                 temperature_scale=scale, noise_std=0.3, num_iterations=8)
    mean = planners.init_plan(cfg, 1)
    action, next_mean, _ = jax.jit(lambda k, m: planners.plan(k, cfg, lq_step, lq_reward, X0, (), m))(jax.random.PRNGKey(1), mean)
    # next_mean is the plan shifted by one; rebuild the full plan to score it.
    plan = jnp.concatenate([action[None], next_mean[:-1]], axis=0)
    got = float(planners.rollout_returns(lq_step, lq_reward, X0, (), plan[None])[0])
    assert (best - got) < 0.02 * (best - zero), (best, got, zero)
    np.testing.assert_allclose(np.asarray(action), u_star[0], atol=0.05)


def test_mppi_std_temperature_weights_and_scale_freedom():
    """'std' scale: weights softmax((R - max R) / (temperature * std R)), computed here by hand from
    the same candidates; so scaling every reward by 100 leaves the plan unchanged, while the
    'absolute' scale changes it."""
    key, mean = jax.random.PRNGKey(7), jnp.zeros((H, 1))
    scaled = lambda x, u, xn: 100.0 * lq_reward(x, u, xn)

    def run(scale, reward):
        cfg = planners.PlannerConfig(kind="mppi", num_samples=256, horizon=H, temperature=0.5, temperature_scale=scale)
        return np.asarray(planners.plan(key, cfg, lq_step, reward, X0, (), mean)[0])

    eps = 0.5 * jax.random.normal(jax.random.split(key, 1)[0], (256, H, 1))
    acts = jnp.clip(eps.at[0].set(0.0), -1.0, 1.0)
    ret = np.asarray(planners.rollout_returns(lq_step, lq_reward, X0, (), acts), np.float64)
    w = np.exp((ret - ret.max()) / (0.5 * ret.std()))
    want = (w / w.sum()) @ np.asarray(acts[:, 0, 0], np.float64)
    np.testing.assert_allclose(run("std", lq_reward), [want], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(run("std", scaled), run("std", lq_reward), rtol=1e-4, atol=1e-6)
    assert np.abs(run("absolute", scaled) - run("absolute", lq_reward)).max() > 1e-3


def test_planner_config_rejects_bad_temperature():
    with pytest.raises(GralbError, match="unknown temperature_scale 'relative'"):
        planners.PlannerConfig(temperature_scale="relative")
    with pytest.raises(GralbError, match="temperature=0.0: must be > 0"):
        planners.PlannerConfig(temperature=0.0)


def test_mppi_warm_start_shifts():
    cfg = planners.PlannerConfig(kind="mppi", num_samples=64, horizon=H, temperature=1.0, noise_std=0.0)
    mean = jnp.arange(H, dtype=jnp.float32)[:, None] / 10
    action, nxt, _ = planners.plan(jax.random.PRNGKey(0), cfg, lq_step, lq_reward, X0, (), mean)
    np.testing.assert_allclose(action, mean[0], atol=1e-6)  # zero noise: every sample is the mean
    np.testing.assert_allclose(nxt[:-1], mean[1:], atol=1e-6)
    np.testing.assert_allclose(nxt[-1], 0.0)


def test_random_shooting_picks_best_candidate():
    cfg = planners.PlannerConfig(kind="rs", num_samples=300, horizon=H)
    key = jax.random.PRNGKey(4)
    action, _, best = planners.plan(key, cfg, lq_step, lq_reward, X0, (), planners.init_plan(cfg, 1))
    cands = jax.random.uniform(key, (300, H, 1), minval=-1.0, maxval=1.0)
    rets = np.asarray(planners.rollout_returns(lq_step, lq_reward, X0, (), cands))
    assert float(best) == rets.max()
    np.testing.assert_allclose(action, cands[rets.argmax(), 0])


def _nan_when_pushing(carry, x, u):
    """LQ dynamics that diverge (NaN) for any first action above 0.2: a model broken on part of the space."""
    nxt, carry = lq_step(carry, x, u)
    return jnp.where(u[0] > 0.2, jnp.nan, nxt), carry


def test_non_finite_candidates_never_win():
    key = jax.random.PRNGKey(5)
    cfg = planners.PlannerConfig(kind="rs", num_samples=300, horizon=H)
    action, _, best = planners.plan(key, cfg, _nan_when_pushing, lq_reward, X0, (), planners.init_plan(cfg, 1))
    cands = np.asarray(jax.random.uniform(key, (300, H, 1), minval=-1.0, maxval=1.0))
    rets = np.asarray(planners.rollout_returns(_nan_when_pushing, lq_reward, X0, (), jnp.asarray(cands)))
    assert np.isnan(rets).any() and np.isfinite(rets).any()
    i = np.nanargmax(rets)  # brute force over the finite candidates
    assert float(best) == rets[i]
    np.testing.assert_allclose(action, cands[i, 0])
    mcfg = planners.PlannerConfig(kind="mppi", num_samples=300, horizon=H, noise_std=0.5)
    action, mean, _ = planners.plan(key, mcfg, _nan_when_pushing, lq_reward, X0, (), planners.init_plan(mcfg, 1))
    assert np.all(np.isfinite(mean)) and float(action[0]) <= 0.2 + 1e-6


def test_no_finite_candidate_keeps_the_plan():
    def broken(carry, x, u):
        return jnp.full_like(x, jnp.nan), carry

    warm = 0.3 * jnp.ones((H, 1))
    mcfg = planners.PlannerConfig(kind="mppi", num_samples=50, horizon=H)
    action, nxt, _ = planners.plan(jax.random.PRNGKey(6), mcfg, broken, lq_reward, X0, (), warm)
    np.testing.assert_allclose(action, warm[0])
    np.testing.assert_allclose(nxt[:-1], warm[1:])
    rcfg = planners.PlannerConfig(kind="rs", num_samples=50, horizon=H)
    action, _, _ = planners.plan(jax.random.PRNGKey(6), rcfg, broken, lq_reward, X0, (), warm)
    np.testing.assert_array_equal(action, np.zeros(1))


def _huge_reward(x, u, x_next):
    """Rewards of a model after a diverged adaptation step: returns near -1e36 (a real run saw -6e37),
    whose squares overflow float32."""
    return 1e35 * lq_reward(x, u, x_next)


@pytest.mark.parametrize("scale", ["std", "absolute"])
def test_mppi_with_returns_near_the_float32_limit_gives_a_finite_plan(scale):
    """Some candidates diverge (NaN), the rest have returns whose std overflows float32: the plan must
    stay finite (a NaN action once poisoned a whole training run) and, under the 'std' scale, equal
    the weighting formula evaluated in float64 over the finite candidates."""
    cfg = planners.PlannerConfig(kind="mppi", num_samples=200, horizon=H, temperature_scale=scale)
    key = jax.random.PRNGKey(8)
    eps = 0.5 * jax.random.normal(jax.random.split(key, 1)[0], (200, H, 1))
    acts = jnp.clip(eps.at[0].set(0.0), -1.0, 1.0)
    ret = np.asarray(planners.rollout_returns(_nan_when_pushing, _huge_reward, X0, (), acts))
    ok = np.isfinite(ret)
    assert ok.any() and not ok.all() and np.abs(ret[ok]).max() > 1e35
    with np.errstate(over="ignore"):
        assert not np.isfinite(np.square(ret[ok]).sum())
    action, mean, _ = planners.plan(key, cfg, _nan_when_pushing, _huge_reward, X0, (), planners.init_plan(cfg, 1))
    assert np.all(np.isfinite(np.asarray(mean))) and float(action[0]) <= 0.2 + 1e-6
    if scale == "std":
        r = ret[ok].astype(np.float64)
        w = np.exp((r - r.max()) / (0.1 * r.std()))
        want = (w / w.sum()) @ np.asarray(acts[:, 0, 0], np.float64)[ok]
        np.testing.assert_allclose(action, [want], rtol=1e-3, atol=1e-5)


def test_default_mppi_with_the_true_physics_runs_forward():
    """The shipped MPPI settings plan: with the env's own physics as the model the half-cheetah
    moves forward (measured 36.6 over 60 steps; a fixed lambda of 1.0 gives 1.6, standing)."""
    from benchmarks.oracle_planner import oracle_return
    from gralb_jax.configs import get_config

    d = get_config("hc_disabled", "grbal", "small").planner
    ret = oracle_return("hc_disabled", "mppi", d.temperature_scale, d.temperature, samples=64, horizon=8,
                        steps=60, noise_std=d.noise_std)
    assert ret > 15.0, ret


def _random_mlp_and_normalizer(hidden, dtype=None, O=5, A=3):
    from gralb_jax.algorithms.model_based.update_rules import make_grbal
    from gralb_jax.models.normalizer import Normalizer

    learner = make_grbal(O, A, hidden, 4, 4, 0.01, dtype=dtype)
    theta = learner.init(jax.random.PRNGKey(0))["theta"]
    k = jax.random.split(jax.random.PRNGKey(1), 6)
    u = lambda i, n: 0.5 + jax.random.uniform(k[i], (n,))
    norm = Normalizer(jax.random.normal(k[0], (O,)), u(1, O), 0.1 * jax.random.normal(k[2], (A,)), u(3, A),
                      0.1 * jax.random.normal(k[4], (O,)), u(5, O))
    return learner, theta, norm


def _reward(obs, act, nxt):
    return nxt[..., 0] - obs[..., 1] - 0.1 * jnp.sum(act**2, axis=-1)


@pytest.mark.parametrize("dtype,hidden,rtol", [(None, (48, 32), 1e-5), (jnp.bfloat16, (32, 32, 32), 3e-2)])
def test_fused_rollout_matches_scan_rollout(dtype, hidden, rtol):
    """The Pallas kernel (interpreted on the CPU) against the scan rollout of the same model: hidden
    sizes that need padding, a sample count that is not a multiple of the block, a batch of envs
    under vmap, and a normaliser that is not the identity."""
    from gralb_jax.models.fused_rollout import make_mlp_rollout

    learner, theta, norm = _random_mlp_and_normalizer(hidden, dtype)
    obs0 = jax.random.normal(jax.random.PRNGKey(2), (2, 5))
    acts = jax.random.uniform(jax.random.PRNGKey(3), (2, 37, 4, 3), minval=-1, maxval=1)
    step = lambda c, x, a: learner.predict(theta, norm, c, x, a)
    want = jax.vmap(lambda o, a: planners.rollout_returns(step, _reward, o, (), a))(obs0, acts)
    fused = make_mlp_rollout(theta, norm, _reward, dtype, block_rows=16, chunk=16)
    got = jax.jit(jax.vmap(lambda o, a: fused(o, (), a)))(obs0, acts)
    chex.assert_shape(got, (2, 37))
    np.testing.assert_allclose(got, want, rtol=rtol, atol=rtol * float(jnp.std(want)))
    # The MPPI step with the fused rollout plans as with the scan one (same candidates, same weights).
    cfg = planners.PlannerConfig(num_samples=37, horizon=4)
    mean = jnp.zeros((4, 3))
    a_scan = planners.plan(jax.random.PRNGKey(4), cfg, step, _reward, obs0[0], (), mean)[0]
    a_fused = planners.plan(jax.random.PRNGKey(4), cfg, step, _reward, obs0[0], (), mean, rollout_fn=fused)[0]
    np.testing.assert_allclose(a_fused, a_scan, atol=0.05 if dtype else 1e-4)


@pytest.mark.parametrize("num_stages", [1, 2])
def test_fused_rollout_lowers_to_triton_for_the_gpu(num_stages):
    """Cross-lowering for CUDA on this CPU: the kernel passes Pallas' Triton lowering (its ops, shapes
    and block specs), one Triton call per control step, batched over envs in its grid."""
    from jax import export

    from gralb_jax.models.fused_rollout import make_mlp_rollout

    learner, theta, norm = _random_mlp_and_normalizer((64, 64), jnp.bfloat16)

    def rollout(th, o, a):  # each env its own (adapted) weights, as in Algorithm 2
        return make_mlp_rollout(th, norm, _reward, jnp.bfloat16, block_rows=32, chunk=32, num_stages=num_stages,
                                interpret=False)(o, (), a)

    fn = jax.jit(jax.vmap(rollout))
    thetas = jax.tree.map(lambda x: jax.ShapeDtypeStruct((3, *x.shape), x.dtype), theta)
    args = (thetas, jax.ShapeDtypeStruct((3, 5), jnp.float32), jax.ShapeDtypeStruct((3, 100, 4, 3), jnp.float32))
    target = "__gpu$xla.gpu.triton"
    text = export.export(fn, platforms=["cuda"], disabled_checks=[export.DisabledSafetyCheck.custom_call(target)])(
        *args).mlir_module()
    calls = [ln for ln in text.splitlines() if target in ln]
    assert len(calls) == 1
    assert "grid_x = 4 : i32, grid_y = 3 : i32" in calls[0]  # ceil(100 / 32) blocks x 3 envs


def test_fused_rollout_rejects_a_mismatched_model():
    from gralb_jax.models.fused_rollout import make_mlp_rollout

    _, theta, norm = _random_mlp_and_normalizer((32,))
    fused = make_mlp_rollout(theta, norm, _reward)
    with pytest.raises(GralbError, match="do not fit"):
        fused(jnp.zeros((6,)), (), jnp.zeros((8, 4, 3)))
    with pytest.raises(GralbError, match="MLPDynamics"):
        make_mlp_rollout({"rnn": {}}, norm, _reward)(jnp.zeros((5,)), (), jnp.zeros((8, 4, 3)))


def test_a_new_planner_is_one_function_and_one_registry_line(monkeypatch):
    """A kind added to PLANNERS (here: hold the warm-start mean, a stand-in for CEM): the configs and
    PlannerConfig take its name, and `plan` runs it on the rollouts it asks for; unknown names are refused
    in one place, naming the registry's kinds."""
    from gralb_jax.configs import get_config

    def hold(key, cfg, rollout_fn, obs0, carry0, mean):
        return mean[0], mean, rollout_fn(obs0, carry0, mean[None])[0]

    monkeypatch.setitem(planners.PLANNERS, "hold", hold)
    cfg = get_config("hc_disabled", "mb", "tiny", **{"planner.kind": "hold", "train_planner.kind": "hold",
                                                      "planner.horizon": H})
    pcfg = cfg.planner
    mean = jnp.full((H, 1), 0.25)
    action, next_mean, best = planners.plan(jax.random.PRNGKey(0), pcfg, lq_step, lq_reward, X0, (), mean)
    np.testing.assert_allclose(np.asarray(action), [0.25])
    np.testing.assert_allclose(float(best), float(planners.rollout_returns(lq_step, lq_reward, X0, (), mean[None])[0]))
    with pytest.raises(GralbError, match=r"unknown planner.kind 'cem'.*'hold'"):
        get_config("hc_disabled", "mb", "tiny", **{"planner.kind": "cem"})
    with pytest.raises(GralbError, match="unknown kind 'cem'"):
        planners.PlannerConfig(kind="cem")
