"""Programs compiled ahead on other threads, and the progress lines of commands run without a terminal."""

import threading

import jax
import jax.numpy as jnp
import numpy as np

from gralb_jax import runtime
from gralb_jax.programs import Program, start_all


def test_a_program_compiled_on_another_thread_is_compiled_once_and_matches_jit():
    traces = []

    def make(k):
        def f(x, y):
            traces.append(k)
            return jnp.sin(x) @ y + k

        return f

    x, y = jnp.ones((8, 8)), jnp.arange(8.0)
    progs = [Program(make(0.0)), Program(make(1.0))]
    gate = threading.Event()

    def held(job):
        def run():
            gate.wait(5)
            return job()
        return run

    futures = start_all([held(progs[0].precompile(x, y)), progs[1].precompile(x, y)], workers=2)
    assert traces == [0.0, 1.0]  # lowered on this thread before any job ran
    np.testing.assert_allclose(progs[1](x, y), jnp.sin(x) @ y + 1.0, rtol=1e-6)
    gate.set()
    np.testing.assert_allclose(progs[0](x, y), jnp.sin(x) @ y, rtol=1e-6)  # waits for its job, or compiles
    assert [fut.result(timeout=60) for fut in futures] == progs
    assert traces == [0.0, 1.0] and all(p.compile_s is not None for p in progs)  # never traced again


def test_a_failed_job_leaves_the_compile_to_the_call():
    prog = Program(lambda x: x * 2)
    fut = start_all([lambda: (_ for _ in ()).throw(RuntimeError("no memory"))])[0]
    assert isinstance(fut.exception(timeout=5), RuntimeError)
    assert float(prog(jnp.float32(3.0))) == 6.0


def test_progress_without_a_terminal_is_one_line_per_step_and_nothing_when_off(capsys):
    bar = runtime.Bar(range(2, 4), 4, "hc_disabled/grbal", initial=2)
    for i in bar:
        bar.set_postfix(ret=f"{-i:.1f}")
    assert capsys.readouterr().err.splitlines() == ["hc_disabled/grbal: 3/4 ret=-2.0", "hc_disabled/grbal: 4/4 ret=-3.0"]
    assert list(runtime.Bar(range(3), 3, "x", enabled=False)) == [0, 1, 2]
    with runtime.phase("compiling", enabled=False):
        pass
    assert capsys.readouterr().err == ""


def test_a_trainers_shared_programs_are_made_once_per_key_and_trace_settings():
    """`SeedBatch.shared` makes a program once per key, and again under other jax trace settings (a matmul
    precision, float64), where the same function traces to another program."""
    import types

    from gralb_jax.algorithms.base import SeedBatch

    batch = SeedBatch(types.SimpleNamespace(cfg=None, env=None, mesh=None, checkpoint_extra={}), 1)
    made = []

    def make():
        made.append(1)
        return len(made)

    assert batch.shared("evaluator", make) == batch.shared("evaluator", make) == 1
    assert batch.shared("other", make) == 2
    with jax.default_matmul_precision("highest"):
        assert batch.shared("evaluator", make) == batch.shared("evaluator", make) == 3
    with jax.enable_x64(True):
        assert batch.shared("evaluator", make) == 4
    assert batch.shared("evaluator", make) == 1
