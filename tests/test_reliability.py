"""Outputs that cannot be lost and results that are checked before they are trusted: every output path is
checked before any work (one `error:` line), one writer per folder (a lock naming its holder; a dead holder's
lock taken over), numbers that are not numbers refused, and a results file trusted only when it parses and
was computed under the cell's config (its schema and digest)."""

import json
import os
import socket

import pytest

from experiments import figures, reproduce
from experiments.cells import Cell
from gralb_jax import runtime
from gralb_jax.errors import GralbError


def _main(module, argv, capsys):
    import importlib

    with pytest.raises(SystemExit) as e:
        runtime.run_cli(lambda: importlib.import_module(module).main(argv))
    err = capsys.readouterr().err
    assert e.value.code == 2 and "Traceback" not in err, err[-2000:]
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, err[-1000:]
    return lines[0]


@pytest.fixture
def paths(tmp_path):
    f = tmp_path / "a_file"
    f.write_text("x")
    return {"file": str(f), "under_file": str(f / "sub"), "dir": str(tmp_path), "missing_dir": str(tmp_path / "no" / "x.json")}


CASES = [
    ("gralb_jax.train", ["--preset", "tiny", "--workdir", "{file}"], "is a file, not a folder"),
    ("gralb_jax.train", ["--preset", "tiny", "--workdir", "{under_file}"], "lies under the file"),
    ("gralb_jax.train", ["--preset", "tiny", "--time-budget", "-5"], "--time-budget must be a finite number"),
    ("gralb_jax.train", ["--preset", "tiny", "--time-budget", "nan"], "--time-budget must be a finite number"),
    ("gralb_jax.render", ["--env", "hc_disabled", "--task", "a", "--out", "{dir}"], "is a folder; name a file"),
    ("gralb_jax.render", ["--env", "hc_disabled", "--task", "a", "--out", "{missing_dir}"], "does not exist"),
    ("gralb_jax.render", ["--env", "hc_disabled", "--task", "a", "--steps", "1000000000"], "must be an integer in [1, 5000]"),
    ("gralb_jax.train", ["--preset", "tiny", "--workdir", "{dir}/w", "planner.horizon=1000000000"],
     "planner.horizon=1000000000: must be an integer in [1, 16777216]"),
    ("gralb_jax.train", ["--preset", "tiny", "--workdir", "{dir}/w", "planner.horizon=25"],
     "must be at most the evaluation's episode length (24)"),
    ("gralb_jax.train", ["--preset", "tiny", "--workdir", "{dir}/w", "train_planner.horizon=25"],
     "must be at most trainer.episode_length (24)"),
    ("gralb_jax.train", ["--preset", "tiny", "--workdir", "{dir}/w", "trainer.num_envs=16000000"],
     "this run needs at least"),
    ("gralb_jax.train", ["--preset", "tiny", "--workdir", "{dir}/w", "learner.hidden_sizes=1000000"],
     "must be layer widths in [1, 65536]"),
    ("gralb_jax.eval", ["--checkpoint", "{dir}", "--episodes", "0"], "must be an integer in [1, 4096]"),
    ("experiments.reproduce", ["--preset", "tiny", "--out", "{file}"], "is a file, not a folder"),
    ("experiments.ablate", ["--preset", "tiny", "--out", "{under_file}"], "lies under the file"),
    ("gralb_jax.robot.__main__", ["collect", "--out", "{file}", "--minutes", "0.1"], "is a file, not a folder"),
    ("gralb_jax.robot.__main__", ["collect", "--out", "{dir}/data", "--terrains", ","], "names no terrain"),
    ("gralb_jax.robot.__main__", ["collect", "--out", "{dir}/data", "--episode-s", "0.01"],
     "shorter than one control step"),
    ("gralb_jax.robot.__main__", ["bridge", "--robot", "udp://127.0.0.1:9", "--record", "{file}"],
     "is a file, not a folder"),
]


@pytest.mark.parametrize("module,argv,pattern", CASES, ids=[f"{m} {' '.join(a)}" for m, a, _ in CASES])
def test_bad_outputs_and_numbers_end_in_one_line_before_any_work(module, argv, pattern, paths, capsys):
    line = _main(module, [a.format(**paths) for a in argv], capsys)
    assert pattern in line, line


def test_one_writer_per_workdir_and_a_dead_writers_lock_is_taken_over(tmp_path, capsys):
    wd = str(tmp_path / "run")
    with runtime.FolderLock(wd, "training elsewhere"):
        line = _main("gralb_jax.train", ["--preset", "tiny", "--workdir", wd], capsys)
        assert f"in use by pid {os.getpid()}" in line and "training elsewhere" in line, line
    assert not os.path.exists(os.path.join(wd, ".lock"))  # released
    with open(os.path.join(wd, ".lock"), "w") as f:  # a holder that died (a killed run)
        json.dump({"pid": 2**22 + 12345, "host": socket.gethostname(), "purpose": "training"}, f)
    with runtime.FolderLock(wd, "training"):
        assert json.load(open(os.path.join(wd, ".lock")))["pid"] == os.getpid()
    assert "taking over the stale lock" in capsys.readouterr().err


def test_a_results_file_is_trusted_only_when_it_parses_and_matches_the_cell(tmp_path):
    cell = Cell("hc_disabled", "mb")
    want = reproduce.expected_config(cell, "tiny", 2, 0)
    path = str(tmp_path / cell.file)
    assert reproduce.usable(path, want) == "missing"
    open(path, "w").write('{"cell": "mb", "per_se')  # a write cut short
    assert reproduce.usable(path, want).startswith("unreadable")
    good = {"schema": reproduce.SCHEMA, "config_digest": reproduce.config_digest(want), "config": want.to_dict(),
            "per_seed": []}
    json.dump(good, open(path, "w"))
    assert reproduce.usable(path, want) is None
    for other in (reproduce.expected_config(cell, "small", 2, 0), reproduce.expected_config(cell, "tiny", 3, 0),
                  reproduce.expected_config(cell, "tiny", 2, 0, eval_episodes=5)):
        assert "another config" in reproduce.usable(path, other)
    # A file from before the schema: trusted where its own config is the cell's, and stamped then.
    json.dump({"config": want.to_dict(), "per_seed": []}, open(path, "w"))
    assert "another config" in reproduce.usable(path, reproduce.expected_config(cell, "small", 2, 0))
    assert reproduce.usable(path, want) is None
    assert json.load(open(path))["config_digest"] == reproduce.config_digest(want)


def test_figures_name_a_bad_file_and_refuse_mixed_presets(tmp_path, capsys):
    ok = {k: [] for k in figures.RESULT_KEYS}
    json.dump({**ok, "env": "hc_disabled", "cell": "mb", "preset": "tiny"}, open(tmp_path / "hc_disabled__mb.json", "w"))
    json.dump({**ok, "env": "hc_disabled", "cell": "grbal", "preset": "small"},
              open(tmp_path / "hc_disabled__grbal.json", "w"))
    with pytest.raises(GralbError, match="mixes presets: small: hc_disabled__grbal.json; tiny: hc_disabled__mb.json"):
        figures.load(str(tmp_path))
    open(tmp_path / "hc_disabled__grbal.json", "w").write("{")
    line = _main("experiments.figures", [str(tmp_path)], capsys)
    assert "hc_disabled__grbal.json does not parse" in line, line
    json.dump({"env": "hc_disabled"}, open(tmp_path / "hc_disabled__grbal.json", "w"))
    with pytest.raises(GralbError, match="is not a results file"):
        figures.load(str(tmp_path))


def test_an_ablation_readme_is_not_lost_to_a_truncated_file(tmp_path, capsys):
    (tmp_path / "README.md").write_text("the previous README")
    (tmp_path / "grbal.json").write_text('{"env": "hc_dis')
    line = _main("experiments.ablate", ["--preset", "tiny", "--readme", "--out", str(tmp_path)], capsys)
    assert "grbal.json does not parse" in line, line
    assert (tmp_path / "README.md").read_text() == "the previous README"


def test_a_lock_names_its_holder_by_pid_and_start_time(tmp_path, capsys):
    """A lock whose PID now belongs to another process (its start time differs), or that cannot be read, is taken
    over with a warning naming what was found; a live holder, or a live process it covers, keeps it."""
    wd = str(tmp_path)
    lock = os.path.join(wd, ".lock")
    me = {**runtime.process_identity(), "host": socket.gethostname(), "purpose": "training"}
    assert me["start"] is not None and me["boot"]
    cases = [({**me, "start": me["start"] + 1}, "now belongs to another process"),
             ("{not json", "cannot be read (not JSON"), ("", "cannot be read"), ('{"pid": "x"}', "no holder's pid"),
             ({**me, "pid": 2**22 + 7, "covers": [{"pid": 2**22 + 8, "start": 1, "boot": me["boot"]}]}, "no longer runs")]
    for content, message in cases:
        with open(lock, "w") as f:
            f.write(content if isinstance(content, str) else json.dumps(content))
        with runtime.FolderLock(wd, "training"):
            assert json.load(open(lock))["pid"] == os.getpid()
        err = capsys.readouterr().err
        assert "taking over the stale lock" in err and message in err, (content, err)
    for content in (me, {**me, "pid": 2**22 + 7, "covers": [runtime.process_identity()]}):
        with open(lock, "w") as f:
            json.dump(content, f)
        with pytest.raises(GralbError, match="in use by"):
            with runtime.FolderLock(wd, "training"):
                pass
    os.remove(lock)
    with runtime.FolderLock(wd, "training") as held:  # a holder names the processes it started
        held.cover([os.getpid()])
        assert [c["pid"] for c in json.load(open(lock))["covers"]] == [os.getpid()]
    assert not os.path.exists(lock)


def test_a_task_named_twice_is_refused():
    from gralb_jax import envs, test_tasks

    with pytest.raises(GralbError, match=r"names \(a\) more than once"):
        test_tasks.resolve_tasks(envs.make("hc_disabled"), "a,b,a", 100)
    assert test_tasks.resolve_tasks(envs.make("hc_disabled"), "b,a", 100) == ["b", "a"]


def _npz(path, **arrays):
    import numpy as np

    with open(path, "wb") as f:
        np.savez(f, **arrays)


@pytest.mark.parametrize("kind,message", [
    ("truncated", "is not a recorded set"), ("garbage", "is not a recorded set"), ("empty", "is not a recorded set"),
    ("no_meta", "is not a recorded set"), ("folder", "is a folder"), ("out_folder", "--out"),
    ("out_missing", "does not exist")])
def test_model_check_refuses_bad_files_before_scoring(tmp_path, kind, message, capsys):
    import numpy as np

    runs = tmp_path / "runs"
    runs.mkdir()
    tr, out = str(tmp_path / "tr.npz"), str(tmp_path / "mc.json")
    good = {k: np.zeros((1, 3, 2), np.float32) for k in ("obs", "act", "next_obs")}
    if kind == "truncated":
        _npz(tr, **good, meta=np.asarray('{"meta": {}, "sha256": ""}'))
        data = open(tr, "rb").read()
        open(tr, "wb").write(data[: len(data) // 2])
    elif kind == "garbage":
        open(tr, "wb").write(b"not a zip file at all")
    elif kind == "empty":
        open(tr, "wb").write(b"")
    elif kind == "no_meta":
        _npz(tr, **good)
    elif kind == "folder":
        os.mkdir(tr)
    elif kind == "out_folder":
        out = str(tmp_path)
    elif kind == "out_missing":
        out = str(tmp_path / "nowhere" / "mc.json")
    line = _main("experiments.model_check", ["--env", "hc_disabled", "--runs", str(runs), "--transitions", tr, "--out",
                                             out], capsys)
    assert message in line, line
    assert not [f for f in os.listdir(tmp_path) if ".tmp" in f]


def test_smaller_silent_cases_are_said(tmp_path, capsys):
    """Duplicate overrides get a notice; --resume over unreadable metrics rows says what it dropped and keeps the
    file as it was; a failed first checkpoint advises a fresh run, not --resume."""
    from gralb_jax import checkpoint as ckpt
    from gralb_jax import driver
    from gralb_jax.configs import parse_overrides

    assert parse_overrides(["learner.M=8", "learner.M=-5", "seed=1", "seed=1"]) == {"learner.M": "-5", "seed": "1"}
    err = capsys.readouterr().err
    assert "learner.M is given twice (8, then -5): the last one counts" in err and "seed" not in err
    path = str(tmp_path / "metrics.jsonl")
    text = '{"iteration": 0, "a": 1}\nnot json\n[1, 2]\n{"iteration": 1, "a": 2}\n{"iteration": 5}\n{"iter'
    open(path, "w").write(text)
    driver._reconcile_metrics(path, 2, None)
    assert [json.loads(x)["iteration"] for x in open(path)] == [0, 1]
    err = capsys.readouterr().err
    assert "2 line(s) that are not metrics rows dropped" in err
    assert open(path + ".unreadable").read() == text + "\n"
    open(path, "w").write('{"iteration": 0}\n{"itera')  # only the last line cut short by a stop: no warning
    driver._reconcile_metrics(path, 1, None)
    assert capsys.readouterr().err == ""
    d = tmp_path / "checkpoints"
    d.mkdir()
    assert "run again without --resume" in ckpt._advice(str(d), 1, "x")
    (d / "1").mkdir()
    assert ckpt._advice(str(d), 2, "the checkpoints before it are whole").endswith("(free space, then --resume)")


def test_an_edited_results_file_is_not_trusted(tmp_path):
    """reproduce writes each results file with its content's digest: an edited return is rerun by reproduce and
    refused by figures (and so by study and shift_study)."""
    cell = Cell("hc_disabled", "mb")
    want = reproduce.expected_config(cell, "tiny", 2, 0)
    path = str(tmp_path / cell.file)
    result = {"schema": reproduce.SCHEMA, "config_digest": reproduce.config_digest(want), "config": want.to_dict(),
              "env": "hc_disabled", "cell": "mb", "preset": "tiny",
              "per_seed": [{"seed": 0, "tasks": {"a": {"return_mean": 10.0}}}]}
    reproduce.write_results(path, result)
    assert reproduce.usable(path, want) is None and len(figures.load(str(tmp_path))) == 1
    r = json.load(open(path))
    r["per_seed"][0]["tasks"]["a"]["return_mean"] = 99.0
    json.dump(r, open(path, "w"))
    assert "does not match its digest" in reproduce.usable(path, want)
    with pytest.raises(GralbError, match="does not match its digest"):
        figures.load(str(tmp_path))
