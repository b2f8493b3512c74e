"""Planners over a learned model: MPPI (Williams et al.) and random shooting (paper section 3).

A planner sees only observations. `step_fn(carry, obs, act) -> (next_obs, carry)` is the (adapted)
model and `reward_fn(obs, act, next_obs)` the env's reward on predicted observations. Rollouts of
all candidate action sequences are one `lax.scan` over the horizon, vmapped over samples; vmap
the planner over environments so each plans with its own adapted model.

`PLANNERS` is the registry of planner kinds: `kind(key, cfg, rollout_fn, obs0, carry0, mean) -> (action
[A], next mean [H, A], best predicted return)` with `rollout_fn(obs0, carry0, actions [N, H, A]) ->
returns [N]`. A new planner (CEM, say) is one such function and one line here; the configs' `planner`
field and `PlannerConfig.kind` accept every registered name.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from gralb_jax.fields import Checked, setting

ROLLOUTS = ("scan", "fused")
TEMPERATURE_SCALES = ("absolute", "std")


@dataclasses.dataclass(frozen=True)
class PlannerConfig(Checked):
    """A planner: its kind (a name of PLANNERS), n_A candidates over a horizon H, and MPPI's settings."""

    kind: str = setting("mppi", ("choice", lambda: PLANNERS), "'mppi', or 'rs' (random shooting)")
    num_samples: int = setting(1000, ("int", 1), "n_A")
    horizon: int = setting(10, ("int", 1), "H")
    # MPPI's lambda as a fraction of the spread (std) of the candidates' predicted returns: the same
    # setting means the same selectivity in every env, whatever its reward scale (docs/definitions.md).
    temperature: float = setting(0.1, ("float>", 0.0), "MPPI's lambda: in units of return, or of the returns' std")
    temperature_scale: str = setting("std", ("choice", TEMPERATURE_SCALES),
                                     "'absolute', or 'std' (lambda = temperature x std of the candidates' returns)")
    noise_std: float = setting(0.5, ("float", 0.0), "MPPI's exploration noise, in normalised action units")
    num_iterations: int = setting(1, ("int", 1), "MPPI's refinement iterations per control step")
    unroll: int = setting(1, ("int", 1), "unroll of the horizon's lax.scan (>= H: straight-line code, no loop)")
    # 'fused' (MLP models only) is built by the caller, who knows the model (gralb_jax.models.fused_rollout).
    rollout: str = setting("scan", ("choice", ROLLOUTS),
                           "'scan': the model's step in a lax.scan over H; 'fused': the MLP's horizon as one Pallas kernel")


def rollout_returns(step_fn, reward_fn, obs0, carry0, actions, unroll: int = 1):
    """Sum of predicted rewards of each action sequence; actions [N, H, A] -> returns [N]."""

    def one(seq):
        # The return is summed in the carry, not stacked per step and reduced after: one fewer kernel
        # (a dynamic-update-slice) per horizon step on the GPU.
        def body(c, a):
            obs, carry, ret = c
            nxt, carry = step_fn(carry, obs, a)
            return (nxt, carry, ret + reward_fn(obs, a, nxt)), None

        ret0 = jnp.zeros(jax.eval_shape(reward_fn, obs0, seq[0], obs0).shape, jnp.float32)
        return jax.lax.scan(body, (obs0, carry0, ret0), seq, unroll=unroll)[0][2]

    return jax.vmap(one)(actions)


def _finite_or_worst(ret):
    """Predicted returns with non-finite ones (a diverged model on some candidates) set to -inf, so
    they never win; and whether any candidate is finite."""
    ok = jnp.isfinite(ret)
    return jnp.where(ok, ret, -jnp.inf), jnp.any(ok)


def mppi_weights(ret, any_ok, temperature: float, scale: str):
    """Softmax weights [N] of returns [N] (non-finite as -inf) at temperature lambda, and the top return.

    Returns are shifted by the best and, under the 'std' scale, divided by their spread before
    exponentiation, so a model that predicts returns near the float32 limit (a diverged adaptation)
    still gives finite weights; with no finite candidate the weights are uniform and unused.
    """
    top = jnp.max(ret)
    adv = jnp.where(any_ok, ret - top, 0.0)  # <= 0; -inf for non-finite candidates
    finite = jnp.isfinite(adv)
    if scale == "std":
        # Std of the finite advantages, computed on rescaled values so that it cannot overflow.
        span = jnp.max(jnp.where(finite, -adv, 0.0))
        unit = jnp.where(span > 0, span, 1.0)
        z = jnp.where(finite, adv / unit, 0.0)
        n = jnp.maximum(jnp.sum(finite), 1)
        mu = jnp.sum(z) / n
        sd = jnp.sqrt(jnp.sum(jnp.where(finite, jnp.square(z - mu), 0.0)) / n)
        logits = jnp.where(finite, z / (temperature * jnp.maximum(sd, 1e-6 / unit)), -jnp.inf)
    else:
        logits = jnp.where(finite, adv / temperature, -jnp.inf)
    return jax.nn.softmax(logits), top


def init_plan(cfg: PlannerConfig, action_size: int):
    """Initial warm-start mean [H, A]."""
    return jnp.zeros((cfg.horizon, action_size), jnp.float32)


def random_shooting(key, cfg: PlannerConfig, rollout_fn, obs0, carry0, mean):
    """The first action of the best of n_A uniform random action sequences; the warm start is unused."""
    H, A = mean.shape
    acts = jax.random.uniform(key, (cfg.num_samples, H, A), minval=-1.0, maxval=1.0)
    ret, any_ok = _finite_or_worst(rollout_fn(obs0, carry0, acts))
    best = jnp.argmax(ret)
    return jnp.where(any_ok, acts[best, 0], 0.0), mean, ret[best]


def mppi(key, cfg: PlannerConfig, rollout_fn, obs0, carry0, mean):
    """MPPI: num_iterations refinements of the mean by softmax-weighted noisy candidates, then the first
    action and the mean shifted by one step (zeros appended) as the next warm start."""
    H, A = mean.shape

    def iterate(mean, k):
        eps = cfg.noise_std * jax.random.normal(k, (cfg.num_samples, H, A))
        eps = eps.at[0].set(0.0)  # keep the current mean among the candidates
        acts = jnp.clip(mean[None] + eps, -1.0, 1.0)
        ret, any_ok = _finite_or_worst(rollout_fn(obs0, carry0, acts))
        w, top = mppi_weights(ret, any_ok, cfg.temperature, cfg.temperature_scale)
        new = jnp.einsum("n,nha->ha", w, acts)
        # No finite candidate: keep the warm-start mean rather than average NaNs.
        return jnp.where(any_ok, new, mean), top

    # Unrolled (num_iterations is a few): even a one-trip scan is a while loop, and a GPU while loop
    # has a fixed cost per trip and splits the step's command buffer (benchmarks/README.md).
    mean, best = jax.lax.scan(iterate, mean, jax.random.split(key, cfg.num_iterations), unroll=True)
    action = mean[0]
    next_mean = jnp.concatenate([mean[1:], jnp.zeros_like(mean[:1])], axis=0)
    return action, next_mean, best[-1]


PLANNERS = {"mppi": mppi, "rs": random_shooting}


def plan(key, cfg: PlannerConfig, step_fn, reward_fn, obs0, carry0, mean, rollout_fn=None):
    """One control step of planner cfg.kind. mean [H, A] is the warm start; returns (action [A], next mean
    [H, A], best return).

    rollout_fn(obs0, carry0, actions [N, H, A]) -> returns [N] replaces the scan rollout of step_fn and
    reward_fn (e.g. `fused_rollout.make_mlp_rollout`, one kernel over the horizon).
    """
    if rollout_fn is None:
        rollout_fn = lambda o, c, acts: rollout_returns(step_fn, reward_fn, o, c, acts, cfg.unroll)
    return PLANNERS[cfg.kind](key, cfg, rollout_fn, obs0, carry0, mean)
