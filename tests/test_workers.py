"""Jobs in worker processes: every job's result by name, from more than one process, and a failed job
reported after the others have run."""

import os

import pytest

from experiments import workers
from gralb_jax.errors import GralbError


def test_jobs_run_in_separate_processes_and_results_come_back_by_name():
    jobs = [(f"j{i}", os.getpid, (), {}) for i in range(4)] + [("pow", pow, (3, 4), {})]
    res = workers.run_jobs(jobs, 2)
    assert res["pow"] == 81 and set(res) == {"j0", "j1", "j2", "j3", "pow"}
    assert os.getpid() not in {res[f"j{i}"] for i in range(4)}
    assert workers.run_jobs([("here", os.getpid, (), {})], 1) == {"here": os.getpid()}  # one worker: this process


def test_a_failed_job_is_reported_and_the_others_finish():
    seen = []
    with pytest.raises(GralbError, match="1 job\\(s\\) failed, first bad: ValueError"):
        workers.run_jobs([("bad", int, ("x",), {}), ("ok", pow, (2, 5), {})], 2, log=seen.append)
    assert any(s.startswith("bad failed") for s in seen)
    with pytest.raises(GralbError, match="--jobs"):
        workers.run_jobs([("ok", pow, (2, 5), {})], 0)


SLEEPER = """
import faulthandler, signal, sys, time
from experiments import workers
from gralb_jax import runtime

faulthandler.register(signal.SIGUSR1, all_threads=True)  # where it waits, should a test time out on it

def main():
    with runtime.FolderLock(sys.argv[1], "sleepers") as lock:
        workers.run_jobs([(f"s{i}", time.sleep, (120,), {}) for i in range(2)], 2, on_workers=lock.cover)

runtime.run_cli(main)
"""


def _sleeping(pid) -> bool:
    """Whether process pid waits in a sleep (Linux's /proc; elsewhere assumed so)."""
    try:
        with open(f"/proc/{pid}/wchan") as f:
            return "sleep" in f.read()
    except OSError:
        return not os.path.exists("/proc")


def _start_sleepers(folder):
    import json
    import signal
    import subprocess
    import sys
    import time

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    # SIGINT ignored, as a shell's `cmd &` passes it on (an ignored signal is inherited across exec): the parent
    # must stop on it all the same.
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        p = subprocess.Popen([sys.executable, "-c", SLEEPER, folder], cwd=root, stderr=subprocess.PIPE, text=True)
    finally:
        signal.signal(signal.SIGINT, old)
    lock = os.path.join(folder, ".lock")
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        try:
            covers = json.load(open(lock)).get("covers", [])
        except (OSError, ValueError):
            covers = []
        # started, and in their job's sleep: a signal that comes while a spawned worker is still importing
        # is another case (the pool's start-up), which a loaded machine made this test meet
        if len(covers) == 2 and all(_sleeping(c["pid"]) for c in covers):
            return p, [c["pid"] for c in covers]
        time.sleep(0.2)
    p.kill()
    raise AssertionError("the workers never started: " + p.stderr.read())


def _exit_status(p, within):
    """p's exit status, its stderr read meanwhile (a full pipe would block it); where it has not ended within
    `within` seconds, a failure that shows where each of its threads waits."""
    import signal
    import subprocess

    try:
        _, err = p.communicate(timeout=within)
    except subprocess.TimeoutExpired:
        p.send_signal(signal.SIGUSR1)
        try:
            _, err = p.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            _, err = p.communicate()
        raise AssertionError(f"the parent did not end within {within} s of the signal; its threads:\n{err[-6000:]}") from None
    assert p.returncode == 130, err[-3000:]
    return p.returncode


def _gone(pids, within=60.0):
    import time

    from gralb_jax.runtime import _alive

    deadline = time.monotonic() + within
    while time.monotonic() < deadline:
        if not any(_alive(p) for p in pids):
            return True
        time.sleep(0.2)
    return False


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
def test_a_stopped_parent_stops_its_workers_and_releases_the_lock_last(tmp_path, sig):
    import signal

    from gralb_jax import runtime

    folder = str(tmp_path)
    p, pids = _start_sleepers(folder)
    assert all(runtime._alive(q) for q in pids)
    with pytest.raises(Exception, match="in use by"):  # the lock holds while the workers live
        with runtime.FolderLock(folder, "a rerun"):
            pass
    p.send_signal(getattr(signal, sig))
    assert _exit_status(p, within=90) == 130
    assert _gone(pids, within=5.0)  # ended before the parent did
    assert not os.path.exists(os.path.join(folder, ".lock"))


def test_a_killed_parent_takes_its_workers_with_it(tmp_path, capsys):
    import signal

    from gralb_jax import runtime

    folder = str(tmp_path)
    p, pids = _start_sleepers(folder)
    p.send_signal(signal.SIGKILL)
    p.wait(timeout=30)
    assert _gone(pids, within=30.0)  # the parent-death signal
    with runtime.FolderLock(folder, "a rerun"):  # its lock is stale: parent and workers are gone
        pass
    assert "taking over the stale lock" in capsys.readouterr().err


def test_a_grid_stopped_mid_cell_leaves_no_worker_and_a_rerun_completes_it(tmp_path):
    """A real `experiments.reproduce --jobs 2` stopped with SIGTERM while both cells train: no worker outlives it,
    its lock is gone, no results file is half-written; the same command then completes the grid (each stopped
    cell resuming from its checkpoints). The cells and sizes are test_grid's (MB and its oracle, two seeds), whose
    compiled programs the compilation cache may already hold."""
    import json
    import signal
    import subprocess
    import sys
    import time

    from gralb_jax import runtime

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = str(tmp_path / "grid")
    cmd = [sys.executable, "-m", "experiments.reproduce", "--preset", "tiny", "--seeds", "2", "--cells",
           "hc_disabled__mb,hc_disabled__mb_oracle_a", "--iteration-episodes", "0", "--jobs", "2", "--no-progress",
           "--out", out]
    p = subprocess.Popen(cmd, cwd=root, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    rows = [os.path.join(out, "runs", f"hc_disabled__{c}", "metrics.jsonl") for c in ("mb", "mb_oracle_a")]
    deadline = time.monotonic() + 400
    while time.monotonic() < deadline and not all(os.path.exists(r) and os.path.getsize(r) for r in rows):
        assert p.poll() is None, p.communicate()
        time.sleep(0.5)
    workers = [c["pid"] for c in json.load(open(os.path.join(out, ".lock")))["covers"]]
    assert len(workers) == 2 and all(runtime._alive(w) for w in workers)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err[-2000:]
    assert not any(runtime._alive(w) for w in workers)
    assert not os.path.exists(os.path.join(out, ".lock"))
    for f in (f for f in os.listdir(out) if f.endswith(".json")):  # a cell that had finished wrote a whole file
        assert json.load(open(os.path.join(out, f)))["per_seed"]
    assert not [f for f in os.listdir(out) if ".tmp" in f]
    r = subprocess.run(cmd, cwd=root, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert sorted(f for f in os.listdir(out) if f.endswith(".json")) == [
        "hc_disabled__mb.json", "hc_disabled__mb_oracle_a.json", "hc_disabled__mbde.json"]
