"""The GPU call planner: parts are the most seeds that fit a call, calls keep the cells' order, a cell whose one
seed cannot fit is refused, seeds already run are not planned again, measured results files replace the table;
and experiments/gpu_grid.sh runs a call's parts at tiny size, starts none it has no time left for, and packs
whole results files that merge into the cell's file."""

import json
import os
import subprocess
import sys
import tarfile

import pytest

from experiments import gpu_plan, merge
from experiments.cells import Cell
from gralb_jax.errors import GralbError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _costs(**seconds):
    return {("hc_disabled", k, "paper"): {"seconds": v, "source": "test", "startup_s": 30.0} for k, v in seconds.items()}


def test_parts_fill_calls_in_order_and_never_split_a_seed():
    costs = _costs(mb={1: 100.0, 5: 300.0}, grbal={1: 400.0, 5: 1200.0})
    assert gpu_plan.part_seconds(costs[("hc_disabled", "mb", "paper")], 3) == pytest.approx(200.0)
    assert gpu_plan.part_seconds(costs[("hc_disabled", "mb", "paper")], 6) is None  # never past what was measured
    cells = [Cell("hc_disabled", "mb"), Cell("hc_disabled", "grbal")]
    calls = gpu_plan.plan(cells, 5, 0, "paper", costs, call_s=560)
    # MB: 5 seeds x 300 s x 1.15 = 345 s fit one part; GrBAL: 2 seeds would take 600 x 1.15 s, so one a part.
    got = [[(p.cell.id, p.seed, p.seeds) for p in c] for c in calls]
    assert got[0] == [("hc_disabled__mb", 0, 5)] and [c[0][1:] for c in got[1:]] == [(s, 1) for s in range(5)]
    assert all(sum(p.seconds for p in c) <= 560 for c in calls)
    assert calls[1][0].spec == "hc_disabled__grbal:0:1:460" and calls[0][0].folder == "hc_disabled__mb_s0-4"
    # Two small parts share a call; a cell whose one seed does not fit is refused.
    small = gpu_plan.plan(cells[:1], 2, 7, "paper", _costs(mb={1: 100.0}), call_s=560)
    assert [(p.seed, p.seeds) for c in small for p in c] == [(7, 1), (8, 1)] and len(small) == 1
    with pytest.raises(GralbError, match="one seed needs about 690 s"):
        gpu_plan.plan(cells[1:], 1, 0, "paper", _costs(grbal={1: 600.0}), call_s=560)
    with pytest.raises(GralbError, match="no measured cost"):
        gpu_plan.plan([Cell("ant_crippled", "mb")], 1, 0, "paper", costs)
    assert "bash experiments/gpu_grid.sh 560" in gpu_plan.command(calls[0], "paper")
    # The committed table reads, and plans the cells.
    table = gpu_plan.load_table()
    assert gpu_plan.plan(cells, 5, 0, "paper", table)


def test_measured_seconds_and_seeds_already_run(tmp_path):
    folder = tmp_path / "results" / "seeds" / "hc_disabled__mb_s0-1"
    folder.mkdir(parents=True)
    for name, final in (("mb", 20.0), ("mbde", 25.0)):
        r = {"cell": name, "env": "hc_disabled", "preset": "paper", "seeds": [0, 1], "card": "X",
             "wall_s": {"process": 200.0, "final_eval": final}}
        (folder / f"hc_disabled__{name}.json").write_text(json.dumps(r))
    got = gpu_plan.measured([str(tmp_path / "results")], 30.0)
    assert got == {("hc_disabled", "mb", "paper"): {"seconds": {2: 275.0}, "source": "measured on X", "startup_s": 30.0}}
    calls = gpu_plan.plan([Cell("hc_disabled", "mb")], 4, 0, "paper", got, results=str(tmp_path / "results"))
    assert [(p.seed, p.seeds) for c in calls for p in c] == [(2, 2)]  # seeds 0 and 1 are in a part folder
    table = tmp_path / "costs.json"
    table.write_text(json.dumps({"startup_s": 30, "entries": [
        {"env": "hc_disabled", "kind": "mb", "preset": "paper", "seconds": {"1": 200, "5": 600}, "source": "test"}]}))
    with pytest.raises(GralbError, match=r"--command 9: the plan has 2 call\(s\)"):  # 3 seeds (506 s), then 2
        gpu_plan.main(["--cells", "hc_disabled__mb", "--costs", str(table), "--command", "9"])
    table.write_text("{}")
    with pytest.raises(GralbError, match="not a readable cost table"):
        gpu_plan.main(["--cells", "hc_disabled__mb", "--costs", str(table)])


def test_the_call_script_runs_whole_parts_at_tiny_and_they_merge(tmp_path):
    env = {**os.environ, "PATH": os.path.dirname(sys.executable) + os.pathsep + os.environ["PATH"],
           "PRESET": "tiny", "OUT": str(tmp_path / "out"), "GRALB_JAX_CACHE": str(tmp_path / "cache"),
           "PARTS": "hc_disabled__random:0:1:5 hc_disabled__random:1:1:5 hc_disabled__random:2:1:100000"}
    work = tmp_path / "tree"
    work.mkdir()
    os.symlink(os.path.join(ROOT, "experiments"), work / "experiments")
    run = subprocess.run(["bash", "experiments/gpu_grid.sh", "900"], cwd=work, env={**env, "PYTHONPATH": ROOT},
                         capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "== not started: hc_disabled__random_s2 (estimated 100000 s" in run.stdout
    assert run.stdout.count("exit 0 after") == 2
    with tarfile.open(tmp_path / "out" / "00_grid.tgz") as t:
        names = t.getnames()
        t.extractall(tmp_path / "back", filter="data")
    with tarfile.open(tmp_path / "out" / "01_cache.tgz") as t:  # the compilation cache, for a later call to carry
        assert any(n.endswith("-cache") or "jit_" in n for n in t.getnames()), t.getnames()[:5]
    assert sorted(names) == ["results/tiny/seeds/hc_disabled__random_s0/hc_disabled__random.json",
                             "results/tiny/seeds/hc_disabled__random_s1/hc_disabled__random.json"]
    parts = [str(tmp_path / "back" / os.path.dirname(n)) for n in sorted(names)]
    merge.merge(str(tmp_path / "merged"), parts, log=lambda *_: None)
    r = json.load(open(tmp_path / "merged" / "hc_disabled__random.json"))
    assert r["seeds"] == [0, 1] and r["config"]["num_seeds"] == 2
