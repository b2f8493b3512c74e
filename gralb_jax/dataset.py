"""Fixed-capacity on-device dataset of trajectories, window sampling and normalisation (Alg. 1).

Data is stored raw (never pre-normalised) and normalisation statistics are fitted on all stored
transitions, which avoids the reference's defect of normalising with the newest data only.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from gralb_jax.models.normalizer import Normalizer, fit_normalizer
from gralb_jax.transitions import Transitions


@struct.dataclass
class Dataset:
    """obs/next_obs [capacity, T, obs_size], act [capacity, T, action_size]; num_paths int32."""

    obs: jax.Array
    act: jax.Array
    next_obs: jax.Array
    num_paths: jax.Array

    @classmethod
    def create(cls, capacity: int, episode_length: int, obs_size: int, action_size: int) -> "Dataset":
        def z(d):
            return jnp.zeros((capacity, episode_length, d), jnp.float32)

        return cls(obs=z(obs_size), act=z(action_size), next_obs=z(obs_size), num_paths=jnp.int32(0))

    @property
    def capacity(self) -> int:
        return self.obs.shape[0]

    @property
    def episode_length(self) -> int:
        return self.obs.shape[1]

    def path_mask(self) -> jax.Array:
        """[capacity] 1.0 for stored paths."""
        return (jnp.arange(self.capacity) < self.num_paths).astype(jnp.float32)

    def num_transitions(self) -> jax.Array:
        return jnp.minimum(self.num_paths, self.capacity) * self.episode_length


# A physics state beyond this (an observation of 1e6 m or m/s) has diverged even where it is still finite:
# MJX has no C-engine reset of a diverged simulation, and one such path would dominate the statistics.
MAX_ABS_OBS = 1e6


def finite_paths(obs, act, next_obs, diverged=None) -> jax.Array:
    """[N] True where every value of the path ([N, T, ...]) is finite, no observation exceeds MAX_ABS_OBS and
    no step's physics diverged (diverged [N, T], the env's flag: its transition ends in a reset state)."""
    def ok(x, bound):
        return jnp.all(jnp.isfinite(x) & (jnp.abs(x) <= bound), axis=(1, 2))

    good = ok(obs, MAX_ABS_OBS) & ok(act, jnp.inf) & ok(next_obs, MAX_ABS_OBS)
    return good if diverged is None else good & ~jnp.any(diverged, axis=1)


def add_paths(ds: Dataset, obs, act, next_obs, diverged=None) -> Dataset:
    """Append the finite ones of N paths ([N, T, ...]); once full, the oldest paths are overwritten.

    A path with a NaN or inf anywhere, an observation beyond MAX_ABS_OBS or a step the env flagged as
    diverged (diverged [N, T]) is left out and counted by the caller: one such path would poison the normalisation statistics and
    every gradient step after it.
    """
    ok = finite_paths(obs, act, next_obs, diverged)
    rank = jnp.cumsum(ok) - 1
    # Left-out paths get an out-of-range index, which mode="drop" ignores.
    idx = jnp.where(ok, (ds.num_paths + rank) % ds.capacity, ds.capacity)

    def put(buf, x):
        return buf.at[idx].set(x, mode="drop")

    return ds.replace(
        obs=put(ds.obs, obs),
        act=put(ds.act, act),
        next_obs=put(ds.next_obs, next_obs),
        num_paths=ds.num_paths + jnp.sum(ok).astype(ds.num_paths.dtype),
    )


def fit(ds: Dataset) -> Normalizer:
    """Normalisation statistics of every stored transition."""
    mask = jnp.broadcast_to(ds.path_mask()[:, None], ds.obs.shape[:2])
    return fit_normalizer(ds.obs, ds.act, ds.next_obs, mask)


def sample_windows(ds: Dataset, key, batch_size: int, length: int) -> Transitions:
    """`batch_size` windows of `length` consecutive transitions from stored paths: [B, L, ...]."""
    key_p, key_t = jax.random.split(key)
    stored = jnp.maximum(jnp.minimum(ds.num_paths, ds.capacity), 1)
    path = jax.random.randint(key_p, (batch_size,), 0, stored)
    start = jax.random.randint(key_t, (batch_size,), 0, ds.episode_length - length + 1)

    def take(x):
        return jax.vmap(lambda p, s: jax.lax.dynamic_slice_in_dim(x[p], s, length, axis=0))(path, start)

    ones = jnp.ones((batch_size, length), jnp.float32)
    return Transitions(obs=take(ds.obs), act=take(ds.act), next_obs=take(ds.next_obs), mask=ones)


def steps_per_epoch(ds: Dataset, batch_size: int, length: int) -> jax.Array:
    """Gradient steps in one pass over the data: ceil((transitions / length) / batch), where `length` is
    the transitions one window counts for (its M + K, or its K targets)."""
    windows = ds.num_transitions() // length
    return jnp.maximum(1, (windows + batch_size - 1) // batch_size)
