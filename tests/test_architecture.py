"""The house rules a tool can check: the layers contract, no side effects on import, one list of env and
algorithm names, the declared env contract, and the config's field groups."""

import dataclasses
import json
import os
import subprocess
import sys

import mujoco
import numpy as np

from gralb_jax import configs, envs
from gralb_jax.update_rules import LearnerConfig, make_learner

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
    for name in envs.ENV_NAMES:  # every registered env carries its presets' settings
        d = envs.registry.defaults(name)
        assert {"grbal", "rebal", "mb"} <= set(d.paper_tables) and {"episode_length", "M", "K"} <= set(d.small)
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


def test_config_fields_are_grouped():
    """Every field has a group; what --resume and eval may change follows from the groups."""
    fields = dataclasses.fields(configs.Config)
    assert all(f.metadata.get("group") in configs.GROUPS for f in fields)
    assert sorted(sum((configs.fields_of(g) for g in configs.GROUPS), ())) == sorted(f.name for f in fields)
    assert configs.RESUME_FIELDS == ("split_timing", "cuda_graph_loops", "train_chunk")
    assert {"M", "K", "inner_lr", "test_num_samples", "planner_rollout", "model_dtype", "eval_episodes"} <= \
        set(configs.EVAL_FIELDS)
    assert not {"hidden_sizes", "algo", "env", "epochs", "lr", "learn_psi"} & set(configs.EVAL_FIELDS)
