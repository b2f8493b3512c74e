"""The experiment grid at tiny size: cells write their results files with every seed, the MB+DE cell comes
from the MB cell, an existing cell is skipped, and the figures and README come from whatever cells exist."""

import json
import os

import numpy as np
import pytest

from experiments import figures, reproduce
from experiments.cells import Cell, cells_of


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    """A tiny grid of two seeds on hc_disabled: the random anchor and the MB cell (which writes MB+DE's)."""
    out = str(tmp_path_factory.mktemp("grid"))
    ran = reproduce.run_grid("tiny", 2, ["hc_disabled"], ["random", "mb"], out, progress=False, log=lambda *_: None)
    return out, ran


def test_grid_cells_results_and_figures(grid, tmp_path):
    out, ran = grid
    assert ran == ["hc_disabled__random", "hc_disabled__mb"]
    assert reproduce.run_grid("tiny", 2, ["hc_disabled"], ["random", "mb", "mbde"], out, progress=False,
                              log=lambda *_: None) == []  # every file exists: nothing runs again
    reproduce.run_trained(Cell("hc_disabled", "oracle", "a"), "tiny", 2, 0, None, 0, out, False, log=lambda *_: None)
    files = sorted(f for f in os.listdir(out) if f.endswith(".json"))
    assert files == ["hc_disabled__mb.json", "hc_disabled__mb_oracle_a.json", "hc_disabled__mbde.json",
                     "hc_disabled__random.json"]
    mb = json.load(open(os.path.join(out, "hc_disabled__mb.json")))
    mbde = json.load(open(os.path.join(out, "hc_disabled__mbde.json")))
    oracle = json.load(open(os.path.join(out, "hc_disabled__mb_oracle_a.json")))
    assert mb["seeds"] == [0, 1] and len(mb["per_seed"]) == 2 and mbde["algo"] == "mbde"
    assert [c["iteration"] for c in mb["curve"]] == [0, 1] and len(mb["curve"][1]["test_return"]["c"]) == 2
    for key in ("compile", "collection", "meta_training", "per_iteration_eval", "final_eval"):
        assert mb["wall_s"][key] >= 0
    assert set(mb["per_seed"][0]["tasks"]) == {"a", "b", "c"} and set(oracle["per_seed"][1]["tasks"]) == {"a"}
    assert oracle["oracle_task"] == "a" and oracle["config"]["trainer"]["num_envs"] == 3 * mb["config"]["trainer"]["num_envs"]
    assert oracle["curve"] == [] and oracle["iteration_episodes"] == 0  # no per-iteration evaluation
    # The same models, evaluated with and without the test-time step: the same training curve.
    assert [c["return"] for c in mb["curve"]] == [c["return"] for c in mbde["curve"]]
    assert mb["versions"]["jax"] and mb["card"]

    # A model-free cell: TRPO with MB's data, through the same driver, hook and results file.
    reproduce.run_trained(Cell("hc_disabled", "trpo"), "tiny", 2, 0, None, 1, out, False, log=lambda *_: None)
    trpo = json.load(open(os.path.join(out, "hc_disabled__trpo.json")))
    assert trpo["algo"] == "trpo" and trpo["budget"] == "low_data" and len(trpo["per_seed"]) == 2
    assert trpo["env_steps_per_iteration"] == 4 * 24 and [c["env_steps"] for c in trpo["curve"]] == [96, 192]
    assert trpo["wall_s"]["training"] > 0 and set(trpo["per_seed"][1]["tasks"]) == {"a", "b", "c"}

    figures.main([out])
    readme = open(os.path.join(out, "README.md")).read()
    assert "| GrBAL above TRPO with the same data on every task | (a) hc_disabled | - | not yet measured |" in readme
    assert os.path.exists(os.path.join(out, "fig4.png")) and os.path.exists(os.path.join(out, "fig3.png"))
    assert "| GrBAL above MB on every task | (a) hc_disabled | - | not yet measured |" in readme
    assert "`hc_disabled__grbal`" in readme  # listed among the missing cells
    # Fig. 3's table: the data each cell took (tiny MB: 2 iterations of its rollouts); no converged cells yet
    assert f"| hc_disabled | - | - | {2 * mb['env_steps_per_iteration']:,} | - | - | - |" in readme
    _figures_with_crafted_anchors(out, tmp_path)


def _crafted(r: dict) -> dict:
    """A results file edited by hand: without reproduce's content digest (which it no longer matches)."""
    return {k: v for k, v in r.items() if k != "content_digest"}


def _set_returns(folder: str, cell: str, letter: str, values) -> None:
    path = os.path.join(folder, f"hc_disabled__{cell}.json")
    r = json.load(open(path))
    for s, v in zip(r["per_seed"], values, strict=True):
        s["tasks"][letter]["return_mean"] = v
    json.dump(_crafted(r), open(path, "w"))


def _figures_with_crafted_anchors(out: str, tmp_path) -> None:
    """The tiny grid's results with task a's anchors set by hand: an oracle far above random (normalised, the
    interval by the delta method), then one below random (drawn apart in raw returns, no scale in the table);
    every figure builds and reads its files either way."""
    import shutil

    from experiments.cells import FIG7_RANGES

    for name, oracle in (("above", [10.0, 11.0]), ("below", [-5.0, -4.0])):
        folder = str(tmp_path / name)
        shutil.copytree(out, folder, ignore=shutil.ignore_patterns("runs", "*.png", "README.md"))
        # Stand-ins built from the MB cell for the figures this grid has no cells for: a GrBAL cell (Figs. 8, 9)
        # and the arm's Fig. 7 cells (the tasks renamed k, l, m).
        mb_file = json.load(open(os.path.join(folder, "hc_disabled__mb.json")))
        json.dump(_crafted({**mb_file, "cell": "grbal", "algo": "grbal"}),
                  open(os.path.join(folder, "hc_disabled__grbal.json"), "w"))
        for rng, bounds in FIG7_RANGES.items():
            arm = {**mb_file, "env": "arm_force", "cell": f"fig7_{rng}", "train_force_range": list(bounds),
                   "per_seed": [{**s, "tasks": dict(zip("klm", s["tasks"].values(), strict=True))}
                                for s in mb_file["per_seed"]]}
            json.dump(_crafted(arm), open(os.path.join(folder, f"arm_force__fig7_{rng}.json"), "w"))
        _set_returns(folder, "random", "a", [0.0, 1.0])
        _set_returns(folder, "mb_oracle_a", "a", oracle)
        _set_returns(folder, "mb", "a", [5.0, 6.0])
        res = figures.load(folder)
        scaled, raw = figures.fig4_rows(res)
        norm = figures.normalised(res, "hc_disabled", "a", res[("hc_disabled", "mb")])
        if name == "above":
            assert [letter for _, letter, _ in scaled] == ["a"] and [letter for _, letter, _ in raw] == ["b", "c"]
            np.testing.assert_allclose(norm, (np.array([5.0, 6.0]) - 0.5) / 10.0)
            assert scaled[0][2]["mb"][0] == pytest.approx(0.5)
        else:
            assert not scaled and [letter for _, letter, _ in raw] == ["a", "b", "c"] and norm is None
            assert raw[0][2]["oracle"][0] == pytest.approx(-4.5) and raw[0][2]["random"][0] == pytest.approx(0.5)
        figures.main([folder])
        for png in figures.FIGURES:
            assert os.path.getsize(os.path.join(folder, png)) > 1000, (name, png)
        readme = open(os.path.join(folder, "README.md")).read()
        assert ("no scale (oracle not above random)" in readme) == (name == "below")


def test_normalised_intervals_count_the_anchors():
    """The delta method's interval of (x - r) / (o - r): with constant anchors it is x's t interval scaled by
    1 / (o - r); with a constant x, the oracle's spread alone, by its derivative."""
    t2 = 4.302652729911275  # t(0.975, 2)
    n, h = figures.normalised_ci([1.0, 2.0, 3.0], [0.0, 0.0, 0.0], [10.0, 10.0, 10.0])
    assert n == pytest.approx(0.2) and h == pytest.approx(t2 * 1.0 / np.sqrt(3) / 10.0)
    n, h = figures.normalised_ci([5.0, 5.0, 5.0], [0.0, 0.0, 0.0], [9.0, 10.0, 11.0])
    assert n == pytest.approx(0.5) and h == pytest.approx(t2 * (5.0 / 100.0) * 1.0 / np.sqrt(3))


def test_statistics_against_closed_forms():
    m, h = figures.mean_ci([1.0, 2.0, 3.0])
    assert m == 2.0 and abs(h - 4.302652729911275 * 1.0 / np.sqrt(3)) < 1e-9  # t(0.975, 2) * sd / sqrt(n)
    d, lo, hi = figures.welch_ci([1.0, 2.0, 3.0], [1.0, 2.0, 3.0])
    assert d == 0.0 and lo < 0 < hi and abs(hi + lo) < 1e-12
    assert figures.verdict(0.1, 0.5) == "holds" and figures.verdict(-0.5, -0.1) == "does not hold"
    assert figures.verdict(-0.1, 0.5).startswith("not shown")


def test_model_check_scores_the_grids_models_on_one_recorded_set(grid, tmp_path):
    """The model check on a tiny grid's MB cell: MB and MB+DE scored on the same recorded transitions, the set
    regenerated bit-identically from its seed, a damaged set refused, and the scores equal to a loop over
    windows by hand."""
    import jax
    import jax.numpy as jnp

    from experiments import model_check as mc
    from gralb_jax import experiment
    from gralb_jax.algorithms.model_based.update_rules import adapt_or_keep
    from gralb_jax.errors import GralbError

    out, _ = grid
    small = dict(num_samples=8, horizon=3, noise_std=0.5, temperature=0.1, action_noise=0.3)
    path = str(tmp_path / "set.npz")
    res = mc.check("hc_disabled", os.path.join(out, "runs"), {"mb"}, ["test", "validation"], 1, 2, 0, path,
                   log=lambda *_: None, behaviour=small)
    assert set(res["models"]) == {"mb", "mbde"} and res["models"]["mb"]["seeds"] == [0, 1]
    assert set(res["tasks"]) == {"a", "b", "c", "v0", "v1"}
    again = mc.check("hc_disabled", os.path.join(out, "runs"), {"mb"}, ["test", "validation"], 1, 2, 0,
                     str(tmp_path / "b.npz"),
                     log=lambda *_: None, behaviour=small)
    assert again["sha256"] == res["sha256"]  # recorded afresh from the seed: the same bits
    rows = mc.table(res, "test")
    assert any(r.startswith("| mbde / mb |") and "paired" in r for r in rows)
    with np.load(path) as z:
        data = {k: z[k] for k in ("obs", "act", "next_obs")}
        meta = str(z["meta"])
    data["obs"][0, 0, 0] += 1.0
    np.savez(path, **data, meta=meta)
    with pytest.raises(GralbError, match="damaged"):
        mc.check("hc_disabled", os.path.join(out, "runs"), {"mb"}, ["test", "validation"], 1, 2, 0, path,
                 log=lambda *_: None, behaviour=small)

    # The scorer against a loop over end steps by hand (MB+DE adapts, so the windows' bounds matter).
    exp, state = experiment.load(os.path.join(out, "runs", "hc_disabled__mb"))
    exp = experiment.for_test_time(exp, "mbde")
    M, K = exp.cfg.learner.M, exp.cfg.learner.K
    data["obs"][0, 0, 0] -= 1.0
    scale = mc.delta_scale(data)
    assert not np.isfinite(scale[18]) and np.isfinite(scale).sum() == scale.size - 1
    past, future = mc.windows_at(data, M, K)
    params, norm = jax.tree.map(lambda x: x[1], (state.params, state.norm))  # seed 1
    got = np.asarray(mc.make_scorer(exp.learner, M, K, scale)(params, norm, past, future))
    T = data["obs"].shape[1]
    for n in (0, 3):
        for e in (1, K, K + 2, M + K, T):
            lo, mid = max(0, e - K - M), max(0, e - K)
            w = lambda a, b: mc.Transitions(*(jnp.asarray(data[k][n, a:b]) for k in ("obs", "act", "next_obs")),  # noqa: E731
                                            jnp.ones((b - a,)))
            model = adapt_or_keep(exp.learner, params, norm, w(lo, mid)) if mid > lo else exp.learner.unadapted(params)
            f = w(mid, e)
            live = np.isfinite(scale)  # the planar cheetah's com y never changes: left out
            errs = [float(np.mean(np.square((np.asarray(exp.learner.predict(model.theta, norm, (), f.obs[i], f.act[i])[0])
                                             - np.asarray(f.next_obs[i]))[live] / scale[live]))) for i in range(e - mid)]
            np.testing.assert_allclose(got[n, e - 1], np.mean(errs), rtol=2e-5)


def test_one_cell_type_names_parses_and_configures_every_cell():
    """Every cell of the grid: its name parses back to it, its files are the ones figures look for, and its
    config is the algorithm's preset with the cell's change (the oracle's task and data, Fig. 7's range, the
    model-free budget)."""
    from experiments.cells import FIG7_RANGES, GRID_ENVS, ORACLE_DATA
    from gralb_jax.configs import get_config
    from gralb_jax.errors import GralbError

    names = set()
    for env in GRID_ENVS:
        for cell in cells_of(env):
            assert Cell.parse(env, cell.name) == cell and cell.file == f"{env}__{cell.name}.json"
            names.add(cell.name)
    assert {"mb_oracle_a", "mb_oracle_g", "mb_oracle_m", "fig7_wide", "trpo_converged", "random"} <= names
    assert "mbde" not in names and [c.file for c in Cell("hc_disabled", "mb").outputs] == ["hc_disabled__mb.json",
                                                                                     "hc_disabled__mbde.json"]
    assert [c.name for c in cells_of("hc_disabled", ["mbde"])] == ["mbde"]  # mbde alone runs (as mb)
    mb = get_config("hc_disabled", "mb", "tiny", num_seeds=2, seed=3, **{"execution.split_timing": True})
    oracle = Cell("hc_disabled", "oracle", "b").config("tiny", 2, 3)
    assert oracle == mb.replace(**{"data.train_task": "b", "trainer.num_envs": ORACLE_DATA * mb.trainer.num_envs})
    assert Cell("arm_force", "fig7", "narrow").config("tiny", 1, 0).data.train_force_range == FIG7_RANGES["narrow"]
    trpo = Cell("ant_crippled", "trpo").config("tiny", 1, 0, eval_episodes=3)
    assert trpo.algo == "trpo" and trpo.budget == "low_data" and trpo.eval.episodes == 3
    assert Cell("hc_disabled", "mbde").config("tiny", 1, 0).algo == "mb"  # trains as mb
    for bad in (("hc_disabled", "grball", ""), ("hc_disabled", "oracle", ""), ("arm_force", "fig7", "huge"),
                ("hc_disabled", "mb", "a")):
        with pytest.raises(GralbError):
            Cell(*bad)


def _part(folder: str, src: str, name: str, i: int, out: str) -> str:
    """Seed i of a results file (and of its episodes) as the file a one-seed run of that seed writes: the inverse
    of a merge, written by hand from the file's layout."""
    from experiments import reproduce
    from gralb_jax.configs import Config

    r = json.load(open(os.path.join(src, name)))
    s = r["seeds"][i]
    pick = lambda v: ([v[i]] if isinstance(v, list) else {k: pick(x) for k, x in v.items()} if isinstance(v, dict)  # noqa: E731
                      else v)
    cfg = Config.from_dict(r["config"]).replace(seed=s, num_seeds=1)
    part = {**{k: v for k, v in r.items() if k != "content_digest"}, "seeds": [s], "per_seed": [r["per_seed"][i]],
            "curve": [pick(c) for c in r["curve"]], "config": cfg.to_dict(), "config_digest": reproduce.config_digest(cfg)}
    os.makedirs(os.path.join(out, folder), exist_ok=True)
    reproduce.write_results(os.path.join(out, folder, name), part)
    stem = name[:-len(".json")].split("__", 1)[1]
    episodes = os.path.join(src, "runs", "hc_disabled__mb", f"episodes_{stem}.npz")
    if os.path.exists(episodes):
        with np.load(episodes) as z:
            dest = os.path.join(out, folder, "runs", "hc_disabled__mb")
            os.makedirs(dest, exist_ok=True)
            np.savez(os.path.join(dest, f"episodes_{stem}.npz"), tasks=z["tasks"],
                     **{k: z[k][i:i + 1] for k in z.files if k != "tasks"})
    return os.path.join(out, folder)


def test_a_cells_seeds_run_apart_merge_into_the_whole_cells_file(grid, tmp_path):
    """Seeds run as separate programs (`--seed s --seeds 1`) merge into the file of one run of them all: the
    random anchor's parts really run, and compute what the two-seed run computed; the MB cell's two-seed file
    split by hand and merged back is that file again; overlapping, gapped, mismatched or edited parts are
    refused with OUT left as it was."""
    from experiments import merge, reproduce
    from gralb_jax.errors import GralbError

    out, _ = grid
    quiet = dict(log=lambda *_: None)
    parts = []
    for s in (0, 1):
        parts.append(str(tmp_path / f"random{s}"))
        reproduce.run_grid("tiny", 1, ["hc_disabled"], ["random"], parts[-1], seed=s, progress=False, **quiet)
    merged = str(tmp_path / "merged")
    merge.main([merged, *parts])
    whole = json.load(open(os.path.join(out, "hc_disabled__random.json")))
    got = json.load(open(os.path.join(merged, "hc_disabled__random.json")))
    assert got["seeds"] == [0, 1] and [p["seeds"] for p in got["parts"]] == [[0], [1]]
    for a, b in zip(got["per_seed"], whole["per_seed"], strict=True):
        assert a["seed"] == b["seed"]
        for k in ("a", "b", "c"):
            np.testing.assert_allclose(a["tasks"][k]["returns"], b["tasks"][k]["returns"], rtol=1e-5, atol=1e-4)
    # The grid trusts the merged file for the two-seed cell: nothing runs again.
    assert reproduce.run_grid("tiny", 2, ["hc_disabled"], ["random"], merged, progress=False, **quiet) == []

    # MB (and MB+DE) split by seed and merged back: the whole file, curve and episodes included.
    split = []
    for i in (0, 1):
        for c in ("mb", "mbde"):
            folder = _part(f"mb{i}", out, f"hc_disabled__{c}.json", i, str(tmp_path))
        split.append(folder)
    back = str(tmp_path / "back")
    written = merge.merge(back, split, **quiet)
    assert sorted(os.path.basename(w) for w in written) == ["hc_disabled__mb.json", "hc_disabled__mbde.json"]
    for c in ("mb", "mbde"):
        a, b = (json.load(open(os.path.join(d, f"hc_disabled__{c}.json"))) for d in (back, out))
        for k in ("per_seed", "curve", "seeds", "config", "config_digest", "task_levels"):
            assert a.get(k) == b.get(k), k
        assert reproduce.usable(os.path.join(back, f"hc_disabled__{c}.json"),
                                reproduce.expected_config(Cell("hc_disabled", c), "tiny", 2, 0)) is None
        with np.load(os.path.join(back, "runs", "hc_disabled__mb", f"episodes_{c}.npz")) as x, \
                np.load(os.path.join(out, "runs", "hc_disabled__mb", f"episodes_{c}.npz")) as y:
            assert sorted(x.files) == sorted(y.files) and all(np.array_equal(x[k], y[k]) for k in x.files)

    # Refusals, each before anything is written.
    before = sorted(os.listdir(back))
    assert merge.merge(back, [split[1]], **quiet) == []  # merged there already: left as it is
    dup = _part("dup", out, "hc_disabled__random.json", 1, str(tmp_path))  # seed 1 again, from another run
    with pytest.raises(GralbError, match=r"seed\(s\) \[1\] are in more than one part"):
        merge.merge(merged, [dup], **quiet)
    gap = _part("gap", out, "hc_disabled__random.json", 1, str(tmp_path))
    r = json.load(open(os.path.join(gap, "hc_disabled__random.json")))
    cfg = reproduce.Config.from_dict(r["config"]).replace(seed=2)
    r = {**r, "seeds": [2], "config": cfg.to_dict(), "config_digest": reproduce.config_digest(cfg)}
    reproduce.write_results(os.path.join(gap, "hc_disabled__random.json"), r)
    with pytest.raises(GralbError, match=r"lack \[1\]"):
        merge.merge(str(tmp_path / "g"), [parts[0], gap], **quiet)
    other = _part("other", out, "hc_disabled__random.json", 1, str(tmp_path))
    r = json.load(open(os.path.join(other, "hc_disabled__random.json")))
    cfg = reproduce.Config.from_dict(r["config"]).replace(**{"eval.episodes": 5})
    reproduce.write_results(os.path.join(other, "hc_disabled__random.json"),
                            {**r, "config": cfg.to_dict(), "config_digest": reproduce.config_digest(cfg)})
    with pytest.raises(GralbError, match=r"config differs .* in \['eval'\]"):
        merge.merge(str(tmp_path / "o"), [parts[0], other], **quiet)
    edited = os.path.join(parts[1], "hc_disabled__random.json")
    r = json.load(open(edited))
    r["per_seed"][0]["tasks"]["a"]["return_mean"] += 1.0
    json.dump(r, open(edited, "w"))
    with pytest.raises(GralbError, match="does not match its digest"):
        merge.merge(str(tmp_path / "e"), [parts[0], parts[1]], **quiet)
    assert sorted(os.listdir(back)) == before and not os.path.exists(str(tmp_path / "g" / "hc_disabled__random.json"))


def test_the_grid_split_over_processes_runs_each_cell_once(tmp_path):
    """Two processes of `reproduce --distributed` (started by gralb_jax.launch) split two cells: each runs
    one, no cell twice, every file written once; run again, neither runs anything; a split over another
    process count meets a live one with one line."""
    import subprocess
    import sys

    from gralb_jax import runtime

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = str(tmp_path / "grid")
    cells = "hc_disabled__random,hc_pier__random"
    cmd = [sys.executable, "-m", "gralb_jax.launch", "-n", "2", "--", sys.executable, "-m", "experiments.reproduce",
           "--preset", "tiny", "--seeds", "2", "--cells", cells, "--out", out, "--jobs", "1", "--no-progress",
           "--distributed"]
    env = dict(os.environ, PYTHONPATH=root)
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=root, env=env, timeout=900)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    lines = r.stdout.splitlines()
    for i, share in ((0, ("hc_disabled__random",)), (1, ("hc_pier__random",))):
        started = [ln.split("== ")[1].split(" (")[0] for ln in lines if ln.startswith(f"[{i}] == ")]
        assert started == list(share), lines
        assert f"[{i}] ran 1 cells" in r.stdout and f"(process {i} of 2)" in r.stdout
    assert sorted(f for f in os.listdir(out) if f.endswith(".json")) == sorted(c + ".json" for c in cells.split(","))
    assert reproduce.split(list(range(7)), (1, 3)) == [1, 4]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=root, env=env, timeout=900)
    assert r.returncode == 0 and "[0] ran 0 cells" in r.stdout and "[1] ran 0 cells" in r.stdout, r.stdout[-2000:]
    with runtime.FolderLock(out, "a split over 3", name=".lock.0-of-3"):
        r = subprocess.run(cmd[6:] + ["--process-id", "1", "--num-processes", "2"], capture_output=True, text=True,
                           cwd=root, env=env, timeout=300)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        f"error: {out} is in use by a grid split over 3 processes: run every process with the same process count "
        "(or wait for it to end)"], r.stderr


def test_grid_process_part_from_options_launcher_and_slurm(monkeypatch):
    """`reproduce --distributed` takes its place from the options, else gralb_jax.launch's variables, else
    SLURM's; a bad one gets one line."""
    import argparse

    import pytest

    from gralb_jax.errors import GralbError

    def part(**kw):
        return reproduce.process_part(argparse.Namespace(**{"distributed": True, "process_id": None,
                                                            "num_processes": None, **kw}))

    for name in ("GRALB_JAX_PROCESS_ID", "GRALB_JAX_NUM_PROCESSES", "SLURM_PROCID", "SLURM_NTASKS"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("SLURM_PROCID", "3")
    monkeypatch.setenv("SLURM_NTASKS", "8")
    assert part() == (3, 8)
    monkeypatch.setenv("GRALB_JAX_PROCESS_ID", "1")
    monkeypatch.setenv("GRALB_JAX_NUM_PROCESSES", "2")
    assert part() == (1, 2) and part(process_id=0, num_processes=4) == (0, 4)
    assert part(distributed=False) == (0, 1)
    with pytest.raises(GralbError, match=r"process id 4 is not in \[0, 2\)"):
        part(process_id=4)
    with pytest.raises(GralbError, match="need --distributed"):
        part(distributed=False, process_id=1)
