"""The presets: every (env, algorithm, preset, budget) config equals the recorded one (a change to a preset
table shows here, and the recorded file is rewritten on purpose: `python tests/test_presets.py --write`);
`--show-config` names where each value comes from; an env of a robot without rows gets one line."""

import json
import os
import sys

import pytest

from gralb_jax import algorithms, configs, envs
from gralb_jax.algorithms import ppo, trpo
from gralb_jax.algorithms.model_based import presets as mb_presets
from gralb_jax.envs.base import EnvFacts
from gralb_jax.errors import GralbError

RECORDED = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "preset_configs.json")


def every_config() -> dict:
    """{"env/algo/preset[/budget]": config dict} of every default config."""
    out = {}
    for env in configs.ENVS:
        for algo in configs.ALGOS:
            model_free = algo in configs.MODEL_FREE
            if model_free and env in configs.OFFLINE_ENVS:
                continue
            for preset in configs.PRESETS:
                for budget in configs.BUDGETS if model_free else (None,):
                    cfg = configs.get_config(env, algo, preset, **({"budget": budget} if budget else {}))
                    out[f"{env}/{algo}/{preset}" + (f"/{budget}" if budget else "")] = cfg.to_dict()
    return json.loads(json.dumps(out, default=list))


def test_every_default_config_is_the_recorded_one():
    recorded = json.load(open(RECORDED))
    now = every_config()
    assert set(now) == set(recorded)
    differ = {name: {s: {f: (recorded[name][s][f], v) for f, v in sec.items() if recorded[name][s].get(f) != v}
                     for s, sec in cfg.items() if isinstance(sec, dict) and sec != recorded[name][s]}
              for name, cfg in now.items() if cfg != recorded[name]}
    assert not differ, differ


def test_show_config_names_each_values_source(capsys):
    from gralb_jax import train as train_cli

    train_cli.main(["--env", "ant_crippled", "--algo", "grbal", "--preset", "paper", "--show-config", "seed=3"])
    lines = {ln.split(" = ")[0]: ln for ln in capsys.readouterr().out.splitlines() if " = " in ln}
    assert lines["seed"].endswith("# command line")
    assert lines["trainer.episode_length"].endswith("# env fact (gralb_jax.envs.ant.AntEnv.facts)")
    assert "= 50 " in lines["trainer.epochs"] and lines["trainer.epochs"].endswith("presets.PAPER_ROWS[ant]")
    assert "= 50 " in lines["trainer.batch_size"] and "windows_per_batch(500 targets, K=10)" in lines["trainer.batch_size"]
    assert lines["trainer.psi_lr"].endswith("# default (MetaTrainerConfig)")
    assert lines["eval.episodes"].endswith("# configs.COMMON_PRESETS")
    cfg, sources = configs.resolve("hc_slope", "trpo", "paper")
    assert sources["trainer.num_envs"] == "gralb_jax.algorithms.trpo.PAPER_ROWS[half_cheetah]"
    assert sources["trainer.num_iterations"].startswith("budget converged") and cfg.trainer.num_iterations == 346
    assert set(sources) == set(cfg.flat())


def test_tables_are_per_robot_and_every_env_has_a_robot_with_rows():
    robots = {envs.registry.facts(name).robot for name in configs.ENVS}
    assert robots == set(mb_presets.PAPER_ROWS) == set(mb_presets.SMALL_ROWS)
    simulated = {envs.registry.facts(name).robot for name in envs.SIMULATED_ENVS}
    assert simulated == set(trpo.PAPER_ROWS) == set(ppo.PAPER_ROWS)
    # the five half-cheetah envs read one row: each value is written once
    assert {name for name in configs.ENVS if envs.registry.facts(name).robot == "half_cheetah"} == {
        "hc_disabled", "hc_slope", "hc_pier", "hc_mass_damping", "hc_unseen_joint"}


def test_an_env_of_a_robot_without_rows_and_an_old_style_env_get_one_line(monkeypatch):
    class Hopper(envs.EnvSpec):
        observation_size = action_size = dt = 1

        @staticmethod
        def reward(obs, action, next_obs):
            return 0.0

        @classmethod
        def facts(cls):
            return EnvFacts(dt=0.01, robot="hopper", episode_length={"small": 100, "paper": 1000})

    class OldStyle(Hopper):
        facts = vars(envs.EnvSpec)["facts"]  # the base class's: no facts of its own

        @classmethod
        def default_config(cls):
            return None

    monkeypatch.setitem(envs.REGISTRY, "hopper", (Hopper, "a hopper"))
    with pytest.raises(GralbError, match="model-based presets have no small row for the robot 'hopper'"):
        configs.preset_layers("hopper", "grbal", "small")
    with pytest.raises(GralbError, match="PPO presets have no row for the robot 'hopper'"):
        configs.preset_layers("hopper", "ppo", "paper")
    layers = dict(configs.preset_layers("hopper", "grbal", "tiny"))  # tiny needs no row
    assert layers["configs.COMMON_PRESETS"]["trainer"]["episode_length"] == 24
    assert layers["env fact (test_presets.Hopper.facts)"] == {}
    assert configs._env_layer("hopper", "paper") == {"trainer": {"episode_length": 1000}}
    with pytest.raises(GralbError, match="OldStyle defines default_config\\(\\), per-env presets"):
        OldStyle.facts()
    with pytest.raises(GralbError, match="EnvFacts.episode_length needs T for the presets \\['paper'\\]"):
        EnvFacts(dt=0.1, robot="x", episode_length={"small": 10})
    assert algorithms.get("mbde").presets(Hopper.facts(), "tiny")[0][0].endswith("presets.TINY")


if __name__ == "__main__" and sys.argv[1:] == ["--write"]:
    json.dump(every_config(), open(RECORDED, "w"), indent=1, sort_keys=True)
    print(f"wrote {RECORDED}")
