"""Nonsense is refused before anything compiles: every config field's bad values (derived from the rules the
fields declare, so a new field cannot be forgotten) end the command line with exit status 2, one `error:` line
and no traceback; so do the old flat names (naming the new one) and bad command-line options of the robot's
commands."""

import dataclasses
import json
import os

import pytest

from gralb_jax import configs, fields
from gralb_jax.errors import GralbError
from gralb_jax.runtime import run_cli

BAD = {
    "int": lambda r: [str(r[1] - 1), "1.5", "abc"],
    "float": lambda r: [str(r[1] - 1.0), "nan", "inf", "abc"],
    "float>": lambda r: [str(r[1]), str(r[1] - 1.0), "nan", "-inf"],
    "unit": lambda r: ["-0.1", "1.5", "nan"],
    "unit>": lambda r: ["0", "1.5", "nan"],
    "choice": lambda r: ["nonsense"],  # env, algo and preset as overrides are refused outright
    "bool": lambda r: ["maybe", "2"],
    "sizes": lambda r: ["0", "8,-1", "a"],
    "letter": lambda r: ["zz", "1"],
    "letters": lambda r: [",,", "q", "a,,b"],
    "range": lambda r: ["1", "1,2,3", "nan,1", "2,1"],
    "path": lambda r: [],
}


def settings():
    """(algo, dotted name, field) of every field a command line may set: the run's own, and each section's
    of the first algorithm (in the registry's order) whose config has that section type."""
    out, seen = [], set()
    for f in dataclasses.fields(configs.Config):
        if f.name not in configs.SECTION_NAMES and f.name not in ("env", "algo", "preset"):
            out.append(("grbal", f.name, f))
    for algo in configs.ALGOS:
        for section, cls in configs.sections_of(algo).items():
            for f in dataclasses.fields(cls):
                if (cls, f.name) not in seen and not f.metadata.get("fixed"):
                    seen.add((cls, f.name))
                    out.append((algo, f"{section}.{f.name}", f))
    return out


def bad_values():
    """(algo, name, value) for every field."""
    return [(algo, name, v) for algo, name, f in settings() for v in BAD[f.metadata["rule"][0]](f.metadata["rule"])]


def test_every_field_has_a_rule_and_bad_values():
    names = settings()
    assert all("rule" in f.metadata and f.metadata["rule"][0] in fields.RULE_KINDS for _, _, f in names)
    covered = {name for _, name, _ in bad_values()}
    assert {name for _, name, f in names} - covered == {n for _, n, f in names if f.metadata["rule"][0] == "path"}
    assert len(bad_values()) > 150


def _main(module, argv, capsys):
    import importlib

    with pytest.raises(SystemExit) as e:
        run_cli(lambda: importlib.import_module(module).main(argv))
    return e.value.code, capsys.readouterr().err


def _one_error_line(code, err, what):
    assert code == 2, (what, code, err[-500:])
    assert "Traceback" not in err, (what, err[-2000:])
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, (what, err[-1000:])
    return lines[0]


@pytest.mark.parametrize("algo,field,value", bad_values())
def test_training_refuses_a_bad_value(algo, field, value, capsys, tmp_path):
    argv = ["--algo", algo, "--preset", "tiny", "--workdir", str(tmp_path), f"{field}={value}"]
    code, err = _main("gralb_jax.train", argv, capsys)
    line = _one_error_line(code, err, f"{field}={value}")
    assert field in line or value in line, line
    assert not (tmp_path / "checkpoints").exists()  # refused before anything ran


@pytest.mark.parametrize("old,new", [("epochs", "trainer.epochs"), ("M", "learner.M"), ("test_horizon", "planner.horizon"),
                                     ("planner", "'planner.kind' and 'train_planner.kind'"),
                                     ("eval_episodes", "eval.episodes"), ("split_timing", "execution.split_timing")])
def test_an_old_flat_name_names_the_new_one(old, new, capsys, tmp_path):
    code, err = _main("gralb_jax.train", ["--preset", "tiny", "--workdir", str(tmp_path), f"{old}=1"], capsys)
    line = _one_error_line(code, err, old)
    assert f"config field {old!r} is now" in line and new in line, line


def test_fields_of_other_algorithms_and_sections_are_refused_or_warned(capsys, tmp_path):
    for argv, pattern in ((["--algo", "trpo", "learner.M=4"], "trpo has no config section 'learner'"),
                          (["--algo", "ppo", "data.train_task=a"], "ppo has no config section 'data'"),
                          (["learner.Mm=4"], "unknown config field 'learner.Mm' (did you mean 'M'?)"),
                          (["learner=4"], "learner is a config section"),
                          (["learner.algo=mb"], "set by the run")):
        code, err = _main("gralb_jax.train", ["--preset", "tiny", "--workdir", str(tmp_path), *argv], capsys)
        assert pattern in _one_error_line(code, err, argv)
    # A field of a shared section that the algorithm does not use: one warning line, and the config still builds.
    cfg = configs.apply_overrides(configs.get_config("hc_disabled", "mb", "tiny"), {"learner.rnn_hidden": "16"})
    assert "warning: learner.rnn_hidden does not apply to mb" in capsys.readouterr().err
    assert cfg.learner.rnn_hidden == 16


def test_cross_field_rules(capsys, tmp_path):
    for argv, pattern in ((["learner.M=20", "learner.K=20"], "must exceed learner.M + learner.K"),
                          (["learner.adapt_min=9"], "learner.adapt_min=9"),
                          (["eval.episode_length=5"], "eval.episode_length=5"),
                          (["data.train_force_range=0.1,2"], "arm_force only"),
                          (["learner.psi_param=sigmoid", "learner.inner_lr=2"], "learner.psi_param=sigmoid"),
                          (["--algo", "maml", "trainer.num_envs=3"], "multiple of num_tasks"),
                          (["--algo", "ppo", "trainer.batch_size=3"], "multiple of num_envs")):
        code, err = _main("gralb_jax.train", ["--preset", "tiny", "--workdir", str(tmp_path), *argv], capsys)
        assert pattern in _one_error_line(code, err, argv)


@pytest.mark.parametrize("argv,pattern", [
    (["sim", "--port", "70000"], "port '70000'"),
    (["sim", "--state-hz", "0"], "'0' must be a finite number > 0"),
    (["sim", "--speed", "-1"], "must be a finite number > 0"),
    (["collect", "--minutes", "nan"], "must be a finite number > 0"),
    (["bridge", "--robot", "udp://127.0.0.1:99999"], "port"),
    (["bridge", "--robot", "udp://127.0.0.1:9000", "--trajectory", "circle"], "unknown trajectory 'circle'"),
    (["bridge", "--robot", "serial:///dev/null?baud=fast"], "baud"),
    (["evaluate", "--grbal", "x", "--mb", "y", "--episodes", "0"], "must be a finite number > 0"),
    (["dance"], "invalid choice"),
    ([], "name a command"),
])
def test_robot_commands_refuse_bad_options(argv, pattern, capsys):
    code, err = _main("gralb_jax.robot.__main__", argv, capsys)
    assert pattern in _one_error_line(code, err, argv)


FLAT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "flat_configs.json")


def test_the_flat_configs_of_old_checkpoints_load_as_the_same_run():
    """Configs as runs saved them before the sections (each algorithm, three presets, the offline env,
    written by that code): read back, each is the nested config the same (env, algo, preset, budget) gets now,
    and it survives to_dict / from_dict."""
    old = json.load(open(FLAT))
    for key, flat in old.items():
        env, algo, preset, budget = key.split("/")
        now = configs.get_config(env, algo, preset, **({"budget": budget} if algo in configs.MODEL_FREE else {}))
        migrated = configs.Config.from_dict(flat)
        assert migrated == now, (key, {k: (v, now.flat().get(k)) for k, v in migrated.flat().items()
                                       if now.flat().get(k) != v})
        assert configs.Config.from_dict(json.loads(json.dumps(now.to_dict()))) == now, key
    # Fields added since the oldest runs keep the meaning those runs had.
    oldest = {k: v for k, v in old["hc_disabled/grbal/small/converged"].items()
              if k not in ("model_inputs", "epoch_unit", "psi_param", "mppi_temperature_scale")}
    cfg = configs.Config.from_dict(oldest)
    assert (cfg.learner.model_inputs, cfg.trainer.epoch_unit, cfg.learner.psi_param) == ("all", "window", "free")
    assert cfg.planner.temperature_scale == cfg.train_planner.temperature_scale == "absolute"
    with pytest.raises(GralbError, match="unknown fields"):
        configs.Config.from_dict({**old["hc_disabled/mb/small/converged"], "warp_drive": 1})


def test_one_setting_one_place():
    """A section is the library's typed config itself (no copy), and steps per iteration is the trainer
    section's."""
    from gralb_jax import algorithms
    from gralb_jax.algorithms.model_based.meta_train import MetaTrainerConfig
    from gralb_jax.algorithms.model_based.update_rules import LearnerConfig
    from gralb_jax.planners import PlannerConfig

    cfg = configs.get_config("hc_disabled", "grbal", "small")
    assert type(cfg.learner) is LearnerConfig and type(cfg.trainer) is MetaTrainerConfig
    assert type(cfg.planner) is type(cfg.train_planner) is PlannerConfig
    for algo, a in algorithms.ALGORITHMS.items():
        c = configs.get_config("hc_disabled", algo, "tiny")
        assert set(c.sections()) == set(configs.sections_of(algo)) and type(c.trainer) is a.sections["trainer"]
        assert c.steps_per_iteration == c.trainer.steps_per_iteration > 0
