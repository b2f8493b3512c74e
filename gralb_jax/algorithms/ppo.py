"""brax's PPO as the third model-free baseline, with the interface of Algorithm 1's `Trainer` (init,
iteration; `SeedBatch` vmaps it) so the driver checkpoints, resumes and logs it like every other algorithm.

The algorithm is brax's: its networks (`brax.training.agents.ppo.networks`: tanh-Gaussian policy, value
MLP), its loss (`ppo.losses.compute_ppo_loss`: clipped surrogate, GAE, entropy bonus), its running
observation statistics and its unrolls (`brax.training.acting.generate_unroll`) in its training wrappers
(episode truncation at T) around our env through `BraxAdapter`, with an auto-reset to a fresh reset
(`brax_adapter.RedrawAutoResetWrapper`): every episode draws its task from the training distribution, as
TRPO's and MAML-RL's rollouts do (brax's own auto-reset would return each env to its first task). What
is ours is the loop: one iteration is one brax training step (batch_size x num_minibatches / num_envs
unrolls of unroll_length steps per env, then num_updates_per_batch epochs of minibatch Adam steps), with
the env states carried in the train state between iterations.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import optax
from brax.training import acting
from brax.training.acme import running_statistics
from brax.training.agents.ppo import losses as ppo_losses
from brax.training.agents.ppo import networks as ppo_networks
from flax import struct

from gralb_jax import policy_evaluation
from gralb_jax import sharding as shd
from gralb_jax.algorithms.base import Algorithm, nested, row_of
from gralb_jax.brax_adapter import BraxAdapter, wrap_for_training
from gralb_jax.fields import Checked, FieldError, setting
from gralb_jax.numerics import all_finite


@dataclasses.dataclass(frozen=True)
class PPOConfig(Checked):
    """brax's `ppo.train` arguments that the training step uses (their meaning is brax's)."""

    num_iterations: int = setting(10, ("int", 1), "brax training steps (set from the run's budget unless overridden)")
    episode_length: int = setting(100, ("int", 2), "T: brax's episode truncation")
    num_envs: int = setting(16, ("int", 1))
    unroll_length: int = setting(10, ("int", 1))
    batch_size: int = setting(16, ("int", 1))
    num_minibatches: int = setting(4, ("int", 1))
    num_updates_per_batch: int = setting(2, ("int", 1), "epochs over each batch")
    discounting: float = setting(0.97, ("unit>",))
    learning_rate: float = setting(3e-4, ("float>", 0.0))
    entropy_cost: float = setting(1e-2, ("float", 0.0))
    reward_scaling: float = setting(1.0, ("float>", 0.0))
    gae_lambda: float = setting(0.95, ("unit",))
    clipping_epsilon: float = setting(0.3, ("float>", 0.0))
    policy_hidden_sizes: tuple = setting((32, 32, 32, 32), ("sizes",))
    value_hidden_sizes: tuple = setting((256, 256, 256, 256, 256), ("sizes",))

    @property
    def steps_per_iteration(self) -> int:
        """Env steps of one brax training step: batch_size x num_minibatches unrolls of unroll_length."""
        return self.batch_size * self.num_minibatches * self.unroll_length

    @property
    def unrolls_per_iteration(self) -> int:
        return self.batch_size * self.num_minibatches // self.num_envs

    def check(self):
        if (self.batch_size * self.num_minibatches) % self.num_envs:
            raise FieldError("batch_size", f"config field batch_size={self.batch_size}: batch_size x num_minibatches "
                                           f"= {self.batch_size * self.num_minibatches} must be a multiple of "
                                           f"num_envs={self.num_envs} (brax's unrolls per training step)")


@struct.dataclass
class PPOState:
    params: ppo_losses.PPONetworkParams
    obs_norm: running_statistics.RunningStatisticsState
    opt_state: optax.OptState
    env_state: object  # brax State of the wrapped, batched env: [num_envs, ...]
    iteration: jax.Array
    env_steps: jax.Array  # float32
    key: jax.Array


class PPOPolicy:
    """brax's PPO policy as the evaluation's policy: `act(params, obs_norm, obs, key, deterministic)`."""

    def __init__(self, network):
        self.network = network

    def act(self, params, obs_norm, obs, key, deterministic):
        logits = self.network.policy_network.apply(obs_norm, params.policy, obs)
        dist = self.network.parametric_action_distribution
        return jnp.where(deterministic, dist.mode(logits), dist.sample(logits, key))


class PPOTrainer:
    """brax's PPO on an env's training task distribution."""

    checkpoint_extra: dict = {}

    def __init__(self, env, cfg: PPOConfig, mesh=None):
        self.cfg, self.env = cfg, env
        self.mesh = mesh if mesh is not None else shd.data_mesh()
        self.brax_env = wrap_for_training(BraxAdapter(env), cfg.episode_length)
        self.network = ppo_networks.make_ppo_networks(
            env.observation_size, env.action_size, preprocess_observations_fn=running_statistics.normalize,
            policy_hidden_layer_sizes=tuple(cfg.policy_hidden_sizes), value_hidden_layer_sizes=tuple(cfg.value_hidden_sizes))
        self.policy = PPOPolicy(self.network)
        self.optimizer = optax.adam(cfg.learning_rate)
        self.loss = functools.partial(ppo_losses.compute_ppo_loss, ppo_network=self.network,
                                      entropy_cost=cfg.entropy_cost, discounting=cfg.discounting,
                                      reward_scaling=cfg.reward_scaling, gae_lambda=cfg.gae_lambda,
                                      clipping_epsilon=cfg.clipping_epsilon, normalize_advantage=True)

    def init(self, key) -> PPOState:
        key_policy, key_value, key_envs, key = jax.random.split(key, 4)
        params = ppo_losses.PPONetworkParams(policy=self.network.policy_network.init(key_policy),
                                             value=self.network.value_network.init(key_value))
        obs_norm = running_statistics.init_state(jax.ShapeDtypeStruct((self.env.observation_size,), jnp.float32))
        # brax keeps std_eps as a Python float (a weakly typed leaf) that a restored checkpoint holds as a float32
        # array: a resumed run would compile its iteration again
        obs_norm = obs_norm.replace(std_eps=jnp.float32(obs_norm.std_eps))
        env_state = self.brax_env.reset(jax.random.split(key_envs, self.cfg.num_envs))
        # brax's wrappers can leave one buffer in two leaves of the reset state, which a donated train state
        # must not hold
        env_state = jax.tree.map(lambda x: jnp.array(x, copy=True), env_state)
        state = PPOState(params, obs_norm, self.optimizer.init(params), env_state, jnp.int32(0), jnp.float32(0.0), key)
        return shd.place(state, key, self.mesh)

    def iteration(self, state: PPOState):
        cfg = self.cfg
        key_sgd, key_unroll, key = jax.random.split(state.key, 3)
        make_policy = ppo_networks.make_inference_fn(self.network)
        policy = make_policy((state.obs_norm, state.params.policy))

        def unroll(carry, _):
            env_state, k = carry
            k, k_next = jax.random.split(k)
            env_state, data = acting.generate_unroll(self.brax_env, env_state, policy, k, cfg.unroll_length,
                                                     extra_fields=("truncation", "episode_metrics", "episode_done"))
            return (env_state, k_next), data

        (env_state, _), data = jax.lax.scan(unroll, (state.env_state, key_unroll), None,
                                            length=cfg.unrolls_per_iteration)
        # [unrolls, unroll_length, envs, ...] -> [unrolls x envs, unroll_length, ...], as brax's loss expects
        data = jax.tree.map(lambda x: jnp.swapaxes(x, 1, 2), data)
        data = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), data)
        obs_norm = running_statistics.update(state.obs_norm, data.observation)

        def minibatch(carry, batch):
            opt_state, params, k = carry
            k, k_loss = jax.random.split(k)
            (_, m), grads = jax.value_and_grad(self.loss, has_aux=True)(params, obs_norm, batch, k_loss)
            updates, opt_state = self.optimizer.update(grads, opt_state)
            return (opt_state, optax.apply_updates(params, updates), k), m

        def epoch(carry, _):
            opt_state, params, k = carry
            k, k_perm, k_grad = jax.random.split(k, 3)
            shuffled = jax.tree.map(lambda x: jax.random.permutation(k_perm, x).reshape(
                (cfg.num_minibatches, -1) + x.shape[1:]), data)
            (opt_state, params, _), m = jax.lax.scan(minibatch, (opt_state, params, k_grad), shuffled)
            return (opt_state, params, k), m

        (opt_state, params, _), losses = jax.lax.scan(epoch, (state.opt_state, state.params, key_sgd), None,
                                                      length=cfg.num_updates_per_batch)
        extras = data.extras["state_extras"]
        done = extras["episode_done"]
        ended = jnp.sum(done)
        steps = state.env_steps + jnp.float32(cfg.steps_per_iteration)
        finite = all_finite(params)
        metrics = {
            # episodes that ended in this iteration's unrolls (nan where none did)
            "return": jnp.where(ended > 0, jnp.sum(done * extras["episode_metrics"]["sum_reward"]) / jnp.maximum(ended, 1),
                                jnp.nan),
            "episodes_ended": ended, "env_steps": steps, "params_finite": finite.astype(jnp.float32),
            **{k: jnp.mean(v) for k, v in losses.items()},
        }
        new = state.replace(params=params, obs_norm=obs_norm, opt_state=opt_state, env_state=env_state,
                            iteration=state.iteration + 1, env_steps=steps, key=key)
        return new, metrics



# brax's training notebook's settings for its halfcheetah, ant and pusher (the 7-DoF arm closest to ours) at
# `paper`, with brax's default networks and our envs' T; `small` a CPU-sized batch with the robot's discount,
# entropy cost and reward scaling.
PAPER_ROWS = {
    "half_cheetah": {"trainer.num_envs": 2048, "trainer.batch_size": 512, "trainer.unroll_length": 20,
                     "trainer.num_minibatches": 32, "trainer.num_updates_per_batch": 8, "trainer.discounting": 0.95,
                     "trainer.entropy_cost": 1e-3, "trainer.reward_scaling": 1.0},
    "ant": {"trainer.num_envs": 4096, "trainer.batch_size": 2048, "trainer.unroll_length": 5,
            "trainer.num_minibatches": 32, "trainer.num_updates_per_batch": 4, "trainer.discounting": 0.97,
            "trainer.entropy_cost": 1e-2, "trainer.reward_scaling": 10.0},
    "arm": {"trainer.num_envs": 2048, "trainer.batch_size": 512, "trainer.unroll_length": 30,
            "trainer.num_minibatches": 16, "trainer.num_updates_per_batch": 8, "trainer.discounting": 0.95,
            "trainer.entropy_cost": 1e-2, "trainer.reward_scaling": 5.0},
}
SMALL = {"trainer.num_envs": 64, "trainer.batch_size": 32, "trainer.unroll_length": 10, "trainer.num_minibatches": 8,
         "trainer.num_updates_per_batch": 4, "trainer.gae_lambda": 0.95}
SMALL_FROM_PAPER = ("trainer.discounting", "trainer.entropy_cost", "trainer.reward_scaling")
TINY = {"trainer.num_envs": 4, "trainer.batch_size": 4, "trainer.unroll_length": 5, "trainer.num_minibatches": 2,
        "trainer.num_updates_per_batch": 1, "trainer.gae_lambda": 0.95, "trainer.discounting": 0.99,
        "trainer.policy_hidden_sizes": (16,), "trainer.value_hidden_sizes": (16,)}


def _presets(facts, preset: str) -> list:
    """[(source, {section: {field: value}})] of PPO's `preset` for an env of `facts`."""
    if preset == "tiny":
        return [(f"{__name__}.TINY", nested(TINY))]
    paper = row_of(PAPER_ROWS, facts.robot, "PPO")
    row = f"{__name__}.PAPER_ROWS[{facts.robot}]"
    if preset == "paper":
        return [(row, nested(paper))]
    return [(f"{__name__}.SMALL", nested(SMALL)), (row, nested({k: paper[k] for k in SMALL_FROM_PAPER}))]


def _build(env, sections, mesh=None, **_):
    trainer = PPOTrainer(env, sections["trainer"], mesh=mesh)
    return trainer.policy, trainer


def _evaluator(env, policy, sections, letters, episodes, episode_length, compiler_options=None, detail=False):
    fn = policy_evaluation.make_policy_evaluator(env, policy, letters, episodes, episode_length, compiler_options, detail)
    return policy_evaluation.policy_evaluate(fn)


# A PPO run trains on the env's training distribution, a task drawn at each episode's reset: it takes no
# `data` section (no train_task, no force range).
ALGORITHM = Algorithm("ppo", {"trainer": PPOConfig}, _presets, _build, _evaluator, model_based=False,
                      takes_data=False, doc="brax's PPO (a model-free baseline)")

__all__ = ["ALGORITHM", "PPOConfig", "PPOPolicy", "PPOState", "PPOTrainer"]
