"""One training run over two processes (jax.distributed, gloo collectives on loopback, one CPU device each)
against one process with two forced devices, from the same seed: the same iterations, one metrics file,
checkpoints that resume with two processes and with one, either way; a killed peer ends the other within the peer timeout,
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
ARGS = [*OVERRIDES, "trainer.num_iterations=3"]  # every training run here: one set of shapes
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


def _stopped_after_two(src: str, dst: str) -> str:
    """A copy of a 3-iteration run as if it had been stopped after iteration 2's checkpoint."""
    shutil.copytree(src, dst)
    shutil.rmtree(os.path.join(dst, "checkpoints", "3"))
    return dst


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """one: 3 iterations in one process on 2 devices; two: the same over 2 processes (gralb_jax.launch). Each
    stopped after 2 iterations is resumed to 3: two_then_one (a 2-process checkpoint) by one process on one
    device, one_then_two (a 1-process checkpoint) by 2 processes started as on two hosts. Every 2-process run has
    the same shapes, so process 0 compiles its programs once."""
    tmp = tmp_path_factory.mktemp("distributed")
    one, two = str(tmp / "one"), str(tmp / "two")
    r = subprocess.run([*TRAIN, "--workdir", one, *ARGS], capture_output=True, text=True, cwd=ROOT,
                       env=_env(GRALB_JAX_CPU_DEVICES="2"), timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    code, out = _launch(["--workdir", two, *ARGS])
    assert code == 0, out[-3000:]
    two_then_one = _stopped_after_two(two, str(tmp / "two_then_one"))
    r = subprocess.run([*TRAIN, "--workdir", two_then_one, "--resume", *ARGS], capture_output=True, text=True,
                       cwd=ROOT, env=_env(), timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    # as on two hosts: every process told the coordinator, the count and its id on its command line
    one_then_two = _stopped_after_two(one, str(tmp / "one_then_two"))
    port = launch.free_port()
    procs = [subprocess.Popen([*TRAIN, "--distributed", "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
                               "--process-id", str(i), "--workdir", one_then_two, "--resume", *ARGS],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT, env=_env())
             for i in range(2)]
    codes, outs = launch.wait(procs, grace_s=120)
    assert codes == [0, 0], outs
    return {"one": one, "two": two, "two_then_one": two_then_one, "one_then_two": one_then_two, "out": out}


def test_two_processes_train_as_one_process_with_two_devices(runs):
    one, two = _rows(runs["one"]), _rows(runs["two"])
    assert [r["iteration"] for r in two] == [0, 1, 2]
    for a, b in zip(one, two, strict=True):
        for key in ("return", "train_loss_pre", "train_loss_post", "collect_err_pre", "psi_mean"):
            np.testing.assert_allclose(b[key], a[key], rtol=RTOL, atol=1e-6, err_msg=f"{key} at {a['iteration']}")
    # process 0 alone writes the console, the metrics and TensorBoard (one event file per training call)
    assert "[0] iteration" in runs["out"] and "[1] iteration" not in runs["out"]
    assert "2 processes" in runs["out"]
    assert len(glob.glob(os.path.join(runs["two"], "tb", "events.*"))) == 1
    assert len(glob.glob(os.path.join(runs["one_then_two"], "tb", "events.*"))) == 2
    assert not glob.glob(os.path.join(runs["two"], "*.jsonl.*"))


def test_checkpoints_resume_with_two_processes_and_with_one(runs):
    """The checkpoint after 3 iterations is the same whether the run went straight through on 2 processes or
    on 1 process with 2 devices, or was stopped after 2 and resumed by 1 process with 1 device (a 2-process
    checkpoint) or by 2 processes (a 1-process checkpoint)."""
    import jax

    from gralb_jax import checkpoint as ckpt
    from gralb_jax import experiment

    sums = {}
    for name in ("one", "two", "two_then_one", "one_then_two"):
        assert ckpt.verify(runs[name], 3)
        assert [r["iteration"] for r in _rows(runs[name])] == [0, 1, 2], name
        _, state = experiment.load(runs[name])
        sums[name] = [float(np.asarray(x, np.float64).sum()) for x in jax.tree.leaves((state.params, state.data.obs))]
    for name in ("two", "two_then_one", "one_then_two"):
        np.testing.assert_allclose(sums[name], sums["one"], rtol=RTOL, err_msg=name)


def test_a_killed_peer_ends_the_other_within_the_peer_timeout(tmp_path):
    """Process 1 stalls after iteration 0 (tests/fault_train.py) and is killed while process 0 waits for it in
    iteration 1's collectives. The run has the fixture's shapes: process 0 reuses its compiled programs."""
    wd = str(tmp_path / "run")
    fault = [sys.executable, os.path.join(ROOT, "tests", "fault_train.py"), "0:after_row:hang@1"]
    procs = launch.start([*fault, *TRAIN[3:], "--distributed", "--workdir", wd, *ARGS], 2, env=_env(), cwd=ROOT)
    try:
        t0 = time.monotonic()
        path = os.path.join(wd, "metrics.jsonl")
        while not (os.path.exists(path) and open(path).read().count("\n") >= 1):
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
    # Over two processes each prints one line: its own error (status 2), or, where its peer's came first, the
    # peer's, relayed by its watchdog (status 3).
    assert code in ((2, 3) if len(want) == 2 else (2,)), out[-3000:]
    assert len(errors) == len(want), out[-3000:]
    if len(want) == 2:
        assert {e.split("]", 1)[0] for e in errors} == {"[0", "[1"}, errors
    for w, e in zip(want, errors, strict=True):
        assert w in e, (w, errors)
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
