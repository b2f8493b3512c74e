"""Dynamics models (Flax): the network predicts the normalised change of state.

The transition model is Gaussian with fixed variance (appendix B), so maximum likelihood is the
mean squared error on normalised state differences.
"""

from __future__ import annotations

from typing import Any, Sequence

import flax.linen as nn
import jax.numpy as jnp


class MLPDynamics(nn.Module):
    """x [..., obs+act] (normalised) -> normalised delta [..., obs_size]. Reference: 3 x 512 ReLU."""

    obs_size: int
    hidden_sizes: Sequence[int] = (512, 512, 512)
    dtype: Any = None  # compute dtype of the layers (None: that of inputs and weights); output keeps x's dtype

    @nn.compact
    def __call__(self, x):
        init = nn.initializers.xavier_uniform()
        out_dtype = x.dtype
        for h in self.hidden_sizes:
            x = nn.relu(nn.Dense(h, kernel_init=init, dtype=self.dtype)(x))
        return nn.Dense(self.obs_size, kernel_init=init, dtype=self.dtype)(x).astype(out_dtype)


class RecurrentDynamics(nn.Module):
    """One recurrent step: (carry, x [obs+act]) -> (carry, normalised delta [obs_size]).

    The hidden state summarises the transitions seen so far; it is ReBAL's adaptation.
    """

    obs_size: int
    hidden_size: int = 256
    cell: str = "gru"

    def setup(self):
        if self.cell == "gru":
            self.rnn = nn.GRUCell(features=self.hidden_size)
        elif self.cell == "lstm":
            self.rnn = nn.OptimizedLSTMCell(features=self.hidden_size)
        else:
            raise ValueError(f"unknown recurrent cell {self.cell!r}; use 'gru' or 'lstm'")
        self.head = nn.Dense(self.obs_size, kernel_init=nn.initializers.xavier_uniform())

    def __call__(self, carry, x):
        carry, h = self.rnn(carry, x)
        return carry, self.head(h)

    def initial_carry(self, batch_shape=()):
        z = jnp.zeros(batch_shape + (self.hidden_size,))
        return z if self.cell == "gru" else (z, z)


def init_mlp(key, obs_size: int, action_size: int, hidden_sizes, dtype=None):
    model = MLPDynamics(obs_size=obs_size, hidden_sizes=tuple(hidden_sizes), dtype=dtype)
    params = model.init(key, jnp.zeros((obs_size + action_size,)))["params"]
    return model, params


def init_recurrent(key, obs_size: int, action_size: int, hidden_size: int, cell: str):
    model = RecurrentDynamics(obs_size=obs_size, hidden_size=hidden_size, cell=cell)
    carry = model.initial_carry() if cell == "gru" else (jnp.zeros((hidden_size,)),) * 2
    params = model.init(key, carry, jnp.zeros((obs_size + action_size,)))["params"]
    return model, params


def count_macs(hidden_sizes, obs_size: int, action_size: int) -> int:
    """Multiply-adds of one MLP forward pass for one input."""
    sizes = [obs_size + action_size, *hidden_sizes, obs_size]
    return int(sum(a * b for a, b in zip(sizes[:-1], sizes[1:], strict=True)))


