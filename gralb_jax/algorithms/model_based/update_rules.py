"""Update rules u_psi (paper section 2): how a model adapts to its last M transitions.

Each learner is a bundle of pure functions over pytrees:

- `init(key) -> params`: {'theta': network weights, 'psi': learned step sizes (GrBAL only)}.
- `adapt(params, norm, window) -> Adapted`: theta' = u_psi(tau(t-M, t-1), theta).
- `loss(adapted, norm, window) -> scalar`: masked one-step MSE on normalised state changes, i.e. the
  negative log-likelihood of Eq. 2 under a fixed-variance Gaussian (up to constants).
- `train_loss(params, norm, window[M+K]) -> (loss, aux)`: the meta-objective of Eq. 1 for one
  window: adapt on the first M transitions, evaluate on the next K.
- `predict(theta, norm, carry, obs, act) -> (next_obs, carry)`: one model step, for the planner.

GrBAL: one gradient step, Eq. 3, with a learnable per-tensor step size psi (Algorithm 1, line 14),
second order by default. ReBAL: a recurrent model whose hidden state after the window is the
adaptation, trained by truncated backpropagation through the M + K window. MB: no adaptation.
MB+DE: MB's training; at test time one gradient step with a fixed step size on the last M.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from gralb_jax.errors import GralbError
from gralb_jax.fields import Checked, FieldError, setting
from gralb_jax.models.dynamics import init_mlp, init_recurrent
from gralb_jax.models.fused_rollout import make_mlp_rollout
from gralb_jax.models.normalizer import Normalizer
from gralb_jax.transitions import Transitions


@struct.dataclass
class Adapted:
    """Adapted model: weights theta' and the recurrent state after the window (() for MLPs)."""

    theta: Any
    carry: Any


class Learner(NamedTuple):
    name: str
    init: Callable
    adapt: Callable
    loss: Callable
    train_loss: Callable
    predict: Callable
    unadapted: Callable  # params -> Adapted with no adaptation (the pre-update model)
    train_window: int  # M + K (MB: 1)
    # MLP learners: (theta, norm, reward_fn) -> rollout_fn for `planners.plan`, the horizon as one
    # Pallas kernel (gralb_jax.models.fused_rollout); None for recurrent models.
    fused_rollout: Callable | None = None
    # GrBAL: (params, norm, window[M+K]) -> the norm of the inner gradient on the window's first M.
    inner_grad_norm: Callable | None = None
    # GrBAL: params -> the step sizes the inner step uses (psi through its parameterisation).
    step_sizes: Callable | None = None
    # Online adaptation (`adapt_or_keep`) keeps the unadapted model on a window of fewer than
    # `adapt_min` transitions, and with `adapt_guard` where the step raises the window's own loss.
    adapt_min: int = 0
    adapt_guard: bool = False
    # The windows of Algorithm 1's collection and Algorithm 2: adapt on the last M transitions, score the
    # K-step error (make_learner sets them; MB meta-trains on single transitions whatever they are).
    M: int = 0
    K: int = 0


def input_keep(obs_size: int, action_size: int, drop_inputs) -> jax.Array | None:
    """[obs_size + action_size] 1.0 where an input enters the model, 0.0 at the observation entries
    `drop_inputs`; None when every input enters."""
    if not drop_inputs:
        return None
    bad = [i for i in drop_inputs if not 0 <= i < obs_size]
    if bad:
        raise GralbError(f"drop_inputs {bad} are not observation entries (0..{obs_size - 1})")
    return jnp.ones((obs_size + action_size,), jnp.float32).at[jnp.asarray(drop_inputs)].set(0.0)


def _fused_rollout(dtype, keep=None):
    def make(theta, norm, reward_fn, **kernel_options):
        if keep is not None:
            # A dropped input's first-layer weights multiply it by zero: the same model as the masked input.
            first = theta["Dense_0"]
            theta = {**theta, "Dense_0": {**first, "kernel": first["kernel"] * keep[:, None]}}
        return make_mlp_rollout(theta, norm, reward_fn, dtype, **kernel_options)

    return make


def adapt_or_keep(learner: "Learner", params, norm, tr) -> Adapted:
    """Online adaptation that never makes things worse than NaN: the adapted model where every
    adapted weight and state is finite, else the unadapted one (a test-time window far from the
    training data can make one gradient step diverge). Also the unadapted one where the window holds
    fewer than `learner.adapt_min` transitions, and (`learner.adapt_guard`) where the step raises the
    loss on the window it adapted on."""
    adapted = learner.adapt(params, norm, tr)
    ok = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(adapted)] or [jnp.bool_(True)]))
    keep = learner.unadapted(params)
    if learner.adapt_min > 0:
        ok = ok & (jnp.sum(tr.mask) >= learner.adapt_min)
    if learner.adapt_guard:
        ok = ok & (learner.loss(adapted, norm, tr) <= learner.loss(keep, norm, tr))
    return jax.tree.map(lambda a, b: jnp.where(ok, a, b), adapted, keep)


def masked_mean(err, mask):
    """sum(mask * err) / max(sum(mask), 1) over the last axis."""
    return jnp.sum(err * mask, axis=-1) / jnp.maximum(jnp.sum(mask, axis=-1), 1.0)


def _model_input(norm: Normalizer, obs, act, keep):
    x = norm.inputs(obs, act)
    return x if keep is None else x * keep


def _mlp_fns(model, keep=None):
    def predict_delta(theta, norm: Normalizer, obs, act):
        return model.apply({"params": theta}, _model_input(norm, obs, act, keep))

    def loss(adapted: Adapted, norm: Normalizer, tr: Transitions):
        pred = predict_delta(adapted.theta, norm, tr.obs, tr.act)
        err = jnp.mean(jnp.square(pred - norm.delta(tr.obs, tr.next_obs)), axis=-1)
        return masked_mean(err, tr.mask)

    def predict(theta, norm, carry, obs, act):
        return norm.next_obs(obs, predict_delta(theta, norm, obs, act)), carry

    return loss, predict


def gradient_step(loss_fn, theta, step_sizes, norm, tr, first_order: bool):
    """theta - psi * grad L_M(theta) (Eq. 3 as descent on the MSE), psi per weight tensor."""
    grads = jax.grad(lambda th: loss_fn(Adapted(th, ()), norm, tr))(theta)
    if first_order:
        grads = jax.lax.stop_gradient(grads)
    return jax.tree.map(lambda p, g, s: p - s * g, theta, grads, step_sizes)


PSI_PARAMS = ("free", "sigmoid")
PSI_SHAPES = ("tensor", "parameter")


def make_grbal(obs_size, action_size, hidden_sizes, M, K, inner_lr, first_order=False, learn_psi=True,
               dtype=None, psi_param: str = "free", psi_max: float = 1.0, psi_shape: str = "tensor",
               drop_inputs=()) -> Learner:
    """GrBAL: MAML-style one-step adaptation with learned step sizes psi (dtype: the model's compute dtype).

    psi_param: 'free' (psi is the step size, any sign, unbounded) or 'sigmoid' (the step size is
    psi_max * sigmoid(psi): positive and below psi_max). psi_shape: one step size per weight 'tensor'
    (Algorithm 1's default here) or per 'parameter' (Li et al.'s Meta-SGD). drop_inputs: observation
    entries the model does not see (their normalised input is zero).
    """
    if psi_param not in PSI_PARAMS or psi_shape not in PSI_SHAPES:
        raise GralbError(f"psi_param must be one of {list(PSI_PARAMS)} and psi_shape one of {list(PSI_SHAPES)}")
    if psi_param == "sigmoid" and not 0 < inner_lr < psi_max:
        raise GralbError(f"psi_param=sigmoid needs 0 < inner_lr ({inner_lr}) < psi_max ({psi_max})")
    model, _ = init_mlp(jax.random.PRNGKey(0), obs_size, action_size, hidden_sizes, dtype)
    keep = input_keep(obs_size, action_size, drop_inputs)
    loss, predict = _mlp_fns(model, keep)
    raw0 = inner_lr if psi_param == "free" else float(jnp.log(inner_lr / (psi_max - inner_lr)))

    def init(key):
        _, theta = init_mlp(key, obs_size, action_size, hidden_sizes)
        shape = (lambda w: ()) if psi_shape == "tensor" else (lambda w: w.shape)
        psi = jax.tree.map(lambda w: jnp.full(shape(w), raw0, jnp.float32), theta)
        return {"theta": theta, "psi": psi}

    def step_sizes(params):
        psi = params["psi"] if learn_psi else jax.lax.stop_gradient(params["psi"])
        return psi if psi_param == "free" else jax.tree.map(lambda p: psi_max * jax.nn.sigmoid(p), psi)

    def adapt(params, norm, tr):
        theta = gradient_step(loss, params["theta"], step_sizes(params), norm, tr, first_order)
        return Adapted(theta, ())

    def unadapted(params):
        return Adapted(params["theta"], ())

    def train_loss(params, norm, window: Transitions):
        past, future = window[:M], window[M:]
        post = loss(adapt(params, norm, past), norm, future)
        pre = jax.lax.stop_gradient(loss(unadapted(params), norm, future))
        return post, {"loss_pre": pre, "loss_post": post}

    def inner_grad_norm(params, norm, window: Transitions):
        grads = jax.grad(lambda th: loss(Adapted(th, ()), norm, window[:M]))(params["theta"])
        return jnp.sqrt(sum(jnp.sum(jnp.square(g)) for g in jax.tree.leaves(grads)))

    return Learner("grbal", init, adapt, loss, train_loss, predict, unadapted, M + K, _fused_rollout(dtype, keep),
                   inner_grad_norm, step_sizes)


def make_mb(obs_size, action_size, hidden_sizes, dynamic_eval=False, M=0, inner_lr=0.0, dtype=None,
            drop_inputs=()) -> Learner:
    """MB (no adaptation) or, with dynamic_eval, MB+DE: same training, a fixed-size test-time step.

    Training samples single transitions (a window of 1), so `batch_size` counts transitions.
    """
    model, _ = init_mlp(jax.random.PRNGKey(0), obs_size, action_size, hidden_sizes, dtype)
    keep = input_keep(obs_size, action_size, drop_inputs)
    loss, predict = _mlp_fns(model, keep)

    def init(key):
        _, theta = init_mlp(key, obs_size, action_size, hidden_sizes)
        return {"theta": theta}

    def unadapted(params):
        return Adapted(params["theta"], ())

    def adapt(params, norm, tr):
        if not dynamic_eval:
            return unadapted(params)
        sizes = jax.tree.map(lambda _: jnp.float32(inner_lr), params["theta"])
        return Adapted(gradient_step(loss, params["theta"], sizes, norm, tr, True), ())

    def train_loss(params, norm, window):
        value = loss(unadapted(params), norm, window)
        return value, {"loss_pre": value, "loss_post": value}

    name = "mbde" if dynamic_eval else "mb"
    return Learner(name, init, adapt, loss, train_loss, predict, unadapted, 1, _fused_rollout(dtype, keep))


def make_rebal(obs_size, action_size, hidden_size, cell, M, K, drop_inputs=()) -> Learner:
    """ReBAL: the recurrent hidden state after the last M transitions is the adapted model."""
    model, _ = init_recurrent(jax.random.PRNGKey(0), obs_size, action_size, hidden_size, cell)
    keep = input_keep(obs_size, action_size, drop_inputs)
    carry0 = model.initial_carry()

    def init(key):
        _, theta = init_recurrent(key, obs_size, action_size, hidden_size, cell)
        return {"theta": theta}

    def run(theta, norm, carry, tr: Transitions):
        """Teacher-forced scan over the window; masked entries leave the carry unchanged."""

        def body(c, x):
            obs, act, nxt, m = x
            c_new, pred = model.apply({"params": theta}, c, _model_input(norm, obs, act, keep))
            c = jax.tree.map(lambda a, b: jnp.where(m > 0, a, b), c_new, c)
            err = jnp.mean(jnp.square(pred - norm.delta(obs, nxt)))
            return c, err

        return jax.lax.scan(body, carry, (tr.obs, tr.act, tr.next_obs, tr.mask))

    def adapt(params, norm, tr):
        carry, _ = run(params["theta"], norm, carry0, tr)
        return Adapted(params["theta"], carry)

    def unadapted(params):
        return Adapted(params["theta"], carry0)

    def loss(adapted, norm, tr):
        _, err = run(adapted.theta, norm, adapted.carry, tr)
        return masked_mean(err, tr.mask)

    def train_loss(params, norm, window):
        past, future = window[:M], window[M:]
        post = loss(adapt(params, norm, past), norm, future)
        pre = jax.lax.stop_gradient(loss(unadapted(params), norm, future))
        return post, {"loss_pre": pre, "loss_post": post}

    def predict(theta, norm, carry, obs, act):
        carry, delta = model.apply({"params": theta}, carry, _model_input(norm, obs, act, keep))
        return norm.next_obs(obs, delta), carry

    return Learner("rebal", init, adapt, loss, train_loss, predict, unadapted, M + K)


MODEL_BASED = ("grbal", "rebal", "mb", "mbde")
MODEL_DTYPES = ("float32", "bfloat16", "float16")


@dataclasses.dataclass(frozen=True)
class LearnerConfig(Checked):
    """What `make_learner` needs: the algorithm, the model, M and K, and the adaptation step."""

    algo: str = setting("grbal", ("choice", MODEL_BASED), "the update rule (set by the run's algorithm)", fixed=True)
    hidden_sizes: tuple = setting((512, 512, 512), ("sizes",), "the MLP model's layers", only=("grbal", "mb", "mbde"))
    M: int = setting(16, ("int", 1), "past transitions the model adapts on")
    K: int = setting(16, ("int", 1), "future transitions the adapted model is scored on")
    inner_lr: float = setting(0.01, ("float>", 0.0), "GrBAL's initial step size psi, or MB+DE's fixed one",
                             only=("grbal", "mb", "mbde"))
    first_order: bool = setting(False, ("bool",), "GrBAL: first-order meta-gradient", only=("grbal",))
    learn_psi: bool = setting(True, ("bool",), "GrBAL: meta-learn the step size psi", only=("grbal",))
    psi_param: str = setting("sigmoid", ("choice", ("free", "sigmoid")),
                             "GrBAL's step size: psi_max * sigmoid(psi), positive and bounded ('sigmoid'), or "
                             "psi itself, any sign ('free', Eq. 3 as the reference code has it)", only=("grbal",))
    psi_max: float = setting(1.0, ("float>", 0.0), "the bound of psi_param=sigmoid", only=("grbal",))
    psi_shape: str = setting("tensor", ("choice", ("tensor", "parameter")), "a step size per weight 'tensor' or "
                             "per 'parameter'", only=("grbal",))
    rnn_hidden: int = setting(256, ("int", 1), "ReBAL's recurrent width", only=("rebal",))
    rnn_cell: str = setting("gru", ("choice", ("gru", "lstm")), "ReBAL's cell", only=("rebal",))
    # float32 weights either way: bfloat16 (bf16 matmuls) or float16 (fp16 matmuls, TF32's 10-bit mantissa
    # at bf16's speed; evaluation and planning only: meta-training has no loss scaling).
    model_dtype: str = setting("float32", ("choice", MODEL_DTYPES), "compute dtype of the MLP model")
    model_inputs: str = setting("bounded", ("choice", ("all", "bounded")),
                                "the model's input: 'all' observation entries, or 'bounded' ones (without the "
                                "env's absolute positions, kept for the reward)")
    adapt_min: int = setting(0, ("int", 0), "online: keep the unadapted model on windows of fewer transitions",
                            only=("grbal", "rebal", "mbde"))
    adapt_guard: bool = setting(False, ("bool",), "online: keep the unadapted model where the step raises the "
                                "window's own loss", only=("grbal", "rebal", "mbde"))

    def check(self):
        if self.algo == "grbal" and self.psi_param == "sigmoid" and not 0 < self.inner_lr < self.psi_max:
            raise FieldError("psi_param", f"config field psi_param=sigmoid needs 0 < inner_lr ({self.inner_lr}) "
                                          f"< psi_max ({self.psi_max})")
        if self.adapt_min > self.M:
            raise FieldError("adapt_min", f"config field adapt_min={self.adapt_min}: must be between 0 and M = "
                                          f"{self.M}")
        if self.model_dtype != "float32" and self.algo == "rebal":
            raise FieldError("model_dtype", f"config field model_dtype={self.model_dtype}: for the MLP models "
                                            "(grbal, mb, mbde), not rebal")


def make_learner(cfg: LearnerConfig, obs_size: int, action_size: int, unbounded_obs: tuple = ()) -> Learner:
    """The learner of cfg.algo (grbal, rebal, mb, mbde) for observations [obs_size], actions [action_size];
    with model_inputs='bounded' the observation entries `unbounded_obs` (an env's absolute positions) are
    left out of the model's input. The learner carries cfg's M and K (the windows it adapts on and is scored
    on: Algorithm 1's and Algorithm 2's)."""
    dtype = None if cfg.model_dtype == "float32" else jnp.dtype(cfg.model_dtype)  # None: the inputs' dtype
    online = dict(adapt_min=cfg.adapt_min, adapt_guard=cfg.adapt_guard, M=cfg.M, K=cfg.K)
    drop = tuple(unbounded_obs) if cfg.model_inputs == "bounded" else ()
    if cfg.algo == "grbal":
        return make_grbal(obs_size, action_size, cfg.hidden_sizes, cfg.M, cfg.K, cfg.inner_lr, cfg.first_order,
                          cfg.learn_psi, dtype, cfg.psi_param, cfg.psi_max, cfg.psi_shape, drop)._replace(**online)
    if cfg.algo == "rebal":
        return make_rebal(obs_size, action_size, cfg.rnn_hidden, cfg.rnn_cell, cfg.M, cfg.K, drop)._replace(**online)
    if cfg.algo == "mb":
        return make_mb(obs_size, action_size, cfg.hidden_sizes, dtype=dtype, drop_inputs=drop)._replace(M=cfg.M, K=cfg.K)
    return make_mb(obs_size, action_size, cfg.hidden_sizes, dynamic_eval=True, M=cfg.M, inner_lr=cfg.inner_lr,
                   dtype=dtype, drop_inputs=drop)._replace(**online)


__all__ = ["Adapted", "Learner", "LearnerConfig", "MODEL_BASED", "MODEL_DTYPES", "PSI_PARAMS", "PSI_SHAPES", "adapt_or_keep",
           "gradient_step", "input_keep", "make_grbal", "make_learner", "make_mb", "make_rebal", "masked_mean"]
