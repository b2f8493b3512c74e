"""Numerical health of pytrees, for the trainers' divergence checks."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def all_finite(tree) -> jax.Array:
    """True (a bool scalar) when every element of every leaf of tree is finite; True for an empty tree."""
    leaves = jax.tree.leaves(tree)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves])) if leaves else jnp.bool_(True)


__all__ = ["all_finite"]
