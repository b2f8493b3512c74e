"""Nonsense is refused before anything compiles: every config field's bad values (derived from the field
table, so a new field cannot be forgotten) end the command line with exit status 2, one `error:` line and no
traceback; so do bad command-line options of the robot's commands."""

import dataclasses
import math

import pytest

from gralb_jax import configs
from gralb_jax.runtime import run_cli

BAD = {
    "int": lambda r: [str(r[1] - 1), "1.5", "abc"],
    "float": lambda r: [str(r[1] - 1.0), "nan", "inf", "abc"],
    "float>": lambda r: [str(r[1]), str(r[1] - 1.0), "nan", "-inf"],
    "choice": lambda r: ["nonsense"],  # env, algo and preset as overrides are refused outright
    "bool": lambda r: ["maybe", "2"],
    "sizes": lambda r: ["0", "8,-1", "a"],
    "letter": lambda r: ["zz", "1"],
    "letters": lambda r: [",,", "q", "a,,b"],
    "range": lambda r: ["1", "1,2,3", "nan,1"],
    "path": lambda r: [],
}


def bad_values():
    """(field, value) for every field of Config."""
    out = []
    for f in dataclasses.fields(configs.Config):
        rule = configs.RULES[f.name]
        out += [(f.name, v) for v in BAD[rule[0]](rule)]
    return out


def test_every_field_has_a_rule_and_bad_values():
    fields = {f.name for f in dataclasses.fields(configs.Config)}
    assert set(configs.RULES) == fields
    covered = {name for name, _ in bad_values()}
    assert fields - covered == {f for f in fields if configs.RULES[f][0] == "path"}
    assert len(bad_values()) > 100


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


@pytest.mark.parametrize("field,value", bad_values())
def test_training_refuses_a_bad_value(field, value, capsys, tmp_path):
    code, err = _main("gralb_jax.train", ["--preset", "tiny", "--workdir", str(tmp_path), f"{field}={value}"], capsys)
    line = _one_error_line(code, err, f"{field}={value}")
    assert field in line or value in line, line
    assert not (tmp_path / "checkpoints").exists()  # refused before anything ran


def test_cross_field_rules_and_warnings(capsys, tmp_path):
    for argv, pattern in ((["M=20", "K=20"], "must exceed M + K"), (["adapt_min=9"], "adapt_min=9"),
                          (["eval_episode_length=5"], "eval_episode_length=5"),
                          (["train_force_range=0.1,2"], "arm_force only"),
                          (["psi_param=sigmoid", "inner_lr=2"], "psi_param=sigmoid")):
        code, err = _main("gralb_jax.train", ["--preset", "tiny", "--workdir", str(tmp_path), *argv], capsys)
        assert pattern in _one_error_line(code, err, argv)
    # A field the algorithm does not use: one warning line, and the config still builds.
    cfg = configs.get_config("hc_disabled", "mb", "tiny")
    configs.apply_overrides(cfg, {"rnn_hidden": "16"})
    assert "warning: rnn_hidden does not apply to mb" in capsys.readouterr().err
    assert math.isfinite(cfg.lr)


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
