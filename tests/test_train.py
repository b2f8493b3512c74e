"""Algorithm 1 and the entry points: no recompilation across iterations, checkpoint round trip,
resume after a stop, train-then-eval through the CLI, and one-line errors for bad input."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gralb_jax import experiment, planners, runtime
from gralb_jax.configs import get_config
from gralb_jax.driver import signature, train, training_programs
from gralb_jax.errors import GralbError
from gralb_jax.programs import Program

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def seed0(tree):
    """The first seed's slice of a tree with the leading seed axis."""
    return jax.tree.map(lambda x: x[0], tree)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    cfg = get_config("hc_disabled", "grbal", "tiny")
    workdir = str(tmp_path_factory.mktemp("run"))
    state, history, _ = train(cfg, workdir, progress=False)
    return cfg, workdir, state, history


def test_iteration_compiles_once(hc, monkeypatch):
    """The driver's iteration program, compiled once, takes the state it returns: each iteration's state has the
    types of the one before (a compiled program refuses other types), and a second run of the config in the
    process reuses the program (`SeedBatch.shared`)."""
    cfg = get_config("hc_disabled", "mb", "tiny", **{"trainer.num_iterations": 3})
    exp = experiment.build(cfg)
    state = exp.trainer.init(experiment.init_keys(cfg))
    program = training_programs(exp, state)["iteration"][0]
    sizes = []
    for _ in range(3):
        before = state
        state, m = program(state)
        assert signature(state) == signature(before)  # what the compiled program takes
        sizes.append(int(m["data_size"][0]))
    assert sizes == [cfg.trainer.num_envs * cfg.trainer.episode_length * (i + 1) for i in range(3)]
    assert state.iteration.tolist() == [3]
    again = experiment.build(cfg.replace(seed=5))
    assert training_programs(again, again.trainer.init(experiment.init_keys(again.cfg)))["iteration"][0] is program
    assert training_programs(experiment.build(cfg, reuse=False), state)["iteration"][0] is not program
    # a trainer whose method has been replaced since (a monkeypatch, a reload) is built anew
    from gralb_jax.algorithms.model_based.meta_train import MetaTrainer

    original = MetaTrainer.iteration
    monkeypatch.setattr(MetaTrainer, "iteration", lambda self, s: original(self, s))
    assert experiment.build(cfg).trainer is not again.trainer


def test_gpu_compile_options_compile_and_change_no_result(hc, monkeypatch):
    """The GPU compile options (`cuda_graph_loops`, an autotune level) are compile options only: XLA accepts them
    here and a meta-training step gives the same state as without them; the CPU's programs get none."""
    cfg = get_config("hc_disabled", "mb", "tiny", **{"trainer.num_iterations": 3})  # test_iteration_compiles_once's
    on = cfg.replace(**{"execution.cuda_graph_loops": True})
    assert experiment.compiler_options(on) == {} == runtime.compiler_options(True, backend="cpu")
    monkeypatch.delenv("GRALB_JAX_GPU_AUTOTUNE", raising=False)
    assert runtime.compiler_options(False, backend="gpu") == {}  # XLA's own autotuning unless asked
    monkeypatch.setenv("GRALB_JAX_GPU_AUTOTUNE", "0")
    gpu = runtime.compiler_options(True, backend="gpu")
    assert "WHILE" in gpu["xla_gpu_enable_command_buffer"].split(",") and gpu["xla_gpu_autotune_level"] == 0
    monkeypatch.setenv("GRALB_JAX_GPU_AUTOTUNE", "xla")
    assert runtime.compiler_options(False, backend="gpu") == {}
    monkeypatch.setenv("GRALB_JAX_GPU_AUTOTUNE", "2")
    assert runtime.compiler_options(False, backend="gpu") == {"xla_gpu_autotune_level": 2}
    monkeypatch.setenv("GRALB_JAX_GPU_AUTOTUNE", "high")
    with pytest.raises(GralbError, match="GRALB_JAX_GPU_AUTOTUNE='high'"):
        runtime.compiler_options(False, backend="gpu")
    monkeypatch.delenv("GRALB_JAX_GPU_AUTOTUNE")
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", "") + " --xla_gpu_autotune_level=3")
    assert runtime.compiler_options(False, backend="gpu") == {}  # the user's flag is left to rule
    exp = experiment.build(cfg)
    state = exp.trainer.init(experiment.init_keys(cfg))
    # an iteration's data from the driver's program (shared with test_iteration_compiles_once); then its
    # meta-training compiled with gpu's options and without (the physics-free part: a short compile), each
    # donating its argument
    state, _ = training_programs(exp, state)["iteration"][0](state)
    with_gpu = Program(exp.trainer.meta_train, gpu, donate_argnums=0)(jax.tree.map(jnp.copy, state))
    plain = Program(exp.trainer.meta_train, donate_argnums=0)(state)
    assert int(plain[1]["train_steps"][0]) > 0  # the step trained on data
    jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)), plain, with_gpu)


def test_train_chunk_runs_the_same_steps(hc):
    """Meta-training in trips of train_chunk steps plus a remainder gives the unchunked result."""
    cfg = get_config("hc_disabled", "grbal", "tiny", **{"trainer.num_iterations": 2, "trainer.epochs": 7})
    trainer = experiment.build(cfg).trainer
    state, _ = jax.jit(trainer.collect)(trainer.init(jax.random.PRNGKey(0)[None]))
    results = {}
    for k in (1, 3):
        chunked = experiment.build(cfg.replace(**{"trainer.train_chunk": k})).trainer
        results[k] = jax.jit(chunked.meta_train)(state)
    steps = int(results[1][1]["train_steps"][0])
    assert steps % 3 != 0 and steps > 3, steps  # both the chunks and the remainder run
    assert float(results[1][1]["train_loss_pre"][0]) > 0  # the steps did run
    assert int(results[3][1]["train_steps"][0]) == steps
    jax.tree.map(lambda a, b: np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7),
                 results[1], results[3])
    with pytest.raises(GralbError, match="train_chunk"):
        get_config("hc_disabled", "grbal", "tiny", **{"trainer.train_chunk": 0})


def test_training_metrics_and_files(trained):
    cfg, workdir, state, history = trained
    assert [h["iteration"] for h in history] == list(range(cfg.trainer.num_iterations))
    for key in ("return", "train_loss_pre", "train_loss_post", "data_size", "collect_err_post",
                "collect_err_pre_median", "collect_err_post_median"):
        assert np.isfinite(history[-1][key]).all() and len(history[-1][key]) == 1  # a list over the one seed
    assert np.isfinite(history[-1]["iteration_s"])
    assert "compile_s" in history[0] and history[0]["seeds"] == [cfg.seed]
    lines = open(os.path.join(workdir, "metrics.jsonl")).read().splitlines()
    assert len(lines) == cfg.trainer.num_iterations and json.loads(lines[0])["iteration"] == 0
    assert any(f.startswith("events") for f in os.listdir(os.path.join(workdir, "tb")))
    assert history[0]["explore"] == [1.0] and history[1]["explore"] == [0.0]


def test_checkpoint_round_trip_gives_identical_actions(trained):
    cfg, workdir, state, _ = trained
    exp, restored = experiment.load(workdir)
    env, learner = exp.env, exp.learner
    assert exp.cfg == cfg
    pcfg = cfg.planner
    obs = jax.random.normal(jax.random.PRNGKey(0), (env.observation_size,))

    def act(params, norm):
        adapted = learner.unadapted(params)
        fn = lambda c, o, a: learner.predict(adapted.theta, norm, c, o, a)
        return planners.plan(jax.random.PRNGKey(1), pcfg, fn, env.reward, obs, adapted.carry,
                             planners.init_plan(pcfg, env.action_size))[0]

    state, restored = seed0(state), seed0(restored)
    np.testing.assert_array_equal(np.asarray(act(state.params, state.norm)), np.asarray(act(restored.params, restored.norm)))
    assert int(restored.data.num_paths) == int(state.data.num_paths)


def test_resume_after_stop_equals_uninterrupted(trained, tmp_path):
    cfg, _, state, _ = trained
    workdir = str(tmp_path / "resumed")
    train(cfg, workdir, progress=False, stop_after=1)
    with pytest.raises(GralbError, match="already holds checkpoints"):
        train(cfg, workdir, progress=False)
    resumed, history, _ = train(cfg, workdir, resume=True, progress=False)
    assert [h["iteration"] for h in history] == [1]
    jax.tree.map(lambda a, b: np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6),
                 resumed.params, state.params)


def test_resume_with_more_iterations_grows_the_dataset(trained, tmp_path):
    """A finished 2-iteration run resumed with trainer.num_iterations=3 continues as a 3-iteration run from the
    start would: the dataset is grown to the new capacity with the stored paths kept."""
    cfg, workdir_2, _, _ = trained
    import shutil

    workdir = str(tmp_path / "extended")
    shutil.copytree(workdir_2, workdir)
    cfg3 = cfg.replace(**{"trainer.num_iterations": 3})
    extended, history, _ = train(cfg3, workdir, resume=True, progress=False)
    assert [h["iteration"] for h in history] == [2]
    straight, _, _ = train(cfg3, str(tmp_path / "straight"), progress=False)
    assert seed0(extended.data).capacity == seed0(straight.data).capacity == 3 * cfg.trainer.num_envs
    assert extended.data.num_paths.tolist() == straight.data.num_paths.tolist() == [3 * cfg.trainer.num_envs]
    jax.tree.map(lambda x, y: np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-5),
                 extended.params, straight.params)
    # Two compiled programs (capacity 2 x and 3 x num_envs): physics rollouts agree to float noise.
    np.testing.assert_allclose(np.asarray(extended.data.obs), np.asarray(straight.data.obs), rtol=1e-3, atol=2e-4)
    with pytest.raises(GralbError, match="already run 3 iterations"):
        train(cfg, workdir, resume=True, progress=False)


def _cli(*args):
    env = dict(os.environ, PYTHONPATH=ROOT)
    return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, cwd=ROOT, env=env, timeout=600)


def test_cli_train_then_eval(tmp_path):
    wd = str(tmp_path / "cli")
    r = _cli("gralb_jax.train", "--env", "hc_disabled", "--algo", "mb", "--preset", "tiny", "--workdir", wd,
             "--no-progress", "eval.tasks=a")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "evaluation: env=hc_disabled algo=mb" in r.stdout and "(a)" in r.stdout
    # The iterations as a compact table (the full rows are in metrics.jsonl), not JSON on the console.
    lines = r.stdout.splitlines()
    head = next(i for i, ln in enumerate(lines) if ln.split()[:3] == ["iteration", "return", "loss"])
    rows = [json.loads(ln) for ln in open(os.path.join(wd, "metrics.jsonl"))]
    for row, ln in zip(rows, lines[head + 1:head + 1 + len(rows)], strict=True):
        assert ln.split()[:2] == [str(row["iteration"]), f"{row['return'][0]:.1f}"]
    assert not any(ln.startswith("{") for ln in lines)
    assert all(len(ln) < 120 for ln in lines[head:head + 1 + len(rows)])  # a row is a line, not 1,700 characters
    r = _cli("gralb_jax.eval", "--checkpoint", wd, "--tasks", "b,c", "--episodes", "2", "--algo", "mbde", "planner.kind=rs")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "(b)" in r.stdout and "(c)" in r.stdout and "algo=mbde" in r.stdout
    out = json.load(open(os.path.join(wd, "eval_mbde.json")))
    assert out["seeds"] == [0]
    res, = out["results"]
    assert set(k for k in res if not k.startswith("_")) == {"b", "c"} and res["b"]["episodes"] == 2


def _one_line_error(r, pattern):
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and pattern in lines[0], r.stderr[-2000:]


def _main(module, argv, capsys):
    """Run an entry point's main as `python -m module` does (runtime.run_cli), in this process."""
    import importlib
    import types

    from gralb_jax.runtime import run_cli

    with pytest.raises(SystemExit) as e:
        run_cli(lambda: importlib.import_module(module).main(argv))
    return types.SimpleNamespace(returncode=e.value.code, stderr=capsys.readouterr().err)


def test_bad_inputs_give_one_line_errors(trained, tmp_path, capsys):
    _, workdir, _, _ = trained
    # One through a real process (what a user runs); the rest in this process, through the same run_cli.
    _one_line_error(_cli("gralb_jax.train", "--env", "hc_disabld", "--preset", "tiny"), "unknown env 'hc_disabld'")
    train_, eval_ = (lambda *a: _main("gralb_jax.train", list(a), capsys)), (lambda *a: _main("gralb_jax.eval", list(a), capsys))
    _one_line_error(train_("--algo", "grball", "--preset", "tiny"), "unknown algorithm 'grball'")
    _one_line_error(train_("--preset", "tiny", "trainer.lerning_rate=1"), "unknown config field 'trainer.lerning_rate'")
    _one_line_error(train_("--preset", "tiny", "trainer.epochs=many"), "expects an integer")
    _one_line_error(train_("--preset", "tiny", "learner.model_dtype=float16"),
                    "learner.model_dtype=float16 is for evaluation and planning")
    _one_line_error(eval_("--checkpoint", str(tmp_path / "nope")), "does not exist")
    _one_line_error(eval_("--checkpoint", workdir, "--tasks", "a,q"), "unknown test task 'q'")
    _one_line_error(eval_("--checkpoint", workdir, "learner.hidden_sizes=8"), "eval cannot override")
    # Output paths are checked before the evaluation runs (it would otherwise be lost at the end).
    _one_line_error(eval_("--checkpoint", workdir, "--out", str(tmp_path / "missing" / "x.json")), "does not exist")
    _one_line_error(eval_("--checkpoint", workdir, "--out", str(tmp_path)), "is a folder; name a file")
    # A corrupt checkpoint: garbage over the saved metadata and state files.
    bad = tmp_path / "corrupt"
    import shutil

    shutil.copytree(workdir, bad)
    step = max(int(d) for d in os.listdir(bad / "checkpoints") if d.isdigit())
    for root, _, files in os.walk(bad / "checkpoints" / str(step)):
        for f in files:
            with open(os.path.join(root, f), "wb") as fh:
                fh.write(b"\x00garbage\xff" * 3)
    _one_line_error(eval_("--checkpoint", str(bad)), "corrupt checkpoint")


def test_every_env_algo_preset_has_a_valid_config():
    """Every env x algorithm x preset resolves to a validated config (the CLI's first step)."""
    from gralb_jax.configs import ALGOS, ENVS, MODEL_FREE, OFFLINE_ENVS, PRESETS

    for env in ENVS:
        for algo in ALGOS:
            for preset in PRESETS:
                if algo in MODEL_FREE and env in OFFLINE_ENVS:
                    continue  # a policy learns by acting: tests/test_model_free.py checks the error
                cfg = get_config(env, algo, preset)
                assert cfg.trainer.num_iterations >= 1
                if algo not in MODEL_FREE:
                    assert cfg.trainer.episode_length > cfg.learner.M + cfg.learner.K
                if env in OFFLINE_ENVS:
                    assert cfg.data.dataset and cfg.planner.kind == cfg.train_planner.kind == "rs"
    paper = get_config("hc_slope", "grbal", "paper")
    assert (paper.learner.M, paper.learner.K, paper.planner.num_samples) == (32, 32, 2500)  # Table 3
    # Table 3's batch of 500 targets: MB's are single transitions, GrBAL's windows of K = 32 targets each.
    assert paper.trainer.batch_size == 16 and get_config("hc_slope", "mb", "paper").trainer.batch_size == 500
    assert get_config("ant_crippled", "grbal", "paper").trainer.batch_size == 50  # 500 / K = 10
    assert get_config("ant_crippled", "grbal", "paper", **{"trainer.batch_size": 7}).trainer.batch_size == 7  # overrides are windows
    arm = get_config("arm_force", "mb", "paper")
    assert (arm.trainer.batch_size, arm.trainer.epochs) == (10000, 70)  # Table 5


def test_no_algorithm_starts_from_a_weakly_typed_leaf():
    """A checkpoint restores every leaf as a typed array, so a fresh state with a weakly typed leaf (a Python
    scalar) lowers to another program than its restored copy, and a resumed run would compile again."""
    from gralb_jax.configs import ALGOS

    for algo in ALGOS:
        cfg = get_config("hc_disabled", algo, "tiny")
        shapes = jax.eval_shape(experiment.build(cfg).trainer.init, experiment.init_keys(cfg))
        weak = [jax.tree_util.keystr(p) for p, x in jax.tree_util.tree_leaves_with_path(shapes) if x.weak_type]
        assert not weak, (algo, weak)


def test_precision_study_on_a_checkpoint(trained):
    """benchmarks.precision on a trained checkpoint: the reference deviates from itself by 0, the
    bf16 model by a small non-zero amount, and its losses stay close to float32's; the fp16 model
    (3 more mantissa bits) deviates less than the bf16 one, and both plan finite returns."""
    from benchmarks import precision

    _, workdir, _, _ = trained
    res = precision.study(workdir, ["highest", "bf16", "fp16"], windows=64, tasks="a", episodes=1)
    ref, bf, fp = res["rows"]
    assert ref["pred_dev_max"] == 0.0 and 0 < bf["pred_dev_mean"] < 0.05
    assert abs(bf["loss_post"] - ref["loss_post"]) < 0.05 * ref["loss_post"] + 1e-3
    assert 0 < fp["pred_dev_mean"] < bf["pred_dev_mean"] / 2
    for row in (bf, fp):
        assert set(row["returns"]) == {"a"} and np.isfinite(row["returns"]["a"])


def test_per_part_returns_on_a_checkpoint(trained):
    """experiments/per_part.py: one return per disabled joint, finite, and differing between joints
    (each task really disables its joint)."""
    sys.path.insert(0, os.path.join(ROOT, "experiments"))
    import per_part

    _, workdir, _, _ = trained
    res = per_part.per_part(workdir, episodes=1, seed=0, test_planner=False)
    assert list(res) == [f"joint {j}" for j in range(6)]
    rets = np.array([v["return_mean"] for v in res.values()])
    assert np.all(np.isfinite(rets)) and len(set(np.round(rets, 6))) > 1


def test_masked_error_stats_against_numpy():
    """Collection / evaluation error statistics skip masked entries; one outlier moves the mean, not the median."""
    from gralb_jax.algorithms.model_based.online import masked_mean_median

    e = np.array([[1.0, 2.0, 1e9, 7.0], [3.0, 4.0, 5.0, -1.0]], np.float32)
    w = np.array([[1, 1, 1, 0], [0, 1, 1, 0]], np.float32)
    mean, median = masked_mean_median(e, w)
    kept = e[w > 0]  # 1, 2, 1e9, 4, 5
    np.testing.assert_allclose(float(mean), kept.mean(), rtol=1e-6)
    assert float(median) == 4.0
    mean0, median0 = masked_mean_median(e, np.zeros_like(w))
    assert float(mean0) == 0.0 and np.isnan(float(median0))


def test_compiling_ahead_gives_the_same_run_and_a_compiled_evaluation(trained, tmp_path):
    """compile_ahead (the default off the CPU): the training programs side by side (split timing: two of them)
    and the evaluation while training runs: the same parameters as compiled one after the other, and an
    evaluation that runs from the program compiled on the other thread."""
    cfg, _, state, _ = trained
    keys = experiment.init_keys(cfg, offset=1)
    made = {}

    def precompile(exp, st):
        made["fn"] = experiment.make_evaluator(exp, ["a"], 1, 24)
        return [made["fn"].precompile(keys, st)]

    split = cfg.replace(**{"execution.split_timing": True})
    ahead, history, _ = train(split, str(tmp_path / "ahead"), progress=False, precompile=precompile, compile_ahead=True)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6),
                 ahead.params, state.params)
    assert {"compile_collect_s", "compile_train_s", "compile_wall_s"} <= set(history[0])
    res = made["fn"](keys, ahead)
    assert np.isfinite(res[0]["a"]["return_mean"])
