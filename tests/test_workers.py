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
