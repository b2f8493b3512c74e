"""MPPI rollouts of an MLP dynamics model as one Pallas (Triton) kernel over the whole horizon.

The scan rollout (`planners.rollout_returns`) runs one GPU kernel per layer and horizon step: at the
paper's test settings about 95 graph nodes a control step, whose launch (0.25 ms on an H100) costs as
much as the kernels at batch 1 (benchmarks/README.md). Each candidate's rollout is
independent of the others, so one program per block of candidates can run all H steps of the model in
registers and on-chip memory, leaving a handful of nodes per control step.

Layout inside the kernel (block of `block_rows` candidates, all dims padded to powers of two, padding
exact: zero weights and biases, unit std):
    obs [R, OP] f32  -> x = (obs - obs_mean) / obs_std, cast to the model dtype
    layer 1:  relu(x @ W1o + a_t @ W1a + b1)          (the input concat as two products)
    hidden:   relu(h @ W + b), column chunk by chunk, through a ping-pong scratch in global memory
    output:   obs += (h @ W_out + b_out) * delta_std + delta_mean
Products take model-dtype inputs with float32 accumulation, as the Flax model does on the GPU.
The kernel returns the predicted observations [H, N, O]; rewards and their sum over the horizon are
computed after it by the env's own `reward_fn`, vmapped over [N, H], so any reward works.

On the CPU the kernel runs in Pallas' interpreter (tests check it against the scan rollout); on the
GPU it compiles through Triton.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plt

from gralb_jax.errors import GralbError
from gralb_jax.models.normalizer import Normalizer


def _pow2(n: int, lo: int = 16) -> int:
    return max(lo, 1 << (int(n) - 1).bit_length())


def _pad2(x, rows: int, cols: int):
    return jnp.pad(x, ((0, rows - x.shape[0]), (0, cols - x.shape[1])))


def _row(v, n: int, fill: float = 0.0):
    return jnp.pad(v.astype(jnp.float32), (0, n - v.shape[0]), constant_values=fill)[None]


def mlp_layers(theta):
    """[(kernel [in, out], bias [out])] of a Flax `MLPDynamics` param tree, input layer first."""
    want = [f"Dense_{i}" for i in range(len(theta))]
    if not theta or sorted(theta) != sorted(want) or any(set(theta[n]) != {"kernel", "bias"} for n in want):
        raise GralbError(f"the fused rollout needs an MLPDynamics param tree (Dense_0..Dense_L), got keys {list(theta)}")
    return [(theta[n]["kernel"], theta[n]["bias"]) for n in want]


def _kernel(*refs, n_hidden: int, horizon: int, chunk: int, dims, dtype, barrier: bool, loop_chunks: bool):
    (obs0_ref, act_ref, om_ref, ois_ref, dm_ref, ds_ref, w1o_ref, w1a_ref, b1_ref), rest = refs[:9], refs[9:]
    mids = [(rest[2 * i], rest[2 * i + 1]) for i in range(n_hidden - 1)]
    wo_ref, bo_ref, out_ref, buf_ref = rest[2 * (n_hidden - 1):]

    def sync():
        if barrier:
            plt.debug_barrier()

    def dense_chunks(h_fn, d_out, bias_ref, dst):
        # Column chunks keep the weight operand of each product within on-chip memory.
        def one(j, carry=None):
            start = j * chunk if isinstance(j, int) else pl.multiple_of(j * chunk, chunk)
            cols = pl.ds(start, chunk)
            y = h_fn(cols) + bias_ref[:, cols]
            buf_ref[dst, :, cols] = jnp.maximum(y, 0.0).astype(buf_ref.dtype)
            return carry

        if loop_chunks:  # a device loop, which Triton software-pipelines (prefetches the next chunk)
            jax.lax.fori_loop(0, d_out // chunk, one, 0)
        else:
            for j in range(d_out // chunk):
                one(j)

    def step(t, obs):
        x = ((obs - om_ref[...]) * ois_ref[...]).astype(dtype)
        a = act_ref[t]

        def first(cols):
            return (jnp.dot(x, w1o_ref[:, cols], preferred_element_type=jnp.float32)
                    + jnp.dot(a, w1a_ref[:, cols], preferred_element_type=jnp.float32))

        dense_chunks(first, dims[0], b1_ref, 0)
        sync()
        src = 0
        for i, (w_ref, b_ref) in enumerate(mids):
            h = buf_ref[src, :, pl.ds(0, dims[i])]
            dense_chunks(lambda cols, h=h, w_ref=w_ref: jnp.dot(h, w_ref[:, cols], preferred_element_type=jnp.float32),
                         dims[i + 1], b_ref, 1 - src)
            sync()
            src = 1 - src
        h = buf_ref[src, :, pl.ds(0, dims[-1])]
        y = jnp.dot(h, wo_ref[...], preferred_element_type=jnp.float32) + bo_ref[...]
        obs = obs + y * ds_ref[...] + dm_ref[...]
        out_ref[t] = obs
        return obs

    obs0 = jnp.broadcast_to(obs0_ref[...], out_ref.shape[1:])
    jax.lax.fori_loop(0, horizon, step, obs0)


def mlp_predict_sequence(theta, norm: Normalizer, obs0, actions, dtype=None, block_rows: int = 32,
                         chunk: int = 64, num_warps: int = 4, num_stages: int = 1, interpret: bool | None = None):
    """Predicted observations [N, H, O] of the MLP model from obs0 [O] under actions [N, H, A].

    dtype: the model's compute dtype (None: float32). Kernel options: block_rows candidates per program,
    weight column chunks of `chunk`, Triton's num_warps and num_stages (above 1 the chunk loops become
    device loops that Triton software-pipelines). interpret: run Pallas' interpreter (default: on any
    backend but the GPU).
    """
    layers = mlp_layers(theta)
    if len(layers) < 2:
        raise GralbError("the fused rollout needs an MLP with at least one hidden layer")
    N, H, A = actions.shape
    O = obs0.shape[-1]
    if obs0.shape != (O,) or layers[0][0].shape[0] != O + A or layers[-1][0].shape[1] != O:
        raise GralbError(f"fused rollout: obs0 {obs0.shape}, actions {actions.shape} do not fit the model's "
                         f"input {layers[0][0].shape[0]} / output {layers[-1][0].shape[1]}")
    if block_rows < 16 or block_rows & (block_rows - 1) or chunk < 16 or chunk & (chunk - 1):
        raise GralbError(f"block_rows ({block_rows}) and chunk ({chunk}) must be powers of two >= 16")
    dtype = jnp.dtype(dtype or jnp.float32)
    if interpret is None:
        interpret = jax.default_backend() != "gpu"

    OP, AP = _pow2(O), _pow2(A)
    hidden = [_pow2(k.shape[1], chunk) for k, _ in layers[:-1]]
    DP = max(hidden)
    NP = -(-N // block_rows) * block_rows

    w1, b1 = layers[0]
    args = [
        _row(obs0, OP),
        # Actions enter normalised, time-major, padded: [H, NP, AP].
        jnp.pad(((actions - norm.act_mean) / norm.act_std).astype(dtype).transpose(1, 0, 2),
                ((0, 0), (0, NP - N), (0, AP - A))),
        _row(norm.obs_mean, OP), _row(1.0 / norm.obs_std, OP, 1.0),
        _row(norm.delta_mean, OP), _row(norm.delta_std, OP, 1.0),
        _pad2(w1[:O], OP, hidden[0]).astype(dtype), _pad2(w1[O:], AP, hidden[0]).astype(dtype), _row(b1, hidden[0]),
    ]
    for i, (w, b) in enumerate(layers[1:-1]):
        args += [_pad2(w, hidden[i], hidden[i + 1]).astype(dtype), _row(b, hidden[i + 1])]
    wo, bo = layers[-1]
    args += [_pad2(wo, hidden[-1], OP).astype(dtype), _row(bo, OP)]

    def full(x):
        return pl.BlockSpec(x.shape, lambda i, nd=x.ndim: (0,) * nd)

    in_specs = [full(a) for a in args]
    in_specs[1] = pl.BlockSpec((H, block_rows, AP), lambda i: (0, i, 0))
    kernel = functools.partial(_kernel, n_hidden=len(hidden), horizon=H, chunk=chunk, dims=tuple(hidden),
                               dtype=dtype, barrier=not interpret, loop_chunks=num_stages > 1)
    traj, _ = pl.pallas_call(
        kernel,
        out_shape=(jax.ShapeDtypeStruct((H, NP, OP), jnp.float32), jax.ShapeDtypeStruct((2, NP, DP), dtype)),
        grid=(NP // block_rows,),
        in_specs=in_specs,
        out_specs=(pl.BlockSpec((H, block_rows, OP), lambda i: (0, i, 0)),
                   pl.BlockSpec((2, block_rows, DP), lambda i: (0, i, 0))),
        # Named TritonCompilerParams in older JAX releases.
        compiler_params=(getattr(plt, "CompilerParams", None) or plt.TritonCompilerParams)(
            num_warps=num_warps, num_stages=num_stages),
        interpret=interpret,
        name="gralb_mlp_rollout",
    )(*args)
    return traj[:, :N, :O].transpose(1, 0, 2)


def make_mlp_rollout(theta, norm: Normalizer, reward_fn, dtype=None, **kernel_options):
    """`rollout(obs0, carry0, actions [N, H, A]) -> returns [N]`: a drop-in for `planners.rollout_returns`
    with the model fixed, for MLP learners (carry0 is unused: ())."""

    def rollout(obs0, carry0, actions):
        del carry0
        nxt = mlp_predict_sequence(theta, norm, obs0, actions, dtype, **kernel_options)  # [N, H, O]
        prev = jnp.concatenate([jnp.broadcast_to(obs0, nxt[:, :1].shape), nxt[:, :-1]], axis=1)
        # vmapped like the scan rollout's calls, so a reward written for one transition works as is.
        return jnp.sum(jax.vmap(jax.vmap(reward_fn))(prev, actions, nxt).astype(jnp.float32), axis=1)

    return rollout


__all__ = ["make_mlp_rollout", "mlp_layers", "mlp_predict_sequence"]
