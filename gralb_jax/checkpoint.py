"""Orbax checkpoints of the whole training state (params, optimiser, normaliser, dataset, key) with the config
as JSON, one per iteration, so `--resume` loses nothing that was checkpointed. Each checkpoint carries the
SHA-256 of its files, checked on load, and a restored state must be finite: a damaged checkpoint is refused
with a one-line error naming the file, and `good_steps` lists the ones a resume may fall back to."""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import re
import shutil
import threading

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from gralb_jax import distributed, runtime
from gralb_jax.errors import GralbError, WriteError

CHECKSUM_FILE = "gralb_sha256.json"
# Every state carries a leading seed axis [S]. Checkpoints written before that (no "state_layout" in their
# metadata) of a single-seed run hold the state without it; `restore` adds it.
STATE_LAYOUT = "seeds"


def manager(workdir: str, max_to_keep: int = 2) -> ocp.CheckpointManager:
    path = os.path.abspath(os.path.join(workdir, "checkpoints"))
    return ocp.CheckpointManager(path, options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True))


def _step_dir(workdir: str, step: int) -> str:
    return os.path.join(os.path.abspath(workdir), "checkpoints", str(step))


def _digests(step_dir: str) -> dict:
    """{relative path: sha256} of every file of a checkpoint step (the checksum file itself aside)."""
    out = {}
    for root, _, files in os.walk(step_dir):
        for name in files:
            path = os.path.join(root, name)
            rel = os.path.relpath(path, step_dir)
            if rel.startswith(CHECKSUM_FILE):  # the checksums themselves, and their temporary file
                continue
            h = hashlib.sha256()
            with open(path, "rb") as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    h.update(block)
            out[rel] = h.hexdigest()
    return out


def _without_empty(tree):
    """tree with every zero-size array replaced by None: orbax saves no empty arrays (an MJX Data, as the
    model-free baselines' env states hold, has some); `_with_empty` puts them back on restore."""
    return jax.tree.map(lambda x: None if np.size(x) == 0 else x, tree)


def _with_empty(restored, abstract):
    leaves, treedef = jax.tree_util.tree_flatten(abstract)
    got = jax.tree_util.tree_flatten(restored, is_leaf=lambda x: x is None)[0]
    return treedef.unflatten([jax.device_put(jnp.zeros(a.shape, a.dtype), _target(a).sharding) if g is None else g
                              for a, g in zip(leaves, got, strict=True)])


def save(mngr: ocp.CheckpointManager, step: int, state, cfg_dict: dict, extra: dict | None = None,
         after_commit=None) -> None:
    """Save `state` as `step` with the config and `extra` as metadata, then its checksums. after_commit():
    called between orbax's commit and the checksums (the fault tests stop a process there)."""
    meta = {"config": cfg_dict, "state_layout": STATE_LAYOUT, **(extra or {})}
    step_dir = os.path.join(str(mngr.directory), str(step))
    running = set(threading.enumerate())
    try:
        with runtime.stderr_held(), _writer_errors_raised_not_logged():
            try:
                mngr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(_without_empty(state)),
                                                        meta=ocp.args.JsonSave(meta)))
                mngr.wait_until_finished()
            except Exception:
                # The save's other writer threads still run and each prints its own failure (tracebacks from
                # orbax, tensorstore and asyncio), some before this point and some later, from tensorstore's own
                # threads calling back into a closed event loop: stderr is held from the save's start and stays
                # muted until the error is reported (`runtime.run_cli`), and the writer threads are waited for,
                # so that none writes into the unfinished folder after it is removed.
                # The manager first: its metadata store's thread lives until it closes.
                with contextlib.suppress(Exception):
                    mngr.close()
                for thread in set(threading.enumerate()) - running:
                    thread.join(timeout=60)
                raise
    except Exception as e:  # orbax reports a failed write (a full disk) as ValueError, OSError or its own types
        runtime.mute_stderr()
        discard_unfinished(str(mngr.directory), step)
        raise WriteError(f"could not write the checkpoint of iteration {step} in {mngr.directory}: {_write_error(e)}; "
                         + _advice(str(mngr.directory), step, "the checkpoints before it are whole")) from None
    if after_commit is not None:
        after_commit()
    # Every process has written its shards once orbax has committed; process 0 alone writes the checksums, and
    # the others wait for them, so that a checkpoint is whole for every process when `save` returns.
    if distributed.is_primary():
        _write_checksums(mngr, step, step_dir)
    distributed.barrier("checksums")


def _write_checksums(mngr, step: int, step_dir: str) -> None:
    digests = _digests(step_dir)
    tmp = os.path.join(step_dir, CHECKSUM_FILE + ".tmp")
    try:
        with open(tmp, "w") as f:
            json.dump(digests, f)
        os.replace(tmp, os.path.join(step_dir, CHECKSUM_FILE))
    except OSError as e:
        # Without its checksums the step is not trusted by --resume, which falls back to the one before.
        if os.path.exists(tmp):
            os.remove(tmp)
        raise WriteError(f"could not write the checksums of checkpoint {step_dir}: {e.strerror or e}; "
                         + _advice(str(mngr.directory), step, "--resume goes on from the checkpoint before it")) from None


def _advice(directory: str, step: int, before: str) -> str:
    """What to do after a failed save of `step`: resume from an earlier whole checkpoint, or, where there is
    none (the first save failed), run again from the start."""
    earlier = [s for s in _step_dirs(directory) if s < step]
    if earlier:
        return f"{before} (free space, then --resume)"
    return "no checkpoint was written before it (free space, then run again without --resume)"


def _step_dirs(directory: str) -> list[int]:
    try:
        return sorted(int(d) for d in os.listdir(directory) if d.isdigit())
    except OSError:
        return []


@contextlib.contextmanager
def _writer_errors_raised_not_logged():
    """Orbax logs its writer thread's exception with a traceback (absl, ERROR) before raising it here; the
    raise is what `save` reports, in one line."""
    log = logging.getLogger("absl")
    level = log.level
    log.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        log.setLevel(level)


def discard_unfinished(directory: str, step: int | None = None) -> None:
    """Remove what a failed or killed save of `step` (None: of any step) left: orbax's temporary folders (and a step
    folder without its commit marker)."""
    for name in os.listdir(directory) if os.path.isdir(directory) else []:
        path = os.path.join(directory, name)
        unfinished = ".orbax-checkpoint-tmp" in name if step is None else (
            name.startswith(f"{step}.orbax-checkpoint-tmp")
            or (name == str(step) and not os.path.exists(os.path.join(path, "commit_success.txt"))))
        if unfinished:
            shutil.rmtree(path, ignore_errors=True)


def _write_error(e: BaseException) -> str:
    """The reason of a failed write in a few words: the OS error's text where one is named (orbax wraps it)."""
    if isinstance(e, OSError) and e.strerror:
        return e.strerror
    code = re.search(r"os_error_code='?(\d+)", str(e))
    if code:
        return os.strerror(int(code.group(1)))
    return (str(e).splitlines() or [type(e).__name__])[0][:200]


def verify(workdir: str, step: int) -> bool:
    """Check a checkpoint's files against its checksums: True if they match, False if it has none (a run
    stopped between the commit and the checksum); a GralbError naming the first file that differs."""
    step_dir = _step_dir(workdir, step)
    path = os.path.join(step_dir, CHECKSUM_FILE)
    if not os.path.exists(path):
        return False
    try:
        with open(path) as f:
            want = json.load(f)
    except (OSError, ValueError):
        raise GralbError(f"corrupt checkpoint {step_dir}: its checksum file {CHECKSUM_FILE} is unreadable") from None
    got = _digests(step_dir)
    for rel in sorted(set(want) | set(got)):
        if want.get(rel) != got.get(rel):
            what = "is missing" if rel not in got else "is new" if rel not in want else "fails its checksum"
            raise GralbError(f"corrupt checkpoint: {os.path.join(step_dir, rel)} {what}")
    return True


def all_steps(workdir: str) -> list[int]:
    ckdir = os.path.join(workdir, "checkpoints")
    if not os.path.isdir(ckdir):
        return []
    mngr = manager(workdir)
    try:
        return sorted(mngr.all_steps())
    finally:
        mngr.close()


def read_meta(workdir: str, step: int | None = None) -> tuple[int, dict]:
    """(step, metadata) of the latest (or given) checkpoint in workdir; clear errors if missing."""
    ckdir = os.path.join(workdir, "checkpoints")
    if not os.path.isdir(ckdir):
        raise GralbError(f"no checkpoint found: {ckdir} does not exist")
    mngr = manager(workdir)
    try:
        steps = mngr.all_steps()
        if not steps:
            raise GralbError(f"no checkpoint found in {ckdir}")
        step = max(steps) if step is None else step
        try:
            meta = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        except Exception as e:  # orbax raises many types for damaged files
            raise GralbError(f"corrupt checkpoint {ckdir}/{step}: cannot read its metadata ({type(e).__name__})") from None
    finally:
        mngr.close()  # an open manager's background threads otherwise fail at interpreter exit
    if not isinstance(meta, dict) or "config" not in meta:
        raise GralbError(f"corrupt checkpoint {ckdir}/{step}: metadata has no config")
    return step, meta


def _target(leaf):
    """Shape, dtype and placement to restore a leaf to: the leaf's own sharding where it has one (the
    current mesh), else the default device, never the saved one, so a state saved on N devices
    restores on any number (train on several GPUs, evaluate on one)."""
    sharding = getattr(leaf, "sharding", None)
    if sharding is None:
        sharding = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    return jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=sharding)


def _check_finite(state, where: str) -> None:
    for path, leaf in jax.tree_util.tree_leaves_with_path(state):
        x = np.asarray(leaf)
        if np.issubdtype(x.dtype, np.floating) and not np.all(np.isfinite(x)):
            raise GralbError(f"corrupt checkpoint {where}: {jax.tree_util.keystr(path)} holds non-finite values")


def _unbatched(meta: dict) -> bool:
    """Whether a checkpoint holds a single-seed state without the seed axis (written before every state
    carried one)."""
    config = meta.get("config") or {}
    return meta.get("state_layout") != STATE_LAYOUT and config.get("num_seeds", 1) == 1


def restore(workdir: str, abstract_state, step: int | None = None):
    """Restore the state saved at `step` (latest if None) into the structure of `abstract_state`
    (arrays or ShapeDtypeStructs, leaves [S, ...]), placed as those leaves are, after checking its
    checksums and that every array is finite. A single-seed checkpoint saved without the seed axis is
    restored with it added."""
    step, meta = read_meta(workdir, step)
    verify(workdir, step)
    if _unbatched(meta):
        lead = {np.shape(x)[0] for x in jax.tree.leaves(abstract_state)}
        if lead != {1}:
            raise GralbError(f"checkpoint {_step_dir(workdir, step)} holds one seed without a seed axis; restore "
                             f"it with num_seeds=1")
        one = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), abstract_state)
        step, state, meta = _restore(workdir, one, step, meta)
        batched = jax.tree.map(lambda x, a: jax.device_put(jnp.asarray(x)[None], _target(a).sharding), state,
                               abstract_state)
        return step, batched, meta
    return _restore(workdir, abstract_state, step, meta)


def _restore(workdir: str, abstract_state, step: int, meta: dict):
    mngr = manager(workdir)
    target = _without_empty(jax.tree.map(_target, abstract_state))
    try:
        out = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(target)))
        out = {**out, "state": _with_empty(out["state"], abstract_state)}
    except Exception as e:
        raise GralbError(
            f"corrupt checkpoint {workdir}/checkpoints/{step}: cannot restore its state ({type(e).__name__}: "
            f"{str(e).splitlines()[0][:200] if str(e) else ''})"
        ) from None
    finally:
        mngr.close()
    _check_finite(out["state"], _step_dir(workdir, step))
    return step, out["state"], meta


__all__ = ["all_steps", "manager", "read_meta", "restore", "save", "verify"]
