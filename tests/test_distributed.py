"""One training run over two processes (jax.distributed, gloo collectives on loopback, one CPU device each)
against one process with two forced devices, from the same seed: the same iterations, one metrics file,
checkpoints that resume with two processes and with one (and a one-process checkpoint that goes on over two); a killed peer ends the other within the peer timeout,
and bad input (a batch the processes do not divide, configs that differ, an unreachable coordinator, a peer that
never starts) gets one line before anything compiles."""

import glob
import json
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

from gralb_jax import launch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PEER_TIMEOUT = 10
OVERRIDES = ["trainer.num_envs=4", "trainer.batch_size=8"]
TRAIN = [sys.executable, "-m", "gralb_jax.train", "--env", "hc_disabled", "--algo", "grbal", "--preset", "tiny",
         "--no-progress", "--no-eval"]
# The collectives sum partial gradients in another order than one process's two devices do.
RTOL = 1e-4


def _env(**extra):
    env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu", GRALB_JAX_PEER_TIMEOUT=str(PEER_TIMEOUT), **extra)
    for name in ("GRALB_JAX_CPU_DEVICES", "GRALB_JAX_COORDINATOR", "GRALB_JAX_NUM_PROCESSES", "GRALB_JAX_PROCESS_ID"):
        env.pop(name, None)
    return {**env, **extra}


def _launch(args, n=2, timeout=600):
    """`python -m gralb_jax.launch -n N -- <train> args`: (exit status, output)."""
    r = subprocess.run([sys.executable, "-m", "gralb_jax.launch", "-n", str(n), "--", *TRAIN, "--distributed", *args],
                       capture_output=True, text=True, cwd=ROOT, env=_env(), timeout=timeout)
    return r.returncode, r.stdout + r.stderr


def _rows(workdir):
    with open(os.path.join(workdir, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f]


def _params(workdir, step):
    from gralb_jax import checkpoint as ckpt

    _, meta = ckpt.read_meta(workdir, step)
    return meta["metrics"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """one: 3 iterations in one process on 2 devices. two: 2 iterations over 2 processes, then resumed to 3 by
    2 processes; two_then_one: the same 2-iteration checkpoint resumed to 3 by one process on one device;
    one_then_two: one's checkpoint resumed to 4 iterations over 2 processes."""
    tmp = tmp_path_factory.mktemp("distributed")
    one, two, two_then_one = (str(tmp / n) for n in ("one", "two", "two_then_one"))
    r = subprocess.run([*TRAIN, "--workdir", one, *OVERRIDES, "trainer.num_iterations=3"], capture_output=True,
                       text=True, cwd=ROOT, env=_env(GRALB_JAX_CPU_DEVICES="2"), timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    code, out = _launch(["--workdir", two, *OVERRIDES, "trainer.num_iterations=2"])
    assert code == 0, out[-3000:]
    shutil.copytree(two, two_then_one)
    # the resume as on two hosts: every process told the coordinator, the count and its id on its command line
    port = launch.free_port()
    procs = [subprocess.Popen([*TRAIN, "--distributed", "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
                               "--process-id", str(i), "--workdir", two, "--resume", *OVERRIDES,
                               "trainer.num_iterations=3"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True, cwd=ROOT, env=_env()) for i in range(2)]
    codes, outs = launch.wait(procs, grace_s=120)
    assert codes == [0, 0], outs
    resumed = outs[0]
    r = subprocess.run([*TRAIN, "--workdir", two_then_one, "--resume", *OVERRIDES, "trainer.num_iterations=3"],
                       capture_output=True, text=True, cwd=ROOT, env=_env(), timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    one_then_two = str(tmp / "one_then_two")
    shutil.copytree(one, one_then_two)
    code, out2 = _launch(["--workdir", one_then_two, "--resume", *OVERRIDES, "trainer.num_iterations=4"])
    assert code == 0, out2[-3000:]
    return {"one": one, "two": two, "two_then_one": two_then_one, "one_then_two": one_then_two, "out": out,
            "resumed": resumed}


def test_two_processes_train_as_one_process_with_two_devices(runs):
    one, two = _rows(runs["one"]), _rows(runs["two"])
    assert [r["iteration"] for r in two] == [0, 1, 2]
    for a, b in zip(one, two, strict=True):
        for key in ("return", "train_loss_pre", "train_loss_post", "collect_err_pre", "psi_mean"):
            np.testing.assert_allclose(b[key], a[key], rtol=RTOL, atol=1e-6, err_msg=f"{key} at {a['iteration']}")
    # process 0 alone writes the console, the metrics and TensorBoard (one event file per training call)
    assert "[0] iteration" in runs["out"] and "[1] iteration" not in runs["out"]
    assert "2 processes" in runs["out"]
    assert len(glob.glob(os.path.join(runs["two"], "tb", "events.*"))) == 2
    assert not glob.glob(os.path.join(runs["two"], "*.jsonl.*"))


def test_checkpoints_resume_with_two_processes_and_with_one(runs):
    """The checkpoint after 3 iterations is the same whether the third ran on 2 processes, on 1 process with 2
    devices from the start, or on 1 process with 1 device from the 2-process checkpoint."""
    import jax

    from gralb_jax import checkpoint as ckpt
    from gralb_jax import experiment

    sums = {}
    for name in ("one", "two", "two_then_one"):
        assert ckpt.verify(runs[name], 3)
        _, state = experiment.load(runs[name])
        sums[name] = [float(np.asarray(x, np.float64).sum()) for x in jax.tree.leaves((state.params, state.data.obs))]
    np.testing.assert_allclose(sums["two"], sums["one"], rtol=RTOL)
    np.testing.assert_allclose(sums["two_then_one"], sums["one"], rtol=RTOL)
    assert [r["iteration"] for r in _rows(runs["two_then_one"])] == [0, 1, 2]
    # and a one-process checkpoint goes on over two processes
    rows = _rows(runs["one_then_two"])
    assert [r["iteration"] for r in rows] == [0, 1, 2, 3] and ckpt.verify(runs["one_then_two"], 4)
    assert rows[:3] == _rows(runs["one"]) and np.isfinite(rows[3]["train_loss_post"]).all()


def test_a_killed_peer_ends_the_other_within_the_peer_timeout(tmp_path):
    wd = str(tmp_path / "run")
    procs = launch.start([*TRAIN, "--distributed", "--workdir", wd, *OVERRIDES, "trainer.num_iterations=1000"], 2,
                         env=_env(), cwd=ROOT)
    try:
        t0 = time.monotonic()
        path = os.path.join(wd, "metrics.jsonl")
        while not (os.path.exists(path) and open(path).read().count("\n") >= 2):
            assert time.monotonic() - t0 < 500 and procs[0].poll() is None, "the run did not start"
            time.sleep(0.2)
        procs[1].kill()
        killed = time.monotonic()
        codes, outs = launch.wait(procs, grace_s=120)
        ended = time.monotonic() - killed
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    assert codes[0] == 3 and codes[1] == -9, codes
    assert ended < PEER_TIMEOUT + 10, ended
    errors = [line for line in outs[0].splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "process 1 of 2" in errors[0] and "--resume" in errors[0], outs[0][-2000:]
    from gralb_jax import checkpoint as ckpt

    steps = ckpt.all_steps(wd)
    assert steps and ckpt.verify(wd, max(steps))
    assert launch.summary(codes) == [f"error: process 1 of 2 was ended by SIGKILL; {launch.distributed.RESUME_ADVICE}"]


@pytest.mark.parametrize("case", ["indivisible", "configs_differ", "unreachable", "peer_never_starts"])
def test_bad_input_gets_one_line_before_anything_compiles(tmp_path, case):
    wd = str(tmp_path / "run")
    if case == "indivisible":
        code, out = _launch(["--workdir", wd, "trainer.num_envs=3", "trainer.batch_size=8"])
        want = ["num_envs=3 must be divisible by the number of devices (2, 2 processes x 1)"] * 2
    elif case == "configs_differ":
        script = ("import os, sys; from gralb_jax import runtime, train; "
                  "runtime.run_cli(lambda: train.main(sys.argv[1:] + ['seed=' + os.environ['GRALB_JAX_PROCESS_ID']]))")
        r = subprocess.run([sys.executable, "-m", "gralb_jax.launch", "-n", "2", "--", sys.executable, "-c", script,
                            *TRAIN[3:], "--distributed", "--workdir", wd, *OVERRIDES], capture_output=True, text=True,
                           cwd=ROOT, env=_env(), timeout=300)
        code, out = r.returncode, r.stdout + r.stderr
        want = ["process 1's config differs from process 0's"] * 2
    else:
        pid = 1 if case == "unreachable" else 0
        r = subprocess.run([*TRAIN, "--distributed", "--coordinator", f"127.0.0.1:{launch.free_port()}",
                            "--num-processes", "2", "--process-id", str(pid), "--join-timeout", "4", "--workdir", wd],
                           capture_output=True, text=True, cwd=ROOT, env=_env(), timeout=120)
        code, out = r.returncode, r.stdout + r.stderr
        want = ["process 1 of 2 could not reach the coordinator" if pid else "process(es) [1] did not join within 4 s"]
    errors = [line for line in out.splitlines() if "error:" in line]
    assert code == 2, out[-3000:]
    assert len(errors) == len(want), out[-3000:]
    for w in want:
        assert any(w in e for e in errors), (w, errors)
    assert "iteration" not in out and not glob.glob(os.path.join(wd, "checkpoints", "*"))


def test_weak_scaling_speedups_over_processes_closed_form():
    """benchmarks.scaling's speed-ups over the reference row: 2 devices doing twice the work in 1.25x the time
    are 1.6x, efficiency 0.8; the launcher names a process jax's runtime aborted."""
    from benchmarks.scaling import add_speedups, table

    ref = {"env": "hc", "devices": 1, "processes": 1, "iteration_s": 1.0, "env_steps_per_s": 100.0,
           "windows_per_s": 50.0, "num_envs": 2, "batch_size": 8, "collect_s": 0.6, "meta_train_s": 0.4}
    row = {**ref, "devices": 2, "processes": 2, "iteration_s": 1.25, "env_steps_per_s": 160.0, "windows_per_s": 90.0}
    add_speedups(row, ref)
    assert row["speedup_iteration"] == pytest.approx(1.6) and row["efficiency_iteration"] == pytest.approx(0.8)
    assert row["speedup_collect"] == pytest.approx(1.6) and row["efficiency_meta_train"] == pytest.approx(0.9)
    assert "| hc | 2 | 2 |" in table([ref, row])
    assert launch.summary([0, -6]) == [f"error: process 1 of 2 was aborted by jax's distributed runtime (SIGABRT); "
                                       f"{launch.distributed.RESUME_ADVICE}"]
