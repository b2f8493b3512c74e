"""Windows of transitions (s, a, s') with a validity mask: the unit every update rule consumes."""

from __future__ import annotations

import jax
from flax import struct


@struct.dataclass
class Transitions:
    """obs [..., W, obs_size], act [..., W, action_size], next_obs [..., W, obs_size], mask [..., W].

    Entries are in chronological order along W; mask is 1 for real transitions (0 for padding).
    """

    obs: jax.Array
    act: jax.Array
    next_obs: jax.Array
    mask: jax.Array

    def __getitem__(self, idx) -> "Transitions":
        return jax.tree.map(lambda x: x[idx], self)

    def with_mask(self, mask) -> "Transitions":
        return self.replace(mask=mask.astype(self.obs.dtype))
