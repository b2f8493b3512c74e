"""A jitted function compiled once, optionally ahead of its first call and on another thread.

XLA compiles with the GIL released, so programs lowered on the main thread can compile side by side
(`start_all`), and one compiled on a background thread overlaps whatever the main thread runs next (the
end-of-training evaluation while training runs). Where the compiler and the programs already use every core
(this 2-core CPU) that gains nothing: `driver.train` does it only off the CPU.
"""

from __future__ import annotations

import concurrent.futures as cf
import os
import queue
import threading
import time

import jax


class Program:
    """`fn` under `jax.jit`, compiled on its first call, or ahead of it: `precompile(*args)` lowers it now (on
    the calling thread: tracing is not thread-safe against a concurrent trace of the same function) and
    returns a job that compiles it; a call made while the job runs waits for it instead of compiling again."""

    def __init__(self, fn, compiler_options: dict | None = None, donate_argnums=()):
        self._jit = jax.jit(fn, donate_argnums=donate_argnums)
        self._options = compiler_options or {}
        self._lock = threading.Lock()
        self._compiled = None
        self.compile_s: float | None = None

    def lower(self, *args):
        """jax's Lowered program for args (arrays or ShapeDtypeStructs): traced and lowered, not compiled."""
        return self._jit.lower(*args)

    def precompile(self, *args):
        """Lower for args (arrays or ShapeDtypeStructs) and return a zero-argument job that compiles (and
        returns this Program); the job's `lowered` is what it compiles (None where it has compiled already: a
        compiled program is not traced again)."""
        if self._compiled is not None:
            def done():
                return self

            done.lowered = None
            return done
        lowered = self.lower(*args)

        def job():
            return self._compile(lambda: lowered)

        job.lowered = lowered
        return job

    def __call__(self, *args):
        if self._compiled is None:
            self._compile(lambda: self._jit.lower(*args))
        return self._compiled(*args)

    def _compile(self, lower):
        with self._lock:  # held by a running job until it has compiled: a call waits for it
            if self._compiled is None:
                t0 = time.perf_counter()
                self._compiled = lower().compile(compiler_options=self._options)
                self.compile_s = time.perf_counter() - t0
        return self


def start_all(jobs: list, workers: int | None = None) -> list[cf.Future]:
    """Run `precompile` jobs on up to `workers` daemon threads (default: one per core; an exit does not wait
    for them), taken in order as threads come free; a Future per job. A call of a Program whose job is still
    running waits for it; a job that failed leaves the compile to the call, which raises where it is reported."""
    todo = queue.SimpleQueue()
    futures = []
    for job in jobs:
        futures.append(cf.Future())
        todo.put((job, futures[-1]))

    def worker():
        while True:
            try:
                job, future = todo.get_nowait()
            except queue.Empty:
                return
            try:
                future.set_result(job())
            except Exception as e:  # noqa: BLE001 - handed to whoever waits on the future
                future.set_exception(e)

    for _ in range(min(len(jobs), workers or os.cpu_count() or 1)):
        threading.Thread(target=worker, name="precompile", daemon=True).start()
    return futures


__all__ = ["Program", "start_all"]
