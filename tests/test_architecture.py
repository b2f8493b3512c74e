"""The house rules a tool can check: the layers contract, no side effects on import, one list of env and
algorithm names, the declared env contract, and the config's field groups."""

import dataclasses
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from flax import struct

from gralb_jax import algorithms, configs, envs, experiment, fields, policy_evaluation, sharding
from gralb_jax.algorithms.model_based.update_rules import LearnerConfig, make_learner
from gralb_jax.errors import GralbError
from gralb_jax.models import policy as pol

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_layers_contract_holds():
    """lint-imports (the contract in pyproject.toml): each layer imports only from the layers below."""
    exe = os.path.join(os.path.dirname(sys.executable), "lint-imports")
    r = subprocess.run([exe], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:]
    assert "0 broken" in r.stdout


IMPORT_ALL = r"""
import importlib, json, os, pkgutil, sys
flags = os.environ.get("XLA_FLAGS")
import gralb_jax
names = [m.name for m in pkgutil.walk_packages(gralb_jax.__path__, "gralb_jax.") if not m.name.endswith("__main__")]
for name in names:
    importlib.import_module(name)
import jax._src.xla_bridge as xb
sys.stderr.write("RESULT " + json.dumps({"modules": len(names), "flags_same": os.environ.get("XLA_FLAGS") == flags,
                                         "backends": list(xb._backends)}) + "\n")
"""


def test_importing_every_module_changes_nothing_and_prints_nothing():
    """Importing all of gralb_jax leaves XLA_FLAGS as it was, starts no JAX backend, and prints nothing
    (MJX's 'Failed to import warp' lines included)."""
    env = dict(os.environ, PYTHONPATH=ROOT, XLA_FLAGS="--xla_backend_optimization_level=0")
    r = subprocess.run([sys.executable, "-c", IMPORT_ALL], capture_output=True, text=True, cwd=ROOT, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout == "", r.stdout
    out = json.loads([ln for ln in r.stderr.splitlines() if ln.startswith("RESULT ")][0][len("RESULT "):])
    assert out["modules"] > 30 and out["flags_same"] and out["backends"] == []
    assert "Failed to import" not in r.stderr


def test_one_list_of_env_and_algorithm_names():
    assert configs.ENVS == envs.ENV_NAMES == tuple(envs.REGISTRY)
    for name in envs.ENV_NAMES:  # every registered env gives the facts the presets read
        facts = envs.registry.facts(name)
        assert facts.dt > 0 and {"small", "paper"} <= set(facts.episode_length) and facts.robot
    assert configs.OFFLINE_ENVS == ("millirobot",)
    assert configs.ALGOS == configs.MODEL_BASED + configs.MODEL_FREE
    for algo in configs.MODEL_BASED:
        assert make_learner(LearnerConfig(algo=algo, hidden_sizes=(4,), rnn_hidden=4), 3, 2).name == algo


def test_every_env_declares_the_contract(hc, ant):
    """Every registered env is an EnvSpec with sizes and a dt; the simulated ones are Envs whose test tasks
    render: hc (a) highlights the disabled bfoot's geoms, ant (h) the crippled leg's, a healthy ant none."""
    for name in envs.ENV_NAMES:
        env = envs.make(name)
        assert isinstance(env, envs.EnvSpec) and env.observation_size > 0 and env.action_size > 0 and env.dt > 0
        assert isinstance(env, envs.Env) != env.offline, name
    m = hc.mj_model
    a = hc.test_tasks(100)["a"][1]
    ids = hc.highlight_geoms(m, a.at(0))
    body = m.jnt_bodyid[m.actuator_trnid[2, 0]]  # actuator 2 drives bfoot
    assert len(ids) and set(m.geom_bodyid[ids]) == {body}
    leg = ant.highlight_geoms(ant.mj_model, ant.test_tasks(100)["h"][1].at(0))
    names = {mujoco.mj_id2name(ant.mj_model, mujoco.mjtObj.mjOBJ_GEOM, int(i)) for i in leg}
    assert {"left_leg_geom", "left_ankle_geom", "left_foot_geom"} <= names, names
    assert ant.highlight_geoms(ant.mj_model, ant.crippled_leg(None)).size == 0
    assert np.asarray(ids).dtype == np.int64


def test_what_resume_and_eval_may_change():
    """--resume may change how programs run (and extend the run); eval the test-time procedure, never the
    model's training."""
    names = set(configs.get_config("hc_disabled", "grbal", "tiny").flat())
    resume = {n for n in names if configs.matches(n, configs.RESUME_FIELDS)}
    assert resume == {"execution.split_timing", "execution.cuda_graph_loops",
                      "trainer.train_chunk", "trainer.num_iterations"}
    evals = {n for n in names if configs.matches(n, configs.EVAL_FIELDS)}
    assert {"learner.M", "learner.K", "learner.inner_lr", "planner.num_samples", "planner.rollout",
            "learner.model_dtype", "eval.episodes"} <= evals
    assert not {"learner.hidden_sizes", "algo", "env", "trainer.epochs", "trainer.lr", "learner.learn_psi",
                "train_planner.num_samples"} & evals


# ---- a baseline of one's own: one module's worth of code and one registry line ---------------------

@dataclasses.dataclass(frozen=True)
class StillConfig(fields.Checked):
    """The trainer section of a toy baseline whose policy holds every action at a learned constant."""

    num_iterations: int = fields.setting(2, ("int", 1))
    episode_length: int = fields.setting(24, ("int", 2), "T")
    step: float = fields.setting(0.1, ("float>", 0.0), "how far each iteration moves the constant action")

    @property
    def steps_per_iteration(self) -> int:
        return 0  # it never acts in training


@struct.dataclass
class StillState:
    params: dict
    obs_norm: pol.ObsNormalizer
    iteration: jax.Array
    key: jax.Array


class StillPolicy:
    def act(self, params, obs_norm, obs, key, deterministic):
        return params["action"]


class StillTrainer:
    checkpoint_extra: dict = {}

    def __init__(self, env, cfg: StillConfig, mesh=None):
        self.env, self.cfg, self.mesh = env, cfg, mesh if mesh is not None else sharding.data_mesh()

    def init(self, key):
        return StillState({"action": jnp.zeros((self.env.action_size,))}, pol.ObsNormalizer.create(self.env.observation_size),
                          jnp.int32(0), key)

    def iteration(self, state):
        params = {"action": state.params["action"] + self.cfg.step}
        return state.replace(params=params, iteration=state.iteration + 1), {"return": jnp.float32(0.0)}


def _still_evaluator(env, policy, sections, letters, episodes, episode_length, compiler_options=None, detail=False):
    fn = policy_evaluation.make_policy_evaluator(env, policy, letters, episodes, episode_length, compiler_options, detail)
    return lambda keys, state, explore=False: fn(keys, state.params, state.obs_norm)


STILL = algorithms.Algorithm(
    "still", {"trainer": StillConfig}, lambda facts, preset: {"trainer": {"episode_length": 8}},
    lambda env, sections, mesh=None, **_: (StillPolicy(), StillTrainer(env, sections["trainer"], mesh)),
    _still_evaluator, model_based=False, takes_data=False)


def test_a_new_baseline_is_one_module_and_one_registry_line(monkeypatch, tmp_path, capsys):
    """Registered with one line, a baseline (sections, presets, trainer, evaluator) gets the configs with its own
    section and its checks, the command line, checkpoints, resume and the test-task evaluation."""
    from gralb_jax import train as train_cli

    monkeypatch.setitem(algorithms.ALGORITHMS, "still", STILL)
    cfg = configs.get_config("hc_disabled", "still", "tiny", **{"trainer.step": "0.25"})
    assert set(cfg.sections()) == {"trainer", "eval", "execution"} and cfg.trainer.step == 0.25
    with pytest.raises(GralbError, match="trainer.step=-1.0: must be > 0"):
        configs.get_config("hc_disabled", "still", "tiny", **{"trainer.step": "-1"})
    wd = str(tmp_path / "still")
    argv = ["--algo", "still", "--preset", "tiny", "--workdir", wd, "--no-progress", "--no-eval", "trainer.step=0.25"]
    train_cli.main([*argv, "trainer.num_iterations=1"])
    train_cli.main([*argv, "--resume"])
    exp, state = experiment.load(wd)
    assert exp.policy is not None and exp.learner is None and exp.cfg == cfg
    np.testing.assert_allclose(np.asarray(state.params["action"]), 0.5)  # two iterations, one of them resumed
    res, = experiment.evaluate(exp, state, ["a"], 1, experiment.init_keys(exp.cfg, offset=1), 4)
    assert res["a"]["episodes"] == 1 and np.isfinite(res["a"]["return_mean"])


def test_the_link_checker_finds_dead_relative_links(tmp_path):
    """`make lint`'s link check: a relative link to a missing file is reported, live links, URLs, anchors and
    code blocks are not; the repository's own Markdown has no dead link."""
    from experiments import check_links

    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "a.md").write_text("[up](../README.md) [gone](missing.md#x) [web](https://x.org) [here](#top)\n"
                                            "```\n[not a link](nowhere.md)\n```\n![fig](../fig.png)\n")
    (tmp_path / "README.md").write_text("[page](docs/a.md#part)\n")
    subprocess.run(["git", "init", "-q"], cwd=tmp_path, check=True)
    subprocess.run(["git", "add", "."], cwd=tmp_path, check=True)
    assert check_links.dead_links(str(tmp_path)) == ["docs/a.md: missing.md#x", "docs/a.md: ../fig.png"]
    assert check_links.dead_links(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))) == []
