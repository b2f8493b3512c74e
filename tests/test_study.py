"""The study's endpoints from synthetic results files whose intervals are known in closed form."""

import json
import math
import os

import numpy as np
import pytest
from scipy import stats

from experiments import study
from gralb_jax.errors import GralbError


def _cell(folder, env, cell, seeds, returns):
    per_seed = [{"seed": s, "tasks": {k: {"return_mean": r[i], "return_std": 1.0, "episode_length": 150}
                                      for i, k in enumerate("abc")}} for s, r in zip(seeds, returns, strict=True)]
    with open(os.path.join(folder, f"{env}__{cell}.json"), "w") as f:
        json.dump({"env": env, "cell": cell, "seeds": seeds, "eval_episodes": 4, "per_seed": per_seed}, f)


def test_primary_and_paired_endpoints(tmp_path):
    folder = str(tmp_path)
    g = np.array([[10.0, 20, 30], [12, 22, 35], [9, 25, 28], [15, 18, 33]])
    m = np.array([[5.0, 10, 20], [7, 12, 22], [6, 9, 25]])
    de = m + np.array([[1.0, 1, 1], [2, 2, 2], [0, 0, 0]])
    _cell(folder, "hc_disabled", "grbal", [100, 101, 102, 103], g.tolist())
    _cell(folder, "hc_disabled", "mb", [100, 101, 102], m.tolist())
    _cell(folder, "hc_disabled", "mbde", [100, 101, 102], de.tolist())
    with pytest.raises(GralbError, match="no PREREGISTRATION.md"):
        study.readme(folder)
    open(os.path.join(folder, "PREREGISTRATION.md"), "w").write("design\n")
    text = study.readme(folder)
    a, b = g.mean(1), m.mean(1)
    va, vb = a.var(ddof=1) / 4, b.var(ddof=1) / 3
    dof = (va + vb) ** 2 / (va**2 / 3 + vb**2 / 2)
    h = stats.t.ppf(0.975, dof) * math.sqrt(va + vb)
    d = a.mean() - b.mean()
    assert f"| **primary**: GrBAL - MB, mean of the tasks | {d:+.1f} [{d - h:+.1f}, {d + h:+.1f}] |" in text
    assert "GrBAL above MB" in text
    # paired: the per-seed differences 1, 2, 0 -> mean 1, t(0.975, 2) * 1 / sqrt(3)
    hp = stats.t.ppf(0.975, 2) / math.sqrt(3)
    assert f"| MB+DE - MB, mean of the tasks | +1.0 [{1 - hp:+.1f}, {1 + hp:+.1f}] | paired t" in text
    assert "## ant_crippled" in text and "Not complete" in text
    _cell(folder, "hc_disabled", "mbde", [200, 201, 202], de.tolist())
    with pytest.raises(GralbError, match="not the mb cell's"):
        study.readme(folder)


@pytest.mark.parametrize("content,message", [('{"models": {}}', "holds no scored model"), ('{"mod', "does not parse"),
                                             ("[1, 2]", "holds no scored model"),
                                             ('{"models": {"mb": {"groups": {}}}}', "lacks 'env'")])
def test_a_bad_model_check_file_is_one_line(tmp_path, content, message):
    folder = str(tmp_path)
    _cell(folder, "hc_disabled", "grbal", [100, 101], [[1.0, 2, 3], [2, 3, 4]])
    _cell(folder, "hc_disabled", "mb", [100, 101], [[1.0, 2, 3], [2, 3, 5]])
    open(os.path.join(folder, "PREREGISTRATION.md"), "w").write("design\n")
    open(os.path.join(folder, "model_check_hc_disabled.json"), "w").write(content)
    with pytest.raises(GralbError, match=message):
        study.readme(folder)
