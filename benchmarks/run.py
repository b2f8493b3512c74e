"""`make bench`: planner, model-training and physics throughput with ratios against references
measured in the same run (dense matmul rate, brax's own MJX env, plain MuJoCo on the CPU).

    python -m benchmarks.run [--size small|paper|tiny] [--out FILE]

`small` (default on CPU) shrinks sample counts and batches so the run takes a minute or two;
`paper` (default on GPU) uses the paper's test settings: half-cheetah n_A = 2500, H = 15; ant
n_A = 1000, H = 15; MLP 3 x 512; GrBAL batch 500 windows. Timing: warm-up, block_until_ready,
median of repeats; compile time reported apart. Nothing here is asserted in tests.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from gralb_jax import distributed, envs, experiment, planners, runtime
from gralb_jax.algorithms.model_based.update_rules import make_grbal
from gralb_jax.configs import MODEL_DTYPES, get_config, parse_overrides
from gralb_jax.errors import GralbError
from gralb_jax.models.dynamics import count_macs
from gralb_jax.models.normalizer import Normalizer
from gralb_jax.transitions import Transitions


def median_run_s(compiled, *args, repeats=5):
    """Median seconds of `repeats` calls of a compiled program, after one warm-up call."""
    jax.block_until_ready(compiled(*args))
    runs = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        runs.append(time.perf_counter() - t)
    return statistics.median(runs)


def interleaved_run_s(programs, rounds=5):
    """Per-round seconds of several compiled programs timed in turn, round after round (after one
    warm-up call each), so drift of the device's clocks over the rounds hits them all alike:
    programs [(compiled, args)] -> [[seconds of round r] per program]."""
    for c, args in programs:
        jax.block_until_ready(c(*args))
    runs = [[] for _ in programs]
    for _ in range(rounds):
        for i, (c, args) in enumerate(programs):
            t = time.perf_counter()
            jax.block_until_ready(c(*args))
            runs[i].append(time.perf_counter() - t)
    return runs


def timed(fn, *args, repeats=5):
    """(compile_s, median run seconds) of a jitted fn."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    return compile_s, median_run_s(compiled, *args, repeats=repeats)


def matmul_rate(n: int, dtype=jnp.float32) -> float:
    """Dense matmul FLOP/s of `dtype` at the default precision: the planner's hardware floor."""
    k1, k2 = jax.random.split(jax.random.PRNGKey(0))
    a, b = jax.random.normal(k1, (n, n), dtype), jax.random.normal(k2, (n, n), dtype)
    _, s = timed(lambda x, y: x @ y, a, b, repeats=10)
    return 2 * n**3 / s


def planner_program(env_name, num_samples, horizon, hidden, dtype="float32", unroll=1, kernel_options=None):
    """The benchmarked MPPI step at paper shapes: a fresh GrBAL MLP (identity normaliser) under
    `dtype`, planning for a batch of envs; unroll 'fused': the rollout is `fused_rollout`'s kernel
    (kernel_options: its block_rows, chunk, num_warps, num_stages). Returns (plan_batch, env, example_args(batch)), where
    plan_batch(keys [B, 2], obs [B, O], means [B, H, A]) -> (actions [B, A], next means [B, H, A])."""

    env = envs.make(env_name)
    O, A = env.observation_size, env.action_size
    learner = make_grbal(O, A, hidden, 16, 16, 0.01, dtype=jnp.dtype(dtype))
    params = learner.init(jax.random.PRNGKey(0))
    norm = Normalizer.identity(O, A)
    fused = unroll == "fused"
    cfg = planners.PlannerConfig(kind="mppi", num_samples=num_samples, horizon=horizon, unroll=1 if fused else unroll)
    rollout_fn = learner.fused_rollout(params["theta"], norm, env.reward, **(kernel_options or {})) if fused else None

    def plan_batch(keys, obs, means):
        def one(k, o, m):
            fn = lambda c, x, a: learner.predict(params["theta"], norm, c, x, a)
            return planners.plan(k, cfg, fn, env.reward, o, (), m, rollout_fn=rollout_fn)[:2]

        return jax.vmap(one)(keys, obs, means)

    def example_args(batch):
        return (jax.random.split(jax.random.PRNGKey(1), batch), jax.random.normal(jax.random.PRNGKey(2), (batch, O)),
                jnp.zeros((batch, horizon, A)))

    return plan_batch, env, example_args


def bench_planner(env_name, num_samples, horizon, batches, hidden, rate, rows, torch_peer=True, dtype="float32",
                  unroll=1, peers=None):
    """MPPI rows per batch; with `torch_peer`, the PyTorch planner of the same dtype is timed once per
    (env, batch, dtype) and kept in `peers`, so every unroll variant of this process gets its ratio."""

    plan_batch, env, example_args = planner_program(env_name, num_samples, horizon, hidden, dtype, unroll)
    O, A = env.observation_size, env.action_size
    macs = count_macs(hidden, O, A)
    peers = {} if peers is None else peers
    for b in batches:
        c, s = timed(plan_batch, *example_args(b))
        flops = 2.0 * macs * num_samples * horizon * b
        row = {"bench": "mppi_plan", "env": env_name, "batch": b, "num_samples": num_samples, "horizon": horizon,
               "model_dtype": dtype, "unroll": unroll,
               "ms_per_step": 1e3 * s, "gflop_per_step": flops / 1e9, "achieved_tflops": flops / s / 1e12,
               "fraction_of_matmul": flops / s / rate, "compile_s": c}
        if torch_peer:
            from benchmarks.torch_peer import bench_torch_mppi  # PyTorch is optional: only the peer rows need it

            key = (env_name, b, dtype)
            if key not in peers:
                peers[key] = bench_torch_mppi(O, A, hidden, num_samples, horizon, b, dtype=dtype)
            peer = peers[key]
            row.update(peer)
            best = min([v for k, v in peer.items() if k in ("torch_eager_ms", "torch_compiled_ms")], default=None)
            if best is not None:
                row["ratio_torch_best_over_ours"] = best / row["ms_per_step"]
        rows.append(row)


def bench_meta_step(batches, hidden, M, K, rows, loop_steps=50):
    """GrBAL second-order meta-training steps (vmapped inner steps + Adam) on half-cheetah sizes, per
    window batch; `loop_steps` steps inside one `fori_loop`, as Algorithm 1 runs them (so dispatch
    overhead is not counted)."""
    import optax


    O, A = 20, 6
    learner = make_grbal(O, A, hidden, M, K, 0.01)
    params = learner.init(jax.random.PRNGKey(0))
    opt = optax.adam(1e-3)
    opt_state = opt.init(params)
    norm = Normalizer.identity(O, A)
    for batch in batches:
        k = jax.random.split(jax.random.PRNGKey(1), 3)
        win = Transitions(jax.random.normal(k[0], (batch, M + K, O)), jax.random.normal(k[1], (batch, M + K, A)),
                          jax.random.normal(k[2], (batch, M + K, O)), jnp.ones((batch, M + K)))

        def steps(params, opt_state, win=win):
            def loss(p):
                return jnp.mean(jax.vmap(learner.train_loss, in_axes=(None, None, 0))(p, norm, win)[0])

            def body(_, c):
                params, opt_state = c
                u, opt_state = opt.update(jax.grad(loss)(params), opt_state, params)
                return optax.apply_updates(params, u), opt_state

            return jax.lax.fori_loop(0, loop_steps, body, (params, opt_state))

        c, s = timed(steps, params, opt_state)
        s /= loop_steps
        rows.append({"bench": "grbal_meta_step", "batch_windows": batch, "M": M, "K": K, "steps_per_s": 1 / s,
                     "ms_per_step": 1e3 * s, "transitions_per_s": batch * (M + K) / s,
                     "model_macs": count_macs(hidden, O, A), "compile_s": c})


BRAX_NAMES = {"hc_disabled": "halfcheetah", "ant_crippled": "ant"}
# Per size: model, planner (n_A, H) per env, batches, meta batches (windows: the preset's, then 500 windows, the other reading of the tables), Alg. 1 preset, physics batches and steps.
SIZES = {
    "paper": dict(matmul=8192, hidden=(512, 512, 512), planner={"hc_disabled": (2500, 15), "ant_crippled": (1000, 15)},
                  plan_batches=(1, 32), meta_batch=(8, 500), iteration=("paper", {}), physics_batches=(1, 1024, 8192),
                  physics_steps=100),
    "small": dict(matmul=1024, hidden=(128, 128), planner={"hc_disabled": (128, 5), "ant_crippled": (128, 5)},
                  plan_batches=(1, 4), meta_batch=(2, 16), iteration=("small", {"trainer.num_iterations": 2, "trainer.num_envs": 4, "trainer.epochs": 2}),
                  physics_batches=(1, 16), physics_steps=20),
    "tiny": dict(matmul=256, hidden=(16,), planner={"hc_disabled": (8, 2)}, plan_batches=(1,), meta_batch=(2,),
                 iteration=("tiny", {}), physics_batches=(1,), physics_steps=3),
}


def rollout_of(env):
    """(keys [B], actions [B, T, A]) -> final observations [B, O]: reset under the constant task, T steps."""

    def run(keys, acts):
        def one(k, a_seq):
            s = env.reset(k, env.constant_task())
            return jax.lax.scan(lambda s, a: (env.step(s, a), ()), s, a_seq)[0].obs

        return jax.vmap(one)(keys, acts)

    return run


def brax_rollout_of(benv, precision):
    """The same rollout through brax's env, its matmuls at `precision` (ours run the physics at
    MJXEnv.physics_precision: like for like)."""

    def run(keys, acts):
        def one(k, a_seq):
            s = benv.reset(k)
            return jax.lax.scan(lambda s, a: (benv.step(s, a), ()), s, a_seq)[0].obs

        with jax.default_matmul_precision(precision):
            return jax.vmap(one)(keys, acts)

    return run


def _physics_programs(env_name, brax_name, batches, steps):
    """[(env_name, batch, who, fn, args, n_frames)] for our env and brax's (if any), plus brax's error."""

    env = envs.make(env_name)
    A = env.action_size
    ours, like, like_frames, theirs, brax_error, n_frames = rollout_of(env), None, None, None, None, 1
    try:
        if brax_name is None:
            raise LookupError("brax has no version of this env")
        from brax import envs as brax_envs

        benv = brax_envs.get_environment(brax_name, backend="mjx")
        n_frames = getattr(benv, "_n_frames", 1)  # brax's env step runs n_frames physics steps
        like = rollout_of(_with_solver_of(env, benv.sys.opt))
        like_frames = rollout_of(_with_solver_of(env, benv.sys.opt, frame_skip=n_frames))
        theirs = brax_rollout_of(benv, env.physics_precision)
    except Exception as e:  # brax missing or its env failing: report, don't stop
        brax_error = f"{type(e).__name__}: {e}"
    progs = []
    for b in batches:
        keys = jax.random.split(jax.random.PRNGKey(0), b)
        acts = jax.random.uniform(jax.random.PRNGKey(1), (b, steps, A), minval=-1, maxval=1)
        progs.append((env_name, b, "ours", ours, (keys, acts), 1))
        if theirs is not None:
            progs.append((env_name, b, "brax", theirs, (keys, acts), n_frames))
            progs.append((env_name, b, "like", like, (keys, acts), 1))
            if n_frames > 1:
                progs.append((env_name, b, "like_frames", like_frames, (keys, acts), n_frames))
    return env, progs, brax_error


def _with_solver_of(env, opt, frame_skip=1):
    """A copy of `env` whose physics uses brax's solver options `opt` (timestep, integrator, solver,
    iterations, line search, disable flags) and `frame_skip` physics steps per env step (brax's
    n_frames: one observation per that many physics steps, as brax's env): the like-for-like engine
    comparison. Only for timing: the env's reward keeps its own dt."""
    import copy

    from gralb_jax.envs.base import mjx  # MJX without its prints about the optional Warp backends

    m = copy.deepcopy(env.mj_model)
    for f in ("timestep", "integrator", "solver", "iterations", "ls_iterations", "disableflags", "cone",
              "tolerance", "ls_tolerance", "impratio"):
        setattr(m.opt, f, type(getattr(m.opt, f))(np.asarray(getattr(opt, f))))
    e = copy.copy(env)
    e.mj_model, e.model, e._data0, e.frame_skip = m, mjx.put_model(m), mjx.make_data(m), frame_skip
    return e


PHYSICS_ROUNDS = 7


def _round_ratio(base_s, ours_s):
    """(median, [min, max]) over rounds of base/ours seconds per physics step (> 1: ours faster)."""
    r = np.asarray(base_s) / np.asarray(ours_s)
    return float(np.median(r)), [float(r.min()), float(r.max())]


def bench_physics(names, batches, steps, rows, after_file=None, out_fn=None):
    """Physics steps/s of each env in `names`: ours vs brax's own MJX env (same robot, its own solver
    settings) vs C MuJoCo. Every program is compiled first, in parallel threads (XLA compiles off the
    GIL); with `after_file`, timing then waits until that file exists, so untimed jobs may share the
    machine while this compiles."""
    from concurrent.futures import ThreadPoolExecutor

    built = {n: _physics_programs(n, BRAX_NAMES.get(n), batches, steps) for n in names}
    jobs = [p for n in names for p in built[n][1]]

    def compile_one(p):
        t = time.perf_counter()
        c = jax.jit(p[3]).lower(*p[4]).compile()
        return c, time.perf_counter() - t

    t0 = time.perf_counter()
    with ThreadPoolExecutor(max_workers=max(1, min(len(jobs), (os.cpu_count() or 2) // 2))) as ex:
        compiled = list(ex.map(compile_one, jobs))
    print(f"physics: compiled {len(jobs)} programs in {time.perf_counter() - t0:.0f} s", flush=True)
    if after_file:
        while not os.path.exists(after_file):
            time.sleep(0.5)
    results = {}
    for n in names:
        for b in batches:
            # Ours and brax's programs of one (env, batch) alternate round by round; the ratios below
            # are medians of per-round ratios, with their spread over the rounds.
            group = [(p, cc) for p, cc in zip(jobs, compiled, strict=True) if p[0] == n and p[1] == b]
            runs = interleaved_run_s([(c, p[4]) for p, (c, _) in group], rounds=PHYSICS_ROUNDS)
            for (p, (_, cs)), r in zip(group, runs, strict=True):
                results[p[:3]] = (np.asarray(r) / (p[1] * steps * p[5]), cs, p[5])  # seconds per physics step
        env, _, brax_error = built[n]
        sps_of = lambda key: 1.0 / float(np.median(results[key][0]))
        for b in batches:
            sps, cs = sps_of((n, b, "ours")), results[(n, b, "ours")][1]
            # compile_s is wall time inside the parallel pool: an upper bound on a lone compile.
            row = {"bench": "physics", "env": n, "batch": b, "steps_per_s": sps, "compile_s": cs,
                   "matmul_precision": env.physics_precision}
            if (n, b, "brax") in results:
                bper, bcs, nf = results[(n, b, "brax")]
                bsps, lsps = sps_of((n, b, "brax")), sps_of((n, b, "like"))
                ratio, spread = _round_ratio(bper, results[(n, b, "like")][0])
                # like_brax: our env stepping with brax's solver options, the same-settings comparison,
                # observing after every physics step (frame_skip 1) and, as brax's env, after every
                # n_frames (like_brax_frames).
                row.update(brax_physics_steps_per_s=bsps, brax_n_frames=nf, brax_compile_s=bcs,
                           ratio_ours_over_brax=sps / bsps, like_brax_steps_per_s=lsps,
                           ratio_like_for_like=ratio, ratio_like_for_like_range=spread, rounds=PHYSICS_ROUNDS)
                if (n, b, "like_frames") in results:
                    ratio, spread = _round_ratio(bper, results[(n, b, "like_frames")][0])
                    row.update(like_brax_frames_steps_per_s=sps_of((n, b, "like_frames")),
                               ratio_like_for_like_frames=ratio, ratio_like_for_like_frames_range=spread)
            else:
                row["brax"] = brax_error
            rows.append(row)
        bench_c_mujoco(n, env, rows)
        if out_fn:
            out_fn()  # partial results survive a timeout


def bench_c_mujoco(env_name, env, rows):
    """Plain MuJoCo on the CPU: one env with mj_step, and mujoco.rollout over all CPU threads."""
    import mujoco

    A = env.action_size
    m = env._build_mj_model()
    d = mujoco.MjData(m)
    lo, hi = m.actuator_ctrlrange.T
    acts = lo + (np.random.default_rng(0).uniform(-1, 1, (2000, A)) + 1) * 0.5 * (hi - lo)
    t = time.perf_counter()
    for a in acts:
        d.ctrl[:] = a
        mujoco.mj_step(m, d)
    rows.append({"bench": "physics_c_mujoco", "env": env_name, "batch": 1, "steps_per_s": len(acts) / (time.perf_counter() - t)})
    try:
        from mujoco import rollout

        nthread = os.cpu_count() or 1
        nbatch, nstep = 64 * nthread, 200
        mujoco.mj_resetData(m, d)
        state0 = np.zeros(mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_FULLPHYSICS))
        mujoco.mj_getState(m, d, state0, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        ctrl = lo + (np.random.default_rng(1).uniform(-1, 1, (nbatch, nstep, A)) + 1) * 0.5 * (hi - lo)
        datas = [mujoco.MjData(m) for _ in range(nthread)]
        init = np.tile(state0, (nbatch, 1))
        rollout.rollout(m, datas, init, ctrl[:, :10])  # warm the thread pool
        t = time.perf_counter()
        rollout.rollout(m, datas, init, ctrl)
        rows.append({"bench": "physics_c_mujoco_rollout", "env": env_name, "batch": nbatch, "threads": nthread,
                     "steps_per_s": nbatch * nstep / (time.perf_counter() - t)})
    except Exception as e:  # rollout missing in this mujoco build: say so in the results
        rows.append({"bench": "physics_c_mujoco_rollout", "env": env_name, "error": f"{type(e).__name__}: {e}"})


def timed_iterations(trainer, n: int, key=None):
    """Compile collection and meta-training apart (ahead of time), then run n iterations of Alg. 1.

    key: the init keys [S, 2] of the trainer's seeds (default: PRNGKey(0) as the one seed).
    Returns (compile_s, [(collect_s, meta_train_s, train_steps)] per iteration, {"collect": compiled,
    "meta_train": compiled, "state": final state}). A compiled program raises on any change of shape
    or sharding, so finishing means nothing recompiled.
    """
    state = trainer.init(jax.random.PRNGKey(0)[None] if key is None else key)
    t0 = time.perf_counter()
    opts = runtime.compiler_options(False)
    collect = jax.jit(trainer.collect).lower(state).compile(compiler_options=opts)
    after = jax.eval_shape(trainer.collect, state)[0]
    train = jax.jit(trainer.meta_train).lower(after).compile(compiler_options=opts)
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(n):
        t = time.perf_counter()
        state, _ = collect(state)
        jax.block_until_ready(state)
        t1 = time.perf_counter()
        state, m = train(state)
        jax.block_until_ready(state)
        times.append((t1 - t, time.perf_counter() - t1, int(np.max(distributed.host(m["train_steps"])))))
    return compile_s, times, {"collect": collect, "meta_train": train, "state": state}


def bench_iteration(env_name, preset, rows, **overrides):
    """One Algorithm 1 iteration after the random-action one, split into collection and meta-training."""

    cfg = get_config(env_name, "grbal", preset, **overrides)
    trainer = experiment.build(cfg).trainer
    # iteration 0 (random actions), then iteration 1 (planning): time the second
    compile_s, times, _ = timed_iterations(trainer, 2)
    c, tr, steps = times[-1]
    rows.append({"bench": "alg1_iteration", "env": env_name, "preset": preset, "num_envs": cfg.trainer.num_envs,
                 "episode_length": cfg.trainer.episode_length, "collect_s": c, "meta_train_s": tr, "train_steps": steps,
                 "env_steps_per_s_collect": cfg.steps_per_iteration / c, "compile_s": compile_s,
                 "overrides": {k: str(v) for k, v in overrides.items()}})


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m benchmarks.run", description=runtime.summary(__doc__))
    p.add_argument("--size", choices=list(SIZES), default=None,
                   help="paper (default on GPU), small (default on CPU), tiny (checks the code runs)")
    p.add_argument("--out", default=None)
    p.add_argument("--only", default="planner,meta,iteration,physics",
                   help="comma-separated parts to run: planner, meta, iteration, physics")
    p.add_argument("--physics-envs", default="hc_disabled,ant_crippled,hc_slope,hc_pier,arm_force")
    p.add_argument("--physics-after", default=None, metavar="FILE",
                   help="compile the physics programs, then wait for FILE to exist before timing them")
    p.add_argument("--planner-variants", default=None,
                   help="planner rows as dtype:unroll (unroll 'full' = the horizon, 'fused' = the Pallas rollout kernel), "
                        "comma-separated; default "
                        "float32:1,float32:full,bfloat16:1,bfloat16:full,float16:full on GPU, float32:1,float32:full on CPU")
    p.add_argument("--planner-envs", default=None,
                   help="comma-separated envs of the planner rows (default: hc_disabled,ant_crippled at their test settings)")
    p.add_argument("--iteration-overrides", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="config overrides for the Algorithm 1 iteration row, e.g. train_planner.unroll=15")
    args = p.parse_args(argv)

    try:
        iteration_overrides = parse_overrides(args.iteration_overrides)
        preset, overrides = SIZES[args.size or "paper"]["iteration"]
        get_config("hc_disabled", "grbal", preset, **{**overrides, **iteration_overrides})  # bad fields fail now
    except GralbError as e:
        raise SystemExit(f"--iteration-overrides: {e}") from None
    runtime.setup()
    dev = jax.devices()[0]
    on_gpu = dev.platform == "gpu"
    size = args.size or ("paper" if on_gpu else "small")
    rows = []
    import mujoco

    result = {"device": dev.device_kind, "platform": dev.platform, "size": size,
              "date": datetime.date.today().isoformat(), "jax": jax.__version__, "mujoco": mujoco.__version__,
              "python": platform.python_version(), "rows": rows, "parts": sorted(set(args.only.split(",")))}
    name = f"{dev.device_kind.replace(' ', '_')}_{size}.json"
    out = args.out or os.path.join(os.path.dirname(__file__), "results", name)
    z = SIZES[size]
    default_variants = "float32:1,float32:full" + (",bfloat16:1,bfloat16:full,float16:full" if on_gpu else "")
    variants = [v.split(":") for v in (args.planner_variants or default_variants).split(",") if v]
    if any(len(v) != 2 or v[0] not in MODEL_DTYPES or not (v[1] in ("full", "fused") or v[1].isdigit()) for v in variants):
        raise SystemExit(f"--planner-variants {args.planner_variants!r}: give dtype:unroll pairs (unroll a number, "
                         "'full' or 'fused'), e.g. float32:1,bfloat16:full,bfloat16:fused")
    planner_envs = z["planner"]
    if args.planner_envs:
        unknown = sorted(set(args.planner_envs.split(",")) - set(planner_envs))
        if unknown:
            raise SystemExit(f"--planner-envs: no planner settings for {unknown}; choose from {sorted(planner_envs)}")
        planner_envs = {e: planner_envs[e] for e in args.planner_envs.split(",")}
    rates = {}
    for dt in dict.fromkeys(v[0] for v in variants):
        # The best of a few square sizes, so one size's poor kernel choice or clocks cannot lower the floor.
        by_n = {n: matmul_rate(n, jnp.dtype(dt)) for n in ((4096, 8192, 16384) if on_gpu else (z["matmul"],))}
        rates[dt] = max(by_n.values())
        rows.append({"bench": "matmul_floor", "dtype": dt, "tflops": rates[dt] / 1e12,
                     "tflops_by_size": {str(n): r / 1e12 for n, r in by_n.items()}})
    parts = set(args.only.split(","))
    hidden = z["hidden"]
    if "planner" in parts:
        peers = {}  # PyTorch timed once per (env, batch, dtype), its figures on every variant's row
        for dt, un in variants:
            for env_name, (n, h) in planner_envs.items():
                bench_planner(env_name, n, h, z["plan_batches"], hidden, rates[dt], rows, dtype=dt,
                              unroll={"full": h, "fused": "fused"}.get(un) or int(un), peers=peers)
                write_json(out, {**result, "rows": rows})
    if "meta" in parts:
        bench_meta_step(z["meta_batch"], hidden, 32 if size != "tiny" else 4, 32 if size != "tiny" else 4, rows)
    if "iteration" in parts:
        preset, overrides = z["iteration"]
        bench_iteration("hc_disabled", preset, rows, **{**overrides, **iteration_overrides})
    if "physics" in parts:
        names = [n for n in args.physics_envs.split(",") if n]
        bench_physics(names, z["physics_batches"], z["physics_steps"], rows, after_file=args.physics_after,
                      out_fn=lambda: write_json(out, {**result, "rows": rows}))
    for r in rows:
        print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()}))
    write_json(out, {**result, "rows": rows})
    print(f"wrote {out}")


def write_json(path, result):
    """Write a result dict as JSON (creating folders); the benchmarks call it after each part."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
