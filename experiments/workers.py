"""Independent jobs (grid cells, ablations) in N worker processes.

XLA on this CPU runs one pool thread per process (`runtime.configure_xla`), so one process uses one core:
N processes use N. Each worker is a fresh (spawned) process set up as an entry point is, and runs one job at
a time; a job that fails is reported by name and the others go on.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
import traceback

from gralb_jax import runtime
from gralb_jax.errors import GralbError


def default_jobs() -> int:
    """One worker per core this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


def _call(fn, args, kwargs):
    try:
        return fn(*args, **kwargs)
    except GralbError:
        raise
    except Exception as e:  # a worker's traceback does not cross the process boundary: keep it as text
        raise RuntimeError(f"{type(e).__name__}: {e}\n{traceback.format_exc()}") from None


def run_jobs(jobs: list[tuple[str, callable, tuple, dict]], workers: int, log=print) -> dict:
    """Run every (name, fn, args, kwargs) of `jobs`; {name: result}. With one worker they run here, in order;
    with more, in that many spawned processes, at most `workers` at a time. A failed job is logged and left
    out of the result; the first failure is raised after every job has ended."""
    if workers < 1:
        raise GralbError(f"--jobs must be at least 1, got {workers}")
    results, failed = {}, []
    if workers == 1 or len(jobs) <= 1:
        for name, fn, args, kwargs in jobs:
            results[name] = fn(*args, **kwargs)
        return results
    ctx = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=ctx, initializer=runtime.setup) as pool:
        futures = {pool.submit(_call, fn, args, kwargs): name for name, fn, args, kwargs in jobs}
        for fut in cf.as_completed(futures):
            name = futures[fut]
            try:
                results[name] = fut.result()
            except Exception as e:  # noqa: BLE001 - reported by name, the rest go on
                log(f"{name} failed: {e}")
                failed.append((name, e))
    if failed:
        name, e = failed[0]
        raise e if isinstance(e, GralbError) else GralbError(f"{len(failed)} job(s) failed, first {name}: "
                                                             f"{str(e).splitlines()[0]}")
    return results
