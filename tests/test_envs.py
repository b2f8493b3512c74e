"""Environments: parity with MuJoCo's C engine, task effects, batching, no recompilation."""

import contextlib
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from gralb_jax import envs
from gralb_jax.errors import GralbError

STEPS = 100
# Tolerances of |MJX - C| over 100 steps (qpos, qvel), same model, solver settings and task.
# float64 measures the implementation: with the action map in float64 on both sides the engines agree to
# rounding (measured: hc 7e-11 / 8e-9, ant 7e-15 / 5e-14, hc_pier 2e-13 / 1e-11, arm 7e-15 / 9e-14). Where 4
# Newton iterations leave a contact solve unconverged the two engines' iterates differ slightly more
# (`test_ant_far_off_starts_differ_only_by_unconverged_solves`).
# float32 adds rounding that contacts amplify (measured: hc 1.2e-3 / 6e-2, ant 5e-4 / 4e-3).
# hc_pier (boxes on slides) measured: float32 6e-6 / 4e-4.
TOL64 = {"hc_disabled": (1e-9, 1e-7), "ant_crippled": (1e-12, 1e-11), "hc_pier": (1e-11, 1e-9), "arm_force": (1e-12, 1e-11)}
TOL32 = {"hc_disabled": (5e-3, 0.2), "ant_crippled": (5e-3, 5e-2), "hc_pier": (1e-3, 2e-2), "arm_force": (1e-3, 1e-2)}


@contextlib.contextmanager
def float64():
    """jax_enable_x64 for a test that runs after float32 programs in the same process: MJX's inner jitted helpers
    (a `tril` in its RK4) keep their float32 traces across the switch and fail to lower in float64, so the jit
    caches are cleared on the way in and out."""
    jax.clear_caches()
    try:
        with jax.enable_x64(True):
            yield
    finally:
        jax.clear_caches()


def _actions(nu, steps=STEPS):
    t = np.arange(steps)[:, None]
    return (0.8 * np.sin(0.1 * t + np.arange(nu)[None])).astype(np.float32)


def _c_engine_rollout(env, params, qpos, qvel, actions):
    """Reference: mujoco.mj_step on the same MjModel with the task's fields written in."""
    m = env._build_mj_model()
    env.apply_task_to_mj_model(m, params)
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = qpos, qvel
    env.apply_task_to_mj_data(d, params)
    mask = np.asarray(env._ctrl_mask(params))
    lo, hi = m.actuator_ctrlrange.T
    # The action map in float64, as the float64 MJX program computes it (float32 actions made (a + 1) / 2 a
    # float32 product here: a relative 6e-8 error in every control, 1e-5 in the ant's qvel after 100 steps).
    a = np.clip(np.asarray(actions, np.float64), -1, 1)
    return _c_steps(m, d, (lo + (a + 1) * 0.5 * (hi - lo)) * mask)


def _c_steps(m, d, ctrls):
    """[T, nq + nv]: qpos, qvel after each C mj_step of (m, d) under ctrls [T, nu]."""
    out = []
    for c in ctrls:
        d.ctrl[:] = c
        mujoco.mj_step(m, d)
        out.append(np.concatenate([d.qpos, d.qvel]))
    return np.array(out)


def _mjx_rollout(env, task, key, actions):
    def body(s, a):
        s = env.step(s, a)
        return s, jnp.concatenate([s.data.qpos, s.data.qvel])

    s0 = jax.jit(env.reset)(key, task)
    _, traj = jax.jit(lambda s, a: jax.lax.scan(body, s, a))(s0, jnp.asarray(actions))
    return s0, np.asarray(traj)


B = 6  # tasks per batched rollout: the most any test below needs (parity + 3 test tasks + a train task)


def vmapped_episodes(reset, body):
    """jit of vmapped episodes: (reset args [N, ...], xs [N, T, ...]) -> (reset states, scan(body) outputs) for
    reset(*args) -> EnvState, its resets and scans in two vmaps as the rollouts run them (`envs.vmap_episodes`)."""
    return jax.jit(envs.vmap_episodes(reset, lambda s, xs: (s, jax.lax.scan(body, s, xs)[1]), (0,)))


@functools.lru_cache(maxsize=None)
def _batched(name):
    """(jitted vmap of reset + STEPS steps, trace log, env) for env `name`: one compiled program per env serves
    every float32 rollout test below. Per element: key, task, a qpos shift applied after reset, actions
    [STEPS, nu]; returns the reset (qpos, qvel) and the per-step (qpos, qvel, obs)."""
    env = envs.make(name)
    traces = []

    def reset(key, task, qpos_shift):
        traces.append(1)
        s = env.reset(key, task)
        return s.replace(data=s.data.replace(qpos=s.data.qpos + qpos_shift))

    def body(s, a):
        s = env.step(s, a)
        return s, (s.data.qpos, s.data.qvel, s.obs)

    run = vmapped_episodes(reset, body)

    def f(keys, tasks, shifts, actions):
        s, outs = run((keys, tasks, shifts), actions)
        return (s.data.qpos, s.data.qvel), outs

    return f, traces, env


def _rollout(name, tasks, actions=None, qpos_shift=None, seed=3):
    """Run `tasks` (a list, padded to B with its first) through _batched(name); numpy outputs of the
    given tasks only. actions: [len(tasks), STEPS, nu] (default zeros), qpos_shift: [len(tasks), nq]."""
    f, _, env = _batched(name)
    n = len(tasks)
    assert n <= B
    acts = np.zeros((n, STEPS, env.action_size), np.float32) if actions is None else np.asarray(actions, np.float32)
    shift = np.zeros((n, env.mj_model.nq), np.float32) if qpos_shift is None else np.asarray(qpos_shift, np.float32)
    pad = lambda x: np.concatenate([x, np.repeat(x[:1], B - n, 0)])
    tasks = tasks + [tasks[0]] * (B - n)
    keys = jnp.stack([jax.random.PRNGKey(seed)] * B)
    # numpy stacking: no weakly typed leaves (jnp.full(.., 0.5)), which would retrace.
    out = f(keys, jax.tree.map(lambda *x: np.stack([np.asarray(v) for v in x]), *tasks), pad(shift), pad(acts))
    return jax.tree.map(lambda x: np.asarray(x)[:n], out)


CASES = [("hc_disabled", envs.HalfCheetahEnv, lambda e: e.disabled_joint(2)),
         ("ant_crippled", envs.AntEnv, lambda e: e.crippled_leg(1)),
         ("hc_pier", envs.HalfCheetahPierEnv, lambda e: jax.tree.map(lambda x: x[0], e.test_tasks(100)["g"][1].params)),
         ("arm_force", envs.ArmEnv, lambda e: jax.tree.map(lambda x: x[0], e.test_tasks(100)["l"][1].params))]


def _parity(env, params):
    actions = _actions(env.action_size)
    s0, traj = _mjx_rollout(env, env.constant_task(params), jax.random.PRNGKey(3), actions)
    ref = _c_engine_rollout(env, params, np.asarray(s0.data.qpos), np.asarray(s0.data.qvel), actions)
    nq = env.mj_model.nq
    err = np.abs(traj - ref)
    assert np.abs(ref[-1] - ref[0]).max() > 0.1  # the trajectory is not trivially at rest
    return err[:, :nq].max(), err[:, nq:].max(), traj.dtype


# The ant's float64 parity case is the unshifted start of `test_ant_far_off_starts_differ_only_by_unconverged_solves`,
# in that test's program.
@pytest.mark.parametrize("name,cls,params_fn", [c for c in CASES if c[0] != "ant_crippled"])
def test_matches_c_engine_float64(name, cls, params_fn):
    with jax.enable_x64(True):
        env = cls()
        eq, ev, dtype = _parity(env, params_fn(env))
    assert dtype == np.float64
    assert eq < TOL64[name][0] and ev < TOL64[name][1], (eq, ev)


@pytest.mark.parametrize("name,cls,params_fn", CASES)
def test_matches_c_engine_float32_batched_with_every_test_task(name, cls, params_fn):
    """float32, in a vmapped batch: the parity task against C; beside it the env's test tasks and a
    train task step without NaN, and new task values run the same compiled program."""
    env = envs.make(name)
    params = params_fn(env)
    tasks = [env.constant_task(params), *[t for _, t in env.test_tasks(STEPS).values()],
             env.sample_train_task(jax.random.PRNGKey(1))]
    acts = np.repeat(_actions(env.action_size)[None], len(tasks), 0)
    (q0, v0), (qpos, qvel, obs) = _rollout(name, tasks, acts)
    assert qpos.dtype == np.float32 and np.isfinite(obs).all()
    ref = _c_engine_rollout(env, params, q0[0], v0[0], acts[0])
    assert np.abs(ref[-1] - ref[0]).max() > 0.1  # the trajectory is not trivially at rest
    nq = env.mj_model.nq
    eq, ev = np.abs(qpos[0] - ref[:, :nq]).max(), np.abs(qvel[0] - ref[:, nq:]).max()
    assert eq < TOL32[name][0] and ev < TOL32[name][1], (eq, ev)
    # The post-step observation pass (kinematics, subtree centres of mass) against C's mj_kinematics
    # and mj_comPos at the same final state.
    m = env._build_mj_model()
    env.apply_task_to_mj_model(m, params)
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = qpos[0, -1], qvel[0, -1]
    env.apply_task_to_mj_data(d, params)
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    np.testing.assert_allclose(obs[0, -1], np.asarray(env.observation(mjx.put_data(m, d))), rtol=1e-5, atol=1e-5)
    _rollout(name, [env.sample_train_task(jax.random.PRNGKey(k)) for k in range(B)])
    assert len(_batched(name)[1]) == 1


def test_frame_skip_matches_c_engine_substeps():
    """frame_skip=2: each env step is two C mj_steps at half the timestep under the held action;
    the env step keeps its duration. (float32: an x64 program here shares MJX's inner jit caches with
    the float32 programs this process compiled first, which jax 0.10 fails to lower.)"""
    base = envs.make("hc_disabled")
    env = envs.HalfCheetahEnv(frame_skip=2)
    assert env.dt == pytest.approx(base.dt) and env.mj_model.opt.timestep == pytest.approx(base.dt / 2)
    params = env.disabled_joint(2)
    actions = _actions(env.action_size, STEPS // 2)
    s0, traj = _mjx_rollout(env, env.constant_task(params), jax.random.PRNGKey(3), actions)
    ref = _c_engine_rollout(env, params, np.asarray(s0.data.qpos), np.asarray(s0.data.qvel),
                            np.repeat(actions, 2, axis=0))[1::2]
    assert np.abs(ref[-1] - ref[0]).max() > 0.1
    nq = env.mj_model.nq
    err = np.abs(traj - ref)
    assert err[:, :nq].max() < TOL32["hc_disabled"][0] and err[:, nq:].max() < TOL32["hc_disabled"][1], err.max()
    for bad in (0, 1.5, True):
        with pytest.raises(GralbError, match="frame_skip must be an integer >= 1"):
            envs.HalfCheetahEnv(frame_skip=bad)


@pytest.mark.parametrize("leg", [None, 2])
def test_ant_fused_bodies_keep_the_physics(leg):
    """The ant is compiled with its jointless leg bodies fused into the torso (fewer bodies per
    step); in C MuJoCo its trajectory equals the unfused model's."""
    ant = envs.make("ant_crippled")
    models = [ant._build_mj_model(leg, fusestatic=f) for f in (False, True)]
    assert (models[0].nbody, models[1].nbody) == (14, 10) and models[1].nbody == ant.mj_model.nbody
    trajs = [_c_steps(m, mujoco.MjData(m), _actions(m.nu, 300)) for m in models]
    assert np.abs(trajs[0][-1] - trajs[0][0]).max() > 1.0
    np.testing.assert_allclose(trajs[1], trajs[0], atol=1e-7)


def test_observation_and_reward_match_definition(hc):
    s = jax.jit(hc.reset)(jax.random.PRNGKey(0), hc.constant_task())
    a = jnp.full((6,), 0.5)
    s2 = jax.jit(hc.step)(s, a)
    assert s.obs.shape == (20,) and s.obs.dtype == jnp.float32
    np.testing.assert_allclose(s2.obs[:8], s2.data.qpos[1:])
    np.testing.assert_allclose(s2.obs[8:17], s2.data.qvel)
    expected = (s2.obs[-3] - s.obs[-3]) / 0.01 - 0.05 * jnp.sum(a**2)
    np.testing.assert_allclose(s2.reward, expected, rtol=1e-5)


def test_ant_observation_size(ant):
    s = jax.eval_shape(ant.reset, jax.random.PRNGKey(0), ant.constant_task())
    assert s.obs.shape == (41,)
    assert ant.dt == pytest.approx(0.02)


@pytest.mark.parametrize("name,params_fn,idx", [
    ("hc_disabled", lambda e: e.disabled_joint(3), [3]),
    ("ant_crippled", lambda e: e.crippled_leg(2), [4, 5]),
])
def test_disabled_actuator_has_no_effect(name, params_fn, idx):
    """Changing a disabled actuator's action changes nothing over the whole rollout (bit for bit); the
    same change on the healthy env changes the motion at the first step."""
    env = envs.make(name)
    a = np.linspace(-0.9, 0.9, env.action_size, dtype=np.float32)
    b = a.copy()
    b[idx] = -a[idx] + 0.3
    crippled, healthy = env.constant_task(params_fn(env)), env.constant_task()
    acts = np.stack([np.broadcast_to(x, (STEPS, env.action_size)) for x in (a, b, a, b)])
    _, (_, _, obs) = _rollout(name, [crippled, crippled, healthy, healthy], acts, seed=1)
    np.testing.assert_array_equal(obs[0], obs[1])
    assert np.abs(obs[2, 0] - obs[3, 0]).max() > 1e-4


def test_vmapped_tasks_differ_and_no_recompile():
    ant = envs.make("ant_crippled")
    acts = np.repeat(_actions(8)[None], 3, 0)
    _, (_, _, out) = _rollout("ant_crippled", [ant.constant_task(ant.crippled_leg(k)) for k in (None, 0, 3)], acts, seed=0)
    out = out[:, :20]
    assert np.abs(out[0] - out[1]).max() > 1e-3 and np.abs(out[1] - out[2]).max() > 1e-3
    # New task values (other legs): same compiled program.
    _rollout("ant_crippled", [ant.constant_task(ant.crippled_leg(k)) for k in (1, 2, 2)], acts, seed=0)
    assert len(_batched("ant_crippled")[1]) == 1


def test_schedule_switches_mid_rollout(ant):
    T = 40
    task_j = envs.test_task(ant, "j", T)
    assert task_j.num_segments == ant.num_segments
    np.testing.assert_array_equal(np.asarray(task_j.at(jnp.int32(19)).action_mask), np.ones(8))
    np.testing.assert_array_equal(np.asarray(task_j.at(jnp.int32(20)).action_mask), [1, 1, 1, 1, 0, 0, 1, 1])
    # Replacing the task mid-rollout by state.replace equals running under the schedule.
    acts = jnp.asarray(_actions(8, T))
    step = jax.jit(ant.step)
    reset = jax.jit(ant.reset)
    s = reset(jax.random.PRNGKey(2), task_j)
    r = reset(jax.random.PRNGKey(2), ant.constant_task())
    for t in range(T):
        if t == 20:
            r = r.replace(task=ant.constant_task(ant.crippled_leg(2)))
        s, r = step(s, acts[t]), step(r, acts[t])
    np.testing.assert_allclose(np.asarray(s.obs), np.asarray(r.obs), atol=1e-5)


def test_hc_switching_task_c(hc):
    task = envs.test_task(hc, "c", 30)
    masks = [np.asarray(task.at(jnp.int32(t)).action_mask) for t in (0, 10, 20, 29)]
    assert [int(np.argmin(m)) for m in masks] == [5, 1, 3, 3]


def test_bad_inputs(hc):
    with pytest.raises(GralbError, match="unknown env 'hc_disable'.*did you mean 'hc_disabled'"):
        envs.make("hc_disable")
    s = jax.eval_shape(hc.reset, jax.random.PRNGKey(0), hc.constant_task())
    with pytest.raises(GralbError, match=r"action must have shape \[6\]"):
        jax.eval_shape(hc.step, s, jnp.zeros(5))
    with pytest.raises(GralbError, match="unknown test task 'z'"):
        envs.test_task(hc, "z", 100)
    with pytest.raises(GralbError, match="at least one segment"):
        hc.make_task([])


def test_registry_prints(capsys):
    from gralb_jax.envs.__main__ import main

    main(episode_length=1000)
    out = capsys.readouterr().out
    assert "hc_disabled" in out and "observation_size=20 action_size=6" in out
    assert "ant_crippled" in out and "observation_size=41 action_size=8" in out
    for letter in "abcdefghijklm":
        assert f"({letter})" in out


def test_slope_terrain_changes_height_profile():
    """hc_slope: the hfield terrain is task data and the cheetah rests on it where it stands.

    (C parity for height fields is looser than for planes; see the test below.)
    """
    from gralb_jax.envs.half_cheetah_slope import SlopeParams, column_x

    env = envs.make("hc_slope")
    steep = envs.test_task(env, "f", 100)
    params = jax.tree.map(lambda x: x[0], steep.params)
    # Place the cheetah over the ramp: on the steep slope it rests higher than on the flat one.
    x0 = 9.0
    h_at = float(np.interp(x0, column_x(), np.asarray(params.heights)))

    # Drop the cheetah from its usual height above the local ground at x0; 80 steps of zero action.
    flat = env.constant_task(SlopeParams(heights=jnp.zeros_like(params.heights)))
    shift = np.zeros((2, env.mj_model.nq), np.float32)
    shift[:, 0], shift[1, 1] = x0, h_at
    _, (qpos, _, _) = _rollout("hc_slope", [flat, steep], qpos_shift=shift, seed=0)
    flat, sloped = float(qpos[0, 79, 1]), float(qpos[1, 79, 1])
    assert h_at > 2.0
    # Feet span about +-0.5 m along a 1:3 slope, so the rest height may differ by up to ~0.17 m.
    assert abs((sloped - flat) - h_at) < 0.25, (sloped, flat, h_at)


@pytest.mark.parametrize("letter,x0", [("d", 8.0), ("e", 9.0)])
def test_slope_matches_c_engine_under_gentle_gait(letter, x0):
    """hc_slope against C MuJoCo, float64, 100 steps of a gentle fixed gait standing on a slope.

    Height-field contacts are where the engines differ: MJX keeps at most 4 manifold contacts per
    capsule-hfield pair, C one per intersected prism. The contact forces differ step to step (up to
    ~1 in qvel from the same state), so strong gaits separate (one engine flips the cheetah, the other
    does not); under a gentle gait both stay together. Measured over these 100 steps, max |dqpos|
    of z and the joint angles: d 0.10, e 0.04; of the forward position x: d 0.19 m, e 0.03 m.
    """
    from gralb_jax.envs.half_cheetah_slope import column_x

    steps = 100
    with jax.enable_x64(True):
        env = envs.HalfCheetahSlopeEnv()
        task = envs.test_task(env, letter, steps)
        params = jax.tree.map(lambda x: x[0], task.params)
        h = float(np.interp(x0, column_x(), np.asarray(params.heights)))
        actions = 0.3 / 0.8 * _actions(env.action_size, steps)
        s0 = jax.jit(env.reset)(jax.random.PRNGKey(3), task)
        qpos = np.asarray(s0.data.qpos).copy()
        qpos[0], qpos[1] = x0, qpos[1] + h
        s0 = s0.replace(data=s0.data.replace(qpos=jnp.asarray(qpos)))

        def body(s, a):
            s = env.step(s, a)
            return s, jnp.concatenate([s.data.qpos, s.data.qvel])

        traj = np.asarray(jax.jit(lambda s, a: jax.lax.scan(body, s, a)[1])(s0, jnp.asarray(actions)))
        ref = _c_engine_rollout(env, params, qpos, np.asarray(s0.data.qvel), actions)
    err = np.abs(traj - ref)[:, :9]
    assert traj.dtype == np.float64 and ref[:, 1].min() > h - 0.5  # standing on the slope, not below it
    assert err[:, 0].max() < 0.4 and err[:, 1:].max() < 0.2, (err[:, 0].max(), err[:, 1:].max())


def test_pier_heavier_damping_sinks_slower():
    from gralb_jax.envs.half_cheetah_pier import NUM_BLOCKS, PierParams

    env = envs.make("hc_pier")
    assert env.mj_model.body_subtreemass[env._torso] == pytest.approx(14.0)  # no mass rescaling
    block = 10  # qpos index of block 1's slide, the block under the cheetah at x = 0
    tasks = [env.constant_task(PierParams(damping=jnp.full((NUM_BLOCKS,), d), friction=jnp.full((NUM_BLOCKS,), 0.4)))
             for d in (0.5, 100.0)]
    z = _rollout("hc_pier", tasks, seed=0)[1][0][:, :30, block]  # 30 steps of zero action
    assert z[0, -6] < -0.1  # the light-damped block has sunk under the landing cheetah
    assert z[1, -6] > z[0, -6] + 0.02  # the heavily damped one is still on its way down


def test_arm_stronger_force_pulls_object_lower():
    from gralb_jax.envs.arm import _down

    env = envs.make("arm_force")
    tasks = [env.constant_task(_down(g)) for g in (0.3, 2.0, 6.0)]
    z = _rollout("arm_force", tasks, seed=0)[1][2][:, 39, -1]  # the object's height above the goal at step 40
    assert z[0] > z[1] + 0.05 and z[1] > z[2] + 0.05, z
    m = envs.test_task(env, "m", 500)
    gs = [-float(m.at(jnp.int32(t)).force[2]) for t in (0, 49, 50, 100, 499)]
    assert gs[0] == gs[1] and gs[1] != gs[2] and gs[2] != gs[3]
    assert all(0.1 <= g <= 2.0 for g in gs)


def test_every_registered_task_steps_without_nan():
    """Every registered env has a float32 parity-and-test-task test above except hc_slope: its test
    tasks and a train task step without NaN here, and new task values do not recompile."""
    shifts = {"hc_mass_damping", "hc_unseen_joint", "ant_mass"}  # tests/test_shifts.py
    assert set(envs.SIMULATED_ENVS) == {"hc_disabled", "ant_crippled", "hc_slope", "hc_pier", "arm_force"} | shifts
    assert {c[0] for c in CASES} == set(envs.SIMULATED_ENVS) - {"hc_slope"} - shifts
    env = envs.make("hc_slope")
    tasks = [t for _, t in env.test_tasks(STEPS).values()] + [env.sample_train_task(jax.random.PRNGKey(1))]
    acts = np.repeat(0.5 * np.sin(np.arange(STEPS)[:, None] * 0.3 + np.arange(6))[None], len(tasks), 0)
    _, (_, _, obs) = _rollout("hc_slope", tasks, acts, seed=0)
    assert np.isfinite(obs).all()
    _rollout("hc_slope", [env.sample_train_task(jax.random.PRNGKey(k)) for k in range(B)])
    assert len(_batched("hc_slope")[1]) == 1


def test_physics_matmuls_run_at_full_precision_whatever_the_default(ant):
    """Every dot in the lowered env step is HIGHEST even under a bf16 process default: TF32 / bf16
    would destabilise MJX's solver on a GPU, while the model's matmuls follow the default."""
    import re

    state = jax.eval_shape(ant.reset, jax.random.PRNGKey(0), ant.constant_task())
    with jax.default_matmul_precision("bfloat16"):
        text = jax.jit(ant.step).lower(state, jnp.zeros(ant.action_size)).as_text()
        model_text = jax.jit(lambda a, b: a @ b).lower(jnp.ones((4, 4)), jnp.ones((4, 4))).as_text()
    dots = re.findall(r"stablehlo.dot_general[^\n]*", text)
    assert dots and all("HIGHEST" in d for d in dots), [d for d in dots if "HIGHEST" not in d][:2]
    assert "HIGHEST" not in model_text  # the default itself is untouched


def test_diverged_physics_is_flagged_and_restarts_at_rest_as_in_the_c_engine():
    """The arm under a force 1500x its strongest training one: MJX flags the step whose qvel passes the
    bound no later than C MuJoCo warns of a bad qacc and resets, restarts from qpos0 at rest with a 0
    reward, and stays finite; a training force is never flagged. Evaluation counts the episode."""
    from gralb_jax.algorithms.model_based import evaluation as model_evaluation
    from gralb_jax.algorithms.model_based import online
    from gralb_jax.envs.arm import _down

    env = envs.make("arm_force")
    acts = _actions(env.action_size, 40)
    T = len(acts)
    rolls, c_first = [], []
    for g in (2.0, 3000.0):
        task = env.constant_task(_down(g))

        def body(s, a):
            s1 = env.step(s, a)
            return s1, (s.obs, s1.obs, s1.reward, s1.diverged, s1.data.qpos, s1.data.qvel)

        s0 = jax.jit(env.reset)(jax.random.PRNGKey(0), task)
        rolls.append(jax.device_get(jax.jit(lambda s, a: jax.lax.scan(body, s, a)[1])(s0, jnp.asarray(acts))))
        m = env._build_mj_model()
        env.apply_task_to_mj_model(m, _down(g))
        d = mujoco.MjData(m)
        d.qpos[:], d.qvel[:] = np.asarray(s0.data.qpos), np.asarray(s0.data.qvel)
        env.apply_task_to_mj_data(d, _down(g))
        lo, hi = m.actuator_ctrlrange.T
        first = None
        for t, a in enumerate(acts):
            d.ctrl[:] = lo + (a + 1) * 0.5 * (hi - lo)
            mujoco.mj_step(m, d)
            if first is None and d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number:
                first = t
        c_first.append(first)
    (_, _, _, calm, _, _), (obs, nxt, rew, flag, qpos, qvel) = rolls
    assert not calm.any() and c_first[0] is None
    steps = np.flatnonzero(flag)
    assert c_first[1] is not None and len(steps) and steps[0] <= c_first[1], (steps, c_first)
    np.testing.assert_allclose(qpos[steps], np.broadcast_to(env.mj_model.qpos0, qpos[steps].shape), atol=1e-6)
    np.testing.assert_array_equal(qvel[steps], 0.0)
    assert (rew[steps] == 0).all() and np.isfinite(nxt).all() and np.isfinite(rew).all()

    zeros = np.zeros((2, T), np.float32)
    roll = online.Rollout(obs=np.stack([rolls[0][0], obs]), act=np.stack([acts, acts]),
                          next_obs=np.stack([rolls[0][1], nxt]), reward=np.stack([rolls[0][2], rew]),
                          err_pre=zeros, err_post=zeros, err_valid=zeros, pred_return=zeros + np.nan,
                          diverged=np.stack([calm, flag]))
    tasks = {"k": ("calm", None), "x": ("diverging", None)}
    out = model_evaluation.summarise(env, roll, tasks, episodes=1, episode_length=T)
    assert out["k"]["diverged_episodes"] == 0 and out["x"]["diverged_episodes"] == 1


def test_ant_far_off_starts_differ_only_by_unconverged_solves():
    """From far-off starts (hips beyond their limits, the torso dropped from up to 0.5 m higher) the ant's float64
    trajectories agree with C to 1e-6 at the env's 4 Newton iterations, and to rounding (1e-11) at 50: the
    difference is the two engines' unconverged iterates at contact events, not the physics. (The 1.3e-5 seen
    before came from the C reference's action map computed partly in float32: `_c_engine_rollout`.) Beside them,
    the unshifted start is the ant's float64 parity case of `test_matches_c_engine_float64` (TOL64)."""
    rng = np.random.default_rng(0)
    shifts = np.zeros((7, 15))  # row 0: no shift
    shifts[1:, 7:], shifts[1:, 2] = rng.normal(0, 0.4, (6, 8)), rng.uniform(0, 0.5, 6)
    acts = _actions(8)
    with float64():
        for (it, ls), (tq, tv) in (((4, 10), (1e-6, 5e-6)), ((50, 50), (1e-11, 1e-11))):
            env = envs.AntEnv(iterations=it, ls_iterations=ls)
            task = env.constant_task(env.crippled_leg(1))

            def reset(shift, env=env, task=task):
                s = env.reset(jax.random.PRNGKey(3), task)
                return s.replace(data=s.data.replace(qpos=s.data.qpos + shift))

            def body(s, a, env=env):
                s = env.step(s, a)
                return s, jnp.concatenate([s.data.qpos, s.data.qvel])

            s0, traj = vmapped_episodes(reset, body)((jnp.asarray(shifts),), jnp.stack([jnp.asarray(acts)] * len(shifts)))
            q0, v0, traj = (np.asarray(x) for x in (s0.data.qpos, s0.data.qvel, traj))
            assert traj.dtype == np.float64
            for i in range(len(shifts)):
                ref = _c_engine_rollout(env, env.crippled_leg(1), q0[i], v0[i], acts)
                assert np.abs(ref[-1] - ref[0]).max() > 0.1  # the trajectory is not trivially at rest
                err = np.abs(traj[i] - ref)
                want = TOL64["ant_crippled"] if (i, it) == (0, 4) else (tq, tv)
                assert err[:, :15].max() < want[0] and err[:, 15:].max() < want[1], (
                    it, i, err[:, :15].max(), err[:, 15:].max())
