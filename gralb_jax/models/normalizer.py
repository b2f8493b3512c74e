"""Normalisation statistics of (observation, action, state change), from the whole dataset."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

EPS = 1e-6


@struct.dataclass
class Normalizer:
    """Means and standard deviations; each leaf [obs_size] or [action_size]."""

    obs_mean: jax.Array
    obs_std: jax.Array
    act_mean: jax.Array
    act_std: jax.Array
    delta_mean: jax.Array
    delta_std: jax.Array

    @classmethod
    def identity(cls, obs_size: int, action_size: int) -> "Normalizer":
        # Distinct buffers: a donated training state must not alias leaves.
        z, o = jnp.zeros, jnp.ones
        return cls(z((obs_size,)), o((obs_size,)), z((action_size,)), o((action_size,)), z((obs_size,)), o((obs_size,)))

    def inputs(self, obs, act):
        """Normalised network input [..., obs_size + action_size]."""
        return jnp.concatenate(
            [(obs - self.obs_mean) / self.obs_std, (act - self.act_mean) / self.act_std], axis=-1
        )

    def delta(self, obs, next_obs):
        """Normalised state change [..., obs_size]: the network's regression target."""
        return (next_obs - obs - self.delta_mean) / self.delta_std

    def next_obs(self, obs, norm_delta):
        return obs + norm_delta * self.delta_std + self.delta_mean


def masked_moments(x, mask):
    """Mean and std over the leading axes of x [..., d] where mask [...] is 1."""
    w = mask[..., None].astype(x.dtype)
    n = jnp.maximum(jnp.sum(w), 1.0)
    axes = tuple(range(x.ndim - 1))
    x = jnp.where(w > 0, x, 0.0)  # masked-out slots (empty or left-out) may hold anything, NaN included
    mean = jnp.sum(x * w, axis=axes) / n
    var = jnp.sum(jnp.square(x - mean) * w, axis=axes) / n
    return mean, jnp.sqrt(var) + EPS


def fit_normalizer(obs, act, next_obs, mask) -> Normalizer:
    """Statistics of all valid transitions; obs/next_obs [..., obs_size], act [..., action_size]."""
    om, os_ = masked_moments(obs, mask)
    am, as_ = masked_moments(act, mask)
    dm, ds = masked_moments(next_obs - obs, mask)
    return Normalizer(om, os_, am, as_, dm, ds)
