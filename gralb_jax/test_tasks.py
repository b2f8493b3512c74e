"""The test tasks an evaluation runs on: the paper's lettered ones of an env, the validation draws of its
training distribution, and the per-task results as a text table."""

from __future__ import annotations

import jax

from gralb_jax import envs
from gralb_jax.errors import GralbError


def resolve_tasks(env: envs.Env, spec: str, episode_length: int) -> list[str]:
    """Test task letters of `spec` ("b,c"; empty: every test task of the env), each checked."""
    available = env.test_tasks(episode_length)
    letters = [s.strip() for s in spec.split(",") if s.strip()] if spec else sorted(available)
    if not letters:
        raise GralbError(f"no test task in {spec!r}: give letters such as {','.join(sorted(available))}")
    twice = sorted({k for k in letters if letters.count(k) > 1})
    if twice:
        raise GralbError(f"--tasks {spec!r} names {', '.join(f'({k})' for k in twice)} more than once")
    for letter in letters:
        envs.test_task(env, letter, episode_length)  # raises a clear error for unknown letters
    return letters


# Validation tasks are training-distribution draws from this root key, folded with their index; runs draw
# their training tasks from splits of PRNGKey(seed), so no run trains on them.
VALIDATION_ROOT = 20191


def validation_tasks(env: envs.Env, num_tasks: int) -> dict:
    """{"v0": (description, Task), ...}: `num_tasks` tasks of the training distribution, the same for every
    run and never a test task, on which choices (step sizes, planners, presets) are made."""
    root = jax.random.PRNGKey(VALIDATION_ROOT)
    return {f"v{i}": (f"validation draw {i} from the training distribution",
                      env.sample_train_task(jax.random.fold_in(root, i))) for i in range(num_tasks)}


def task_table(env: envs.Env, letters: list[str], episode_length: int, validation: int = 0) -> dict:
    """{name: (description, Task)}: the test tasks `letters`, then `validation` validation tasks."""
    table = {letter: (env.test_tasks(episode_length)[letter][0], envs.test_task(env, letter, episode_length))
             for letter in letters}
    return {**table, **validation_tasks(env, validation)}


def format_table(title: str, results: dict) -> str:
    """The results of `evaluate` as a text table under `title`."""
    rows = [title, f"{'task':<5}{'return':>12}{'+-':>9}{'K-err pre':>12}{'K-err post':>12}  description"]
    for letter, r in results.items():
        if letter.startswith("_"):
            continue
        # a policy (the model-free baselines) has no model error to report
        errs = "".join(f"{r[k]:12.4f}" if k in r else f"{'-':>12}" for k in ("err_pre", "err_post"))
        rows.append(f"({letter})  {r['return_mean']:12.2f}{r['return_std']:9.2f}{errs}  {r['description']}")
    return "\n".join(rows)



__all__ = ["VALIDATION_ROOT", "format_table", "resolve_tasks", "task_table", "validation_tasks"]
