"""Policies of the model-free baselines (TRPO, MAML-RL): a Gaussian MLP policy with a state-independent
log standard deviation (rllab's `GaussianMLPPolicy`, which the paper's baselines used), the linear
feature baseline of rllab fitted in closed form, and a running observation normaliser.
"""

from __future__ import annotations

import math
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

LOG_2PI = math.log(2.0 * math.pi)
OBS_CLIP = 10.0  # normalised observations are clipped to [-10, 10], as in rllab's and baselines' normalisers


class GaussianMLP(nn.Module):
    """obs [..., obs_size] (normalised) -> (mean [..., action_size], log_std [action_size]).

    tanh hidden layers; the log std is a free parameter, initialised to log(init_std)."""

    action_size: int
    hidden_sizes: Sequence[int] = (64, 64)
    init_std: float = 1.0

    @nn.compact
    def __call__(self, obs):
        x = obs
        for h in self.hidden_sizes:
            x = jnp.tanh(nn.Dense(h, kernel_init=nn.initializers.orthogonal(jnp.sqrt(2.0)))(x))
        mean = nn.Dense(self.action_size, kernel_init=nn.initializers.orthogonal(0.01))(x)
        log_std = self.param("log_std", lambda _, n: jnp.full((n,), jnp.log(self.init_std), jnp.float32), self.action_size)
        return mean, log_std


def log_prob(mean, log_std, act):
    """log N(act; mean, exp(log_std)^2), summed over the action axis: [...]."""
    z = (act - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * jnp.square(z) - log_std - 0.5 * LOG_2PI, axis=-1)


def kl(mean0, log_std0, mean1, log_std1):
    """KL(N0 || N1) of diagonal Gaussians, summed over the action axis: [...]."""
    var0, var1 = jnp.exp(2.0 * log_std0), jnp.exp(2.0 * log_std1)
    return jnp.sum(log_std1 - log_std0 + (var0 + jnp.square(mean0 - mean1)) / (2.0 * var1) - 0.5, axis=-1)


def entropy(log_std):
    return jnp.sum(log_std + 0.5 * (LOG_2PI + 1.0), axis=-1)


@struct.dataclass
class ObsNormalizer:
    """Running mean and variance of observations (parallel Welford over batches)."""

    mean: jax.Array  # [obs_size]
    var: jax.Array  # [obs_size]
    count: jax.Array  # scalar float32

    @classmethod
    def create(cls, obs_size: int) -> "ObsNormalizer":
        return cls(jnp.zeros((obs_size,)), jnp.ones((obs_size,)), jnp.float32(0.0))

    def __call__(self, obs):
        return jnp.clip((obs - self.mean) / jnp.sqrt(self.var + 1e-8), -OBS_CLIP, OBS_CLIP)

    def update(self, obs) -> "ObsNormalizer":
        """The statistics of everything seen so far and obs [..., obs_size]."""
        x = obs.reshape(-1, obs.shape[-1])
        n = jnp.float32(x.shape[0])
        m, v = jnp.mean(x, 0), jnp.var(x, 0)
        total = self.count + n
        delta = m - self.mean
        mean = self.mean + delta * n / total
        var = (self.var * self.count + v * n + jnp.square(delta) * self.count * n / total) / total
        return ObsNormalizer(mean, var, total)


def baseline_features(obs):
    """rllab's LinearFeatureBaseline features of obs [..., T, obs_size]: obs, obs^2 (clipped to +-10), the
    time step t / 100 and its square and cube, and 1: [..., T, 2 * obs_size + 4]."""
    o = jnp.clip(obs, -OBS_CLIP, OBS_CLIP)
    T = obs.shape[-2]
    t = jnp.broadcast_to((jnp.arange(T, dtype=jnp.float32) / 100.0)[:, None], obs.shape[:-1] + (1,))
    return jnp.concatenate([o, jnp.square(o), t, jnp.square(t), t ** 3, jnp.ones_like(t)], axis=-1)


def cholesky_solve(a, b):
    """x with a x = b for a symmetric positive-definite a [n, n], b [n], by a Cholesky factorisation in plain
    JAX (NaN where a is not positive definite). XLA's CPU LAPACK kernels, batched under vmap inside a
    compiled loop, can deadlock their thread pool on a small machine; this never calls them."""
    n = a.shape[0]
    idx = jnp.arange(n)

    def column(j, low):
        row = low[j]
        d = jnp.sqrt(a[j, j] - jnp.sum(jnp.where(idx < j, row * row, 0.0)))
        off = (a[:, j] - jnp.sum(jnp.where(idx[None] < j, low * row[None], 0.0), axis=1)) / d
        col = jnp.where(idx > j, off, jnp.where(idx == j, d, 0.0))
        return low.at[:, j].set(col)

    low = jax.lax.fori_loop(0, n, column, jnp.zeros_like(a))

    def forward(i, y):
        return y.at[i].set((b[i] - jnp.sum(jnp.where(idx < i, low[i] * y, 0.0))) / low[i, i])

    y = jax.lax.fori_loop(0, n, forward, jnp.zeros_like(b))

    def backward(k, x):
        i = n - 1 - k
        return x.at[i].set((y[i] - jnp.sum(jnp.where(idx > i, low[:, i] * x, 0.0))) / low[i, i])

    return jax.lax.fori_loop(0, n, backward, jnp.zeros_like(b))


def fit_linear_baseline(features, returns, reg: float = 1e-5):
    """Ridge regression of returns [N] on features [N, F] (rllab's baseline, whose regulariser grows
    tenfold until the solve is finite): weights [F]."""
    a = features.T @ features
    b = features.T @ returns
    eye = jnp.eye(a.shape[0], dtype=a.dtype)
    # Up to five tries, as rllab does; the first finite solution is kept.
    sols = jnp.stack([cholesky_solve(a + reg * 10.0 ** i * eye, b) for i in range(5)])
    ok = jnp.all(jnp.isfinite(sols), axis=-1)
    idx = jnp.argmax(ok)
    return jnp.where(jnp.any(ok), sols[idx], jnp.zeros_like(b))


def init_policy(key, obs_size: int, action_size: int, hidden_sizes, init_std: float = 1.0):
    model = GaussianMLP(action_size=action_size, hidden_sizes=tuple(hidden_sizes), init_std=init_std)
    params = model.init(key, jnp.zeros((obs_size,)))["params"]
    return model, params


__all__ = ["GaussianMLP", "ObsNormalizer", "baseline_features", "cholesky_solve", "entropy", "fit_linear_baseline", "init_policy", "kl",
           "log_prob"]
