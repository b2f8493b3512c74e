"""Independent jobs (grid cells, ablations) in N worker processes.

XLA on this CPU runs one pool thread per process (`runtime.configure_xla`), so one process uses one core:
N processes use N. Each worker is a fresh (spawned) process set up as an entry point is, and runs one job at
a time; a job that fails is reported by name and the others go on. Workers end with the parent: SIGTERM or
SIGINT to the parent stops every worker (each as Ctrl-C stops a run: its last checkpoint kept) before the
parent ends, and a parent that is killed outright takes its workers with it (Linux's parent-death signal).
"""

from __future__ import annotations

import concurrent.futures as cf
import ctypes
import multiprocessing
import os
import signal
import sys
import threading
import time
import traceback

from gralb_jax import runtime
from gralb_jax.errors import GralbError


def default_jobs() -> int:
    """One worker per core this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


# Seconds a stopped worker has to end by itself (a checkpoint being written) before it is killed.
STOP_GRACE_S = 30.0


def _interrupt(signum, frame):
    raise KeyboardInterrupt(f"signal {signal.Signals(signum).name}")


def _worker_init(parent: int) -> None:
    """A worker's set-up: SIGTERM as Ctrl-C, the parent-death signal (Linux), then the entry point's set-up."""
    signal.signal(signal.SIGTERM, _interrupt)
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:  # the parent died before the signal was armed
        os._exit(1)
    runtime.setup()


def _stop(pool, log) -> None:
    """Stop every worker of `pool`: SIGTERM (a KeyboardInterrupt there), then SIGKILL after STOP_GRACE_S."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    for p in procs:
        if p.is_alive():
            p.terminate()
    deadline = time.monotonic() + STOP_GRACE_S
    for p in procs:
        p.join(max(0.0, deadline - time.monotonic()))
        if p.is_alive():
            p.kill()
            p.join(5.0)
    pool.shutdown(wait=False, cancel_futures=True)
    log(f"stopped {len(procs)} worker(s)")


def _call(fn, args, kwargs):
    try:
        return fn(*args, **kwargs)
    except KeyboardInterrupt:
        # SIGTERM (a stop, or the parent's death) has unwound the job as Ctrl-C does; the pool's worker loop would
        # return the interrupt as a result and wait for the next job, outliving its parent: the worker ends here.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(130)
    except GralbError:
        raise
    except Exception as e:  # a worker's traceback does not cross the process boundary: keep it as text
        raise RuntimeError(f"{type(e).__name__}: {e}\n{traceback.format_exc()}") from None
    finally:
        runtime.unmute_stderr()  # a failed save's muting ends with its job: the next job's messages are seen


def run_jobs(jobs: list[tuple[str, callable, tuple, dict]], workers: int, log=print, on_workers=None) -> dict:
    """Run every (name, fn, args, kwargs) of `jobs`; {name: result}. With one worker they run here, in order;
    with more, in that many spawned processes, at most `workers` at a time. A failed job is logged and left
    out of the result; the first failure is raised after every job has ended. on_workers(pids): told the
    workers' PIDs once they start (a lock that covers them). SIGTERM or SIGINT here stops every worker, then
    raises KeyboardInterrupt."""
    if workers < 1:
        raise GralbError(f"--jobs must be at least 1, got {workers}")
    results, failed = {}, []
    if workers == 1 or len(jobs) <= 1:
        for name, fn, args, kwargs in jobs:
            results[name] = fn(*args, **kwargs)
        return results
    ctx = multiprocessing.get_context("spawn")
    main = threading.current_thread() is threading.main_thread()
    # SIGINT too: a process started in the background by a shell without job control inherits SIGINT ignored,
    # and Ctrl-C or `kill -INT` would then leave it waiting on its workers.
    old = {sig: signal.signal(sig, _interrupt) for sig in (signal.SIGTERM, signal.SIGINT)} if main else {}
    pool = cf.ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=ctx, initializer=_worker_init,
                                  initargs=(os.getpid(),))
    try:
        futures = {pool.submit(_call, fn, args, kwargs): name for name, fn, args, kwargs in jobs}
        if on_workers is not None:
            on_workers(sorted(getattr(pool, "_processes", None) or {}))
        for fut in cf.as_completed(futures):
            name = futures[fut]
            try:
                results[name] = fut.result()
            except Exception as e:  # noqa: BLE001 - reported by name, the rest go on
                log(f"{name} failed: {e}")
                failed.append((name, e))
    except BaseException:
        _stop(pool, log)
        raise
    else:
        pool.shutdown(wait=True)
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
    if failed:
        name, e = failed[0]
        raise e if isinstance(e, GralbError) else GralbError(f"{len(failed)} job(s) failed, first {name}: "
                                                             f"{str(e).splitlines()[0]}")
    return results
