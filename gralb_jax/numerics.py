"""Numerical health of pytrees, for the trainers' divergence checks, and the map over the seed axis."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def all_finite(tree) -> jax.Array:
    """True (a bool scalar) when every element of every leaf of tree is finite; True for an empty tree."""
    leaves = jax.tree.leaves(tree)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves])) if leaves else jnp.bool_(True)


def over_seeds(fn, in_axes=0):
    """fn mapped over the leading seed axis [S] of its arguments (in_axes as jax.vmap's: 0 or None per
    argument), outputs with the axis. S > 1 is jax.vmap; S = 1 is fn on the squeezed slice, its outputs
    given the axis back, because vmap batches every dot and reduction of fn, which changes XLA's
    arithmetic, and a chaotic rollout amplifies the last bit: a run of one seed then computes exactly what
    the single-seed program computes."""
    vmapped = jax.vmap(fn, in_axes=in_axes)

    def mapped(*args):
        axes = tuple(in_axes) if isinstance(in_axes, (tuple, list)) else (in_axes,) * len(args)
        sizes = {x.shape[0] for a, ax in zip(args, axes, strict=True) if ax is not None for x in jax.tree.leaves(a)}
        if sizes != {1}:
            return vmapped(*args)
        one = [a if ax is None else jax.tree.map(lambda x: x[0], a) for a, ax in zip(args, axes, strict=True)]
        return jax.tree.map(lambda x: jnp.asarray(x)[None], fn(*one))

    return mapped


def per_seed(tree, s: int):
    """Seed s's slice of every leaf of a pytree with a leading [S] axis."""
    return jax.tree.map(lambda x: x[s], tree)


__all__ = ["all_finite", "over_seeds", "per_seed"]
