"""Faults: a real training process stopped at every point of its save loses neither a metrics row nor a
checkpoint's consistency; a damaged or non-finite checkpoint is refused by name and resume falls back to an
older one; a diverged simulation's path stays out of the dataset."""

import json
import os
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gralb_jax import checkpoint as ckpt
from gralb_jax import dataset as ds_lib
from gralb_jax import experiment
from gralb_jax.algorithms.model_based import meta_train
from gralb_jax.configs import Config, get_config
from gralb_jax.driver import train
from gralb_jax.errors import GralbError
from gralb_jax.numerics import all_finite
from gralb_jax.robot.__main__ import load_policy

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ARGS = ["--env", "hc_disabled", "--algo", "mb", "--preset", "tiny", "--no-eval", "--no-progress", "trainer.num_iterations=3"]


def _train_cli(workdir, *extra, fault=None):
    """`python -m gralb_jax.train`, or with fault="ITERATION:POINT" the same stopped there (fault_train.py)."""
    env = dict(os.environ, PYTHONPATH=ROOT)
    cmd = [os.path.join(ROOT, "tests", "fault_train.py"), fault] if fault else ["-m", "gralb_jax.train"]
    return subprocess.run([sys.executable, *cmd, *ARGS, "--workdir", workdir, *extra],
                          capture_output=True, text=True, cwd=ROOT, env=env, timeout=600)


def _train_here(workdir, *extra):
    """`python -m gralb_jax.train` run in this process (the same main), for the runs no fault stops."""
    from gralb_jax import train as train_cli

    train_cli.main([*ARGS, "--workdir", workdir, *extra])


def _rows(workdir):
    return [json.loads(line) for line in open(os.path.join(workdir, "metrics.jsonl"))]


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    wd = str(tmp_path_factory.mktemp("straight"))
    _train_here(wd)
    return wd


@pytest.mark.parametrize("point", ["before_save", "after_commit", "mid_row", "after_row"])
def test_a_stop_at_any_point_of_the_save_loses_nothing(point, straight, tmp_path):
    wd = str(tmp_path / point)
    r = _train_cli(wd, fault=f"1:{point}")
    assert r.returncode == 137, (r.returncode, r.stderr[-2000:])
    _train_here(wd, "--resume")
    rows = _rows(wd)
    assert [row["iteration"] for row in rows] == [0, 1, 2], [row["iteration"] for row in rows]
    assert all(np.isfinite(row["train_loss_post"]) for row in rows)
    got, want = (experiment.load(d)[1].params for d in (wd, straight))
    jax.tree.map(lambda a, b: np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6), got, want)


@pytest.mark.parametrize("fault,what", [
    ("1:full_save", "could not write the checkpoint of iteration 2"),
    ("1:full_row", "could not write iteration 1's row"),
])
def test_a_full_disk_ends_in_one_error_and_resume_loses_nothing(fault, what, straight, tmp_path):
    wd = str(tmp_path / "full")
    r = _train_cli(wd, fault=fault)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and "Traceback" not in r.stderr and lines[-1].startswith(f"error: {what}"), r.stderr[-2000:]
    assert len(lines) == 1, lines
    _train_here(wd, "--resume")
    assert not [n for n in os.listdir(os.path.join(wd, "checkpoints")) if "tmp" in n]  # nothing half-written left
    assert [row["iteration"] for row in _rows(wd)] == [0, 1, 2]
    got, want = (experiment.load(d)[1].params for d in (wd, straight))
    jax.tree.map(lambda a, b: np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6), got, want)


def _flip_bytes(path, n=400):
    data = bytearray(open(path, "rb").read())
    for i in np.random.default_rng(0).choice(len(data), size=min(n, len(data)), replace=False):
        data[i] ^= 0xFF
    open(path, "wb").write(bytes(data))


def test_a_damaged_checkpoint_is_refused_and_resume_falls_back(straight, tmp_path, capsys):
    wd = str(tmp_path / "damaged")
    shutil.copytree(straight, wd)
    step_dir = os.path.join(wd, "checkpoints", "3")
    data_files = [os.path.join(root, f) for root, _, files in os.walk(os.path.join(step_dir, "state")) for f in files
                  if os.path.getsize(os.path.join(root, f)) > 1000]
    _flip_bytes(max(data_files, key=os.path.getsize))
    with pytest.raises(GralbError, match=r"corrupt checkpoint: .*checkpoints/3/state/.* fails its checksum"):
        experiment.load(wd)
    cfg = get_config("hc_disabled", "mb", "tiny", **{"trainer.num_iterations": 3})
    state, history, _ = train(cfg, wd, resume=True, progress=False)
    err = capsys.readouterr().err
    assert "fails its checksum; trying an older checkpoint" in err and "the newest that passes its checks" in err
    assert [h["iteration"] for h in history] == [2]
    assert [row["iteration"] for row in _rows(wd)] == [0, 1, 2]
    want = experiment.load(straight)[1].params
    jax.tree.map(lambda a, b: np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6),
                 state.params, want)


def test_a_non_finite_checkpoint_is_refused(straight, tmp_path):
    wd = str(tmp_path / "nan")
    shutil.copytree(straight, wd)
    exp, state = experiment.load(wd)
    poisoned = state.replace(params=jax.tree.map(lambda x: x.at[0].set(jnp.nan), state.params))
    mngr = ckpt.manager(wd, max_to_keep=5)
    _, meta = ckpt.read_meta(wd)
    ckpt.save(mngr, 4, poisoned, meta["config"], {"metrics": meta["metrics"]})  # valid checksums, NaN inside
    with pytest.raises(GralbError, match="checkpoints/4: .*params.* holds non-finite values"):
        experiment.load(wd)


def test_all_finite_finds_a_non_finite_element_in_any_leaf():
    tree = {"a": jnp.ones((2, 3)), "b": [jnp.zeros(4), jnp.arange(3)], "c": jnp.zeros((0,))}
    assert bool(all_finite(tree)) and bool(all_finite({}))
    for bad in (jnp.nan, jnp.inf, -jnp.inf):
        assert not bool(all_finite({**tree, "b": [jnp.zeros(4).at[3].set(bad), jnp.arange(3)]}))


def test_non_finite_parameters_end_training_before_their_checkpoint(straight, tmp_path, monkeypatch):
    """An iteration whose parameters come out non-finite is refused by the driver with a one-line error, and
    the newest checkpoint stays the last finite one."""
    wd = str(tmp_path / "diverge")
    shutil.copytree(straight, wd)
    _, meta = ckpt.read_meta(wd)
    cfg = Config.from_dict(meta["config"]).replace(**{"trainer.num_iterations": 4})
    iteration = meta_train.MetaTrainer.iteration

    def diverging(self, state):
        state, metrics = iteration(self, state)
        state = state.replace(params=jax.tree.map(lambda x: x * jnp.nan, state.params))
        return state, {**metrics, "params_finite": all_finite(state.params).astype(jnp.float32)}

    monkeypatch.setattr(meta_train.MetaTrainer, "iteration", diverging)
    with pytest.raises(GralbError, match="iteration 3 produced non-finite parameters: not checkpointed"):
        train(cfg, wd, resume=True, progress=False)
    assert ckpt.all_steps(wd)[-1] == 3
    assert len(_rows(wd)) == 3


def test_a_diverged_path_stays_out_of_the_dataset():
    ds = ds_lib.Dataset.create(4, 5, 3, 2)
    obs = jnp.zeros((3, 5, 3)).at[1, 2, 0].set(1e173).at[2, 4, 1].set(jnp.nan)
    act = jnp.zeros((3, 5, 2))
    out = ds_lib.add_paths(ds, obs, act, obs + 0.1)
    assert int(out.num_paths) == 1
    np.testing.assert_array_equal(np.asarray(ds_lib.finite_paths(obs, act, obs)), [True, False, False])


def test_a_bridge_refuses_a_checkpoint_of_another_env(straight):
    with pytest.raises(GralbError, match="trained on hc_disabled; the bridge runs millirobot checkpoints"):
        load_policy(straight)
    # The command line: one error line, and no traceback of a checkpoint reader left open at exit.
    r = subprocess.run([sys.executable, "-m", "gralb_jax.robot", "bridge", "--robot", "udp://127.0.0.1:9",
                        "--checkpoint", straight], capture_output=True, text=True, cwd=ROOT, timeout=300,
                       env=dict(os.environ, PYTHONPATH=ROOT))
    assert r.returncode == 2 and r.stderr.strip().splitlines()[-1].startswith("error: "), r.stderr[-2000:]
    assert "Traceback" not in r.stderr and "Event loop is closed" not in r.stderr, r.stderr[-2000:]


def test_a_malformed_dataset_schema_is_refused(tmp_path):
    from gralb_jax.envs import millirobot as mr

    mr.write_episode(str(tmp_path), 0, np.zeros((31, 24), np.float32), np.zeros((30, 2), np.float32), "carpet")
    schema = tmp_path / "schema.json"
    for text, pattern in (("{not json", "not valid JSON"), ('{"setpoint_limits": "fast"}', "setpoint_limits"),
                          ("[1, 2]", "schema")):
        schema.write_text(text)
        with pytest.raises(GralbError, match=pattern):
            mr.read_dataset(str(tmp_path), 10)



def test_a_failed_save_ends_in_its_one_line_every_time(tmp_path):
    """A checkpoint save under a 1 KB file-size limit (tests/fault_save.py), ten processes in a row: each ends with
    exactly the one error line, none with the writer threads' tracebacks (before the fix, 5 of 10 printed them)."""
    env = dict(os.environ, PYTHONPATH=ROOT)
    for i in range(10):
        r = subprocess.run([sys.executable, os.path.join(ROOT, "tests", "fault_save.py"), str(tmp_path / f"w{i}")],
                           capture_output=True, text=True, cwd=ROOT, env=env, timeout=300)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1, (i, r.returncode, r.stderr[-2000:])
        assert lines[0].startswith("error: could not write the checkpoint of iteration 1") and \
            "run again without --resume" in lines[0], lines[0]
