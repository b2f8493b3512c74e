"""The shift study's endpoints from synthetic results files whose intervals are known in closed form."""

import json
import math
import os

import numpy as np
import pytest
from scipy import stats

from experiments import shift_study
from gralb_jax.errors import GralbError

LEVELS = {"0a": 0, "0b": 0, "1a": 1, "2a": 2}


def _cell(folder, env, cell, seeds, returns, levels=LEVELS):
    """returns [S, 4]: per seed, tasks 0a, 0b, 1a, 2a."""
    per_seed = [{"seed": s, "tasks": {k: {"return_mean": float(r[i]), "return_std": 1.0, "episode_length": 150}
                                      for i, k in enumerate(levels)}} for s, r in zip(seeds, returns, strict=True)]
    with open(os.path.join(folder, f"{env}__{cell}.json"), "w") as f:
        json.dump({"env": env, "cell": cell, "seeds": seeds, "eval_episodes": 2, "per_seed": per_seed,
                   "task_levels": levels, "code": {"commit": "ab" * 20, "dirty": False}}, f)


def test_contrast_is_paired_by_seed_with_welch_beside_it(tmp_path):
    folder = str(tmp_path)
    rng = np.random.default_rng(0)
    seeds = list(range(200, 206))
    m = rng.normal(50, 10, (6, 4))
    g = m + np.array([1.0, 3.0, 4.0, 9.0]) + rng.normal(0, 1, (6, 4))  # the gain grows with the level
    _cell(folder, "hc_mass_damping", "mb", seeds, m)
    _cell(folder, "hc_mass_damping", "grbal", seeds, g)
    with pytest.raises(GralbError, match="no PREREGISTRATION.md"):
        shift_study.readme(folder)
    open(os.path.join(folder, "PREREGISTRATION.md"), "w").write("design\n")
    text = shift_study.readme(folder)
    # Level returns: level 0 is the mean of tasks 0a and 0b.
    lv = lambda r: np.stack([r[:, :2].mean(1), r[:, 2], r[:, 3]], 1)  # noqa: E731
    D = lv(g) - lv(m)
    C = D[:, 2] - D[:, 0]
    h = stats.t.ppf(0.975, 5) * C.std(ddof=1) / math.sqrt(6)
    a, b = lv(g)[:, 2] - lv(g)[:, 0], lv(m)[:, 2] - lv(m)[:, 0]
    va, vb = a.var(ddof=1) / 6, b.var(ddof=1) / 6
    hw = stats.t.ppf(0.975, (va + vb) ** 2 / (va**2 / 5 + vb**2 / 5)) * math.sqrt(va + vb)
    row = (f"| **primary**: GrBAL (ours) - MB | {C.mean():+.1f} [{C.mean() - h:+.1f}, {C.mean() + h:+.1f}] | "
           f"{C.mean():+.1f} [{C.mean() - hw:+.1f}, {C.mean() + hw:+.1f}] |")
    assert row in text and "| grows |" in text
    assert os.path.exists(os.path.join(folder, "shift_gain.png")) and "commit abababababab (a clean tree)" in text
    # The paired interval is the narrower: the arms share each seed's draw.
    assert h < hw
    # Holm over one primary endpoint is the p itself.
    ends = shift_study.endpoints(shift_study.preregistered_results(folder))
    row = ends["hc_mass_damping"]["contrasts"]["grbal"]
    assert row["p_holm"] == pytest.approx(row["p"]) == pytest.approx(stats.ttest_1samp(C, 0).pvalue)
    # Unpaired seeds are refused; so is a file without task levels.
    _cell(folder, "hc_mass_damping", "grbal_paper", [300 + s for s in range(6)], g)
    with pytest.raises(GralbError, match="paired by seed"):
        shift_study.readme(folder)
    os.remove(os.path.join(folder, "hc_mass_damping__grbal_paper.json"))
    with open(os.path.join(folder, "hc_mass_damping__mb.json")) as f:
        r = json.load(f)
    del r["task_levels"]
    with open(os.path.join(folder, "hc_mass_damping__mb.json"), "w") as f:
        json.dump(r, f)
    with pytest.raises(GralbError, match="names no task levels"):
        shift_study.readme(folder)


def test_holm_and_tracking():
    adj = shift_study.holm({"a": 0.01, "b": 0.04, "c": 0.03})
    assert adj == pytest.approx({"a": 0.03, "c": 0.06, "b": 0.06})
    # Errors that fall exactly as returns rise correlate -1; noise correlates near 0.
    rng = np.random.default_rng(1)
    ret = rng.normal(size=(8, 3))
    own = {"mb": {"return": ret, "open_loop": np.exp(-ret), "kstep": np.exp(rng.normal(size=(8, 3)))}}
    tr = shift_study.tracking(own, resamples=200)
    assert tr["mean"]["open_loop"] == pytest.approx(-1.0)
    assert tr["difference"][0] < 0 and tr["difference"][2] < 0
