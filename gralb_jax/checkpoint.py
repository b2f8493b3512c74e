"""Orbax checkpoints of the whole training state (params, optimiser, normaliser, dataset, key)
with the config as JSON, one per iteration, so `--resume` loses nothing that was checkpointed."""

from __future__ import annotations

import os

import jax
import orbax.checkpoint as ocp

from gralb_jax.errors import GralbError


def manager(workdir: str, max_to_keep: int = 2) -> ocp.CheckpointManager:
    path = os.path.abspath(os.path.join(workdir, "checkpoints"))
    return ocp.CheckpointManager(path, options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True))


def save(mngr: ocp.CheckpointManager, step: int, state, cfg_dict: dict, extra: dict | None = None) -> None:
    meta = {"config": cfg_dict, **(extra or {})}
    mngr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)))
    mngr.wait_until_finished()


def read_meta(workdir: str, step: int | None = None) -> tuple[int, dict]:
    """(step, metadata) of the latest (or given) checkpoint in workdir; clear errors if missing."""
    ckdir = os.path.join(workdir, "checkpoints")
    if not os.path.isdir(ckdir):
        raise GralbError(f"no checkpoint found: {ckdir} does not exist")
    mngr = manager(workdir)
    steps = mngr.all_steps()
    if not steps:
        raise GralbError(f"no checkpoint found in {ckdir}")
    step = max(steps) if step is None else step
    try:
        meta = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
    except Exception as e:  # orbax raises many types for damaged files
        raise GralbError(f"corrupt checkpoint {ckdir}/{step}: cannot read its metadata ({type(e).__name__})") from None
    if not isinstance(meta, dict) or "config" not in meta:
        raise GralbError(f"corrupt checkpoint {ckdir}/{step}: metadata has no config")
    return step, meta


def _target(leaf):
    """Shape, dtype and placement to restore a leaf to: the leaf's own sharding where it has one (the
    current mesh), else the default device, never the saved one, so a state saved on N devices
    restores on any number (train on several GPUs, evaluate on one)."""
    sharding = getattr(leaf, "sharding", None)
    if sharding is None:
        sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=sharding)


def restore(workdir: str, abstract_state, step: int | None = None):
    """Restore the state saved at `step` (latest if None) into the structure of `abstract_state`
    (arrays or ShapeDtypeStructs), placed as those leaves are."""
    step, meta = read_meta(workdir, step)
    mngr = manager(workdir)
    target = jax.tree.map(_target, abstract_state)
    try:
        out = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(target)))
    except Exception as e:
        raise GralbError(
            f"corrupt checkpoint {workdir}/checkpoints/{step}: cannot restore its state ({type(e).__name__}: "
            f"{str(e).splitlines()[0][:200] if str(e) else ''})"
        ) from None
    return step, out["state"], meta


__all__ = ["manager", "read_meta", "restore", "save"]
