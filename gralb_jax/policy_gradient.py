"""The update rules of the model-free baselines: policy rollouts in a batched env, generalised advantage
estimation, the conjugate-gradient solve, TRPO's natural-gradient step with its KL-constrained line search
(Schulman et al. 2015), and MAML-RL's inner policy-gradient step (Finn et al. 2017).

Every function is pure and works on pytrees of parameters; vectors of the natural-gradient step are the
parameters flattened with `jax.flatten_util.ravel_pytree`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct
from jax.flatten_util import ravel_pytree

from gralb_jax.envs import vmap_episodes
from gralb_jax.fields import Checked, setting
from gralb_jax.models import policy as pol
from gralb_jax.numerics import all_finite


@dataclasses.dataclass(frozen=True)
class PolicyConfig(Checked):
    """The Gaussian MLP policy and the step of TRPO (and of MAML-RL's outer and inner steps)."""

    hidden_sizes: tuple = setting((64, 64), ("sizes",), "the Gaussian MLP policy's tanh layers")
    init_std: float = setting(1.0, ("float>", 0.0), "the policy's initial action std")
    max_kl: float = setting(0.05, ("float>", 0.0), "TRPO's bound on the mean KL(old || new) of a step (the "
                            "tables' TRPO LR)")
    discount: float = setting(0.99, ("unit>",))
    gae_lambda: float = setting(0.97, ("unit",))
    cg_iters: int = setting(10, ("int", 1), "conjugate-gradient iterations of the natural-gradient solve")
    cg_damping: float = setting(1e-2, ("float", 0.0))
    backtrack_ratio: float = setting(0.8, ("unit>",), "the line search's step shrink")
    max_backtracks: int = setting(15, ("int", 1), "the line search's steps")
    inner_lr: float = setting(0.1, ("float>", 0.0), "MAML-RL's inner policy-gradient step size")


class Policy:
    """The Gaussian MLP policy of a PolicyConfig for an env's sizes: `init(key)`, `dist(params, obs_norm, obs)`."""

    def __init__(self, cfg: PolicyConfig, obs_size: int, action_size: int):
        self.cfg, self.obs_size, self.action_size = cfg, obs_size, action_size
        self.module = pol.GaussianMLP(action_size=action_size, hidden_sizes=tuple(cfg.hidden_sizes),
                                      init_std=cfg.init_std)

    def init(self, key):
        return self.module.init(key, jnp.zeros((self.obs_size,)))["params"]

    def dist(self, params, obs_norm: pol.ObsNormalizer, obs):
        """(mean [..., A], log_std [A]) at raw observations obs [..., O]."""
        return self.module.apply({"params": params}, obs_norm(obs))

    def act(self, params, obs_norm: pol.ObsNormalizer, obs, key, deterministic):
        """An action [A] at obs [O]: a sample, or the mean where `deterministic` (a traced bool)."""
        mean, log_std = self.dist(params, obs_norm, obs)
        return jnp.where(deterministic, mean, mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape))


@struct.dataclass
class PolicyState:
    """A policy-gradient run's state (TRPO, MAML-RL)."""

    params: dict
    obs_norm: pol.ObsNormalizer
    iteration: jax.Array  # int32, completed iterations
    env_steps: jax.Array  # float32, env steps used so far (float: 2^31 would not hold long runs' counts)
    key: jax.Array
    # The linear feature baseline fitted on the last iteration's paths: its weights [2 * obs_size + 4] and the
    # normaliser its features were computed with (TRPO predicts with them before it refits; zeros before the
    # first fit).
    baseline: jax.Array
    baseline_norm: pol.ObsNormalizer


def init_state(policy: "Policy", key) -> PolicyState:
    key_params, key = jax.random.split(key)
    norm = pol.ObsNormalizer.create(policy.obs_size)
    return PolicyState(policy.init(key_params), norm, jnp.int32(0), jnp.float32(0.0), key,
                       jnp.zeros((2 * policy.obs_size + 4,), jnp.float32), norm)


def finish_iteration(state: PolicyState, params, obs, key, steps: int, metrics: dict, baseline=None):
    """(the state after an iteration's step to params that used `steps` env steps and saw observations obs
    [N, O], the iteration's metrics): the observation normaliser refitted on obs, the counters advanced, the
    baseline's weights replaced by `baseline` where given (fitted under the iteration's normaliser)."""
    env_steps = state.env_steps + jnp.float32(steps)
    log_std = params["log_std"]
    metrics = {**metrics, "env_steps": env_steps, "policy_std_mean": jnp.mean(jnp.exp(log_std)),
               "entropy": pol.entropy(log_std), "params_finite": all_finite(params).astype(jnp.float32)}
    new = state.replace(params=params, obs_norm=state.obs_norm.update(obs), iteration=state.iteration + 1,
                        env_steps=env_steps, key=key, baseline=state.baseline if baseline is None else baseline,
                        baseline_norm=state.baseline_norm if baseline is None else state.obs_norm)
    return new, metrics


@struct.dataclass
class Paths:
    """Rollouts of a policy: obs [..., T, O] (the observation each action was taken at), act [..., T, A]
    (the sampled action, before the env clips it to [-1, 1]), reward [..., T]; diverged [..., T] the env's
    flag of a step whose physics diverged and was reset (None where not recorded)."""

    obs: jax.Array
    act: jax.Array
    reward: jax.Array
    diverged: jax.Array | None = None


def _policy_rollout_parts(env, policy, episode_length: int):
    """(start, run) of one episode: start(key, task) -> (reset state, action keys [T]);
    run(start's output, params, obs_norm, deterministic) -> Paths."""

    def start(key, task):
        key_reset, key_act = jax.random.split(key)
        return env.reset(key_reset, task), jax.random.split(key_act, episode_length)

    def run(started, params, obs_norm, deterministic):
        s0, keys = started

        def body(s, key_t):
            act = policy.act(params, obs_norm, s.obs, key_t, deterministic)
            s1 = env.step(s, jnp.clip(act, -1.0, 1.0))
            return s1, (s.obs, act, s1.reward, s1.diverged)

        _, (obs, act, rew, diverged) = jax.lax.scan(body, s0, keys)
        return Paths(obs, act, rew, diverged)

    return start, run


def make_policy_rollout(env, policy, episode_length: int):
    """`rollout(key, params, obs_norm, task, deterministic) -> Paths` of one episode (leaves [T, ...]):
    actions from `policy.act` (a sample, or the mean with `deterministic`), clipped to [-1, 1] for the env."""
    start, run = _policy_rollout_parts(env, policy, episode_length)

    def rollout(key, params, obs_norm, task, deterministic=False):
        return run(start(key, task), params, obs_norm, deterministic)

    return rollout


def make_batched_policy_rollout(env, policy, episode_length: int, params_axis: int | None = None):
    """`make_policy_rollout`'s rollout vmapped over (keys [N], tasks [N]) and, with params_axis 0, params:
    `rollout(keys, params, obs_norm, tasks, deterministic) -> Paths` (leaves [N, T, ...]), its resets and episodes
    in two vmaps (`envs.vmap_episodes`: vmap then batches the episode's body once)."""
    episodes = vmap_episodes(*_policy_rollout_parts(env, policy, episode_length), (params_axis, None, None))

    def rollout(keys, params, obs_norm, tasks, deterministic=False):
        return episodes((keys, tasks), params, obs_norm, deterministic)

    return rollout


# ---- advantages --------------------------------------------------------------------------------

def discounted_returns(reward, discount: float):
    """sum_{k >= t} discount^(k - t) r_k along the last axis of reward [..., T]."""
    def body(acc, r):
        acc = r + discount * acc
        return acc, acc

    rev = jnp.moveaxis(reward, -1, 0)[::-1]
    _, out = jax.lax.scan(body, jnp.zeros(rev.shape[1:], reward.dtype), rev)
    return jnp.moveaxis(out[::-1], 0, -1)


def gae(reward, values, discount: float, lam: float):
    """Generalised advantage estimates [..., T] of rewards [..., T] and values [..., T + 1] (values[..., T]
    is the value after the last step: 0 where the episode ends there)."""
    deltas = reward + discount * values[..., 1:] - values[..., :-1]
    return discounted_returns(deltas, discount * lam)


def fit_baseline(obs_norm, paths: Paths, discount: float):
    """rllab's linear feature baseline fitted in closed form to the discounted returns of all of `paths`
    [..., T]: weights [2 * O + 4]."""
    feats = pol.baseline_features(obs_norm(paths.obs))
    rets = discounted_returns(paths.reward, discount)
    return pol.fit_linear_baseline(feats.reshape(-1, feats.shape[-1]), rets.reshape(-1))


def baseline_advantages(obs_norm, paths: Paths, weights, discount: float, lam: float):
    """GAE advantages [..., T] of paths [..., T] with the linear baseline of `weights` as the value function;
    episodes end at T (the time features let the baseline see it)."""
    values = pol.baseline_features(obs_norm(paths.obs)) @ weights
    values = jnp.concatenate([values, jnp.zeros(values.shape[:-1] + (1,), values.dtype)], axis=-1)
    return gae(paths.reward, values, discount, lam)


def linear_baseline_advantages(obs_norm, paths: Paths, discount: float, lam: float):
    """Advantages [..., T] with the baseline fitted to these same paths (MAML-RL's per-task baseline: a task's
    paths are all there is of it, as ProMP's sample processor fits then predicts)."""
    return baseline_advantages(obs_norm, paths, fit_baseline(obs_norm, paths, discount), discount, lam)


def centred(adv):
    """Advantages with mean 0 and standard deviation 1 over all their entries."""
    return (adv - jnp.mean(adv)) / (jnp.std(adv) + 1e-8)


# ---- the natural-gradient step -----------------------------------------------------------------

def conjugate_gradient(matvec, b, iters: int, tol: float = 1e-10):
    """x with matvec(x) ~= b for a symmetric positive-definite matvec, after `iters` CG iterations (stopping
    early once the squared residual is below tol)."""
    def body(_, c):
        x, r, p, rr = c
        go = rr > tol
        ap = matvec(p)
        alpha = jnp.where(go, rr / jnp.maximum(p @ ap, 1e-30), 0.0)
        x, r = x + alpha * p, r - alpha * ap
        rr_new = r @ r
        beta = jnp.where(go, rr_new / jnp.maximum(rr, 1e-30), 0.0)
        return x, r, jnp.where(go, r + beta * p, p), jnp.where(go, rr_new, rr)

    x0 = jnp.zeros_like(b)
    return jax.lax.fori_loop(0, iters, body, (x0, b, b, b @ b))[0]


def trpo_step(surrogate_fn, kl_fn, params, cfg: PolicyConfig):
    """One TRPO step: maximise surrogate_fn(params) subject to kl_fn(params) <= cfg.max_kl.

    kl_fn(p) is the mean KL from the policy the data was sampled with (at `params`) to p. The search
    direction is F^-1 g by conjugate gradient on Fisher-vector products (the Hessian of kl_fn at params,
    damped by cfg.cg_damping); the step is scaled to the KL bound's quadratic estimate, then shrunk by
    backtrack_ratio until the KL is within the bound and the surrogate improves; if no fraction does,
    params are kept. Returns (params, info)."""
    flat, unravel = ravel_pytree(params)
    f_surr = lambda v: surrogate_fn(unravel(v))  # noqa: E731
    f_kl = lambda v: kl_fn(unravel(v))  # noqa: E731
    surr0, g = jax.value_and_grad(f_surr)(flat)
    grad_kl = jax.grad(f_kl)

    def fvp(v):
        return jax.jvp(grad_kl, (flat,), (v,))[1] + cfg.cg_damping * v

    direction = conjugate_gradient(fvp, g, cfg.cg_iters)
    shs = direction @ fvp(direction)
    step = jnp.sqrt(2.0 * cfg.max_kl / jnp.maximum(shs, 1e-30)) * direction
    fractions = cfg.backtrack_ratio ** jnp.arange(cfg.max_backtracks, dtype=flat.dtype)
    candidates = flat[None] + fractions[:, None] * step[None]
    surr, kls = jax.lax.map(lambda v: (f_surr(v), f_kl(v)), candidates)
    ok = (kls <= cfg.max_kl) & (surr > surr0) & jnp.isfinite(surr) & jnp.isfinite(kls)
    first = jnp.argmax(ok)
    accepted = jnp.any(ok) & jnp.all(jnp.isfinite(step))
    new = jnp.where(accepted, candidates[first], flat)
    info = {"surrogate_before": surr0, "surrogate_after": jnp.where(accepted, surr[first], surr0),
            "kl": jnp.where(accepted, kls[first], 0.0), "accepted": accepted.astype(jnp.float32),
            "backtracks": jnp.where(accepted, first, cfg.max_backtracks).astype(jnp.float32),
            "expected_improvement": g @ step, "grad_norm": jnp.linalg.norm(g)}
    return unravel(new), info


def behaviour(policy: Policy, obs_norm, paths: Paths, params):
    """The acting policy's (mean [..., A], log_std [A], log pi(a|s) [...]) on paths, held fixed (no gradient)."""
    mean0, log_std0 = jax.lax.stop_gradient(policy.dist(params, obs_norm, paths.obs))
    return mean0, log_std0, pol.log_prob(mean0, log_std0, paths.act)


def surrogate_terms(policy: Policy, obs_norm, paths: Paths, adv, old, params):
    """(mean(pi_p(a|s) / pi_old(a|s) * A), mean KL(pi_old || pi_p)) over paths, with old = behaviour(...)."""
    mean0, log_std0, logp0 = old
    mean, log_std = policy.dist(params, obs_norm, paths.obs)
    surrogate = jnp.mean(jnp.exp(pol.log_prob(mean, log_std, paths.act) - logp0) * adv)
    return surrogate, jnp.mean(pol.kl(mean0, log_std0, mean, log_std))


def surrogate_and_kl(policy: Policy, obs_norm, paths: Paths, adv, old_params, adapt=None):
    """TRPO's surrogate(p) and kl(p) (`surrogate_terms`) against the policy of old_params, held fixed.
    adapt(p) maps the optimised parameters to the policy that acted (MAML-RL: the inner step), identity by
    default."""
    adapt = adapt or (lambda p: p)
    old = behaviour(policy, obs_norm, paths, adapt(old_params))
    terms = lambda p: surrogate_terms(policy, obs_norm, paths, adv, old, adapt(p))  # noqa: E731
    return (lambda p: terms(p)[0]), (lambda p: terms(p)[1])


# ---- MAML-RL's inner step ----------------------------------------------------------------------

def pg_objective(policy: Policy, params, obs_norm, paths: Paths, adv):
    """The policy-gradient surrogate mean(log pi(a|s) * A), whose gradient is the vanilla policy gradient."""
    mean, log_std = policy.dist(params, obs_norm, paths.obs)
    return jnp.mean(pol.log_prob(mean, log_std, paths.act) * adv)


def inner_step(policy: Policy, params, obs_norm, paths: Paths, adv, inner_lr: float):
    """MAML-RL's adaptation: params + inner_lr * grad pg_objective on one task's paths (differentiable in params)."""
    g = jax.grad(lambda p: pg_objective(policy, p, obs_norm, paths, adv))(params)
    return jax.tree.map(lambda p, d: p + inner_lr * d, params, g)


def adapt_on_paths(policy: Policy, params, obs_norm, paths: Paths, cfg: PolicyConfig):
    """The inner step on one task's paths [R, T, ...] with their own baseline's centred advantages."""
    adv = centred(jax.lax.stop_gradient(linear_baseline_advantages(obs_norm, paths, cfg.discount, cfg.gae_lambda)))
    return inner_step(policy, params, obs_norm, paths, adv, cfg.inner_lr)


__all__ = ["Paths", "Policy", "PolicyConfig", "PolicyState", "finish_iteration", "init_state", "adapt_on_paths", "behaviour", "centred", "conjugate_gradient", "discounted_returns",
           "gae", "inner_step", "linear_baseline_advantages", "make_policy_rollout", "pg_objective",
           "surrogate_and_kl", "surrogate_terms", "trpo_step"]
