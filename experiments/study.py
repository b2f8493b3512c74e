"""The preregistered adaptation study's endpoints, from its results folder.

    python -m experiments.study results/study_small

Reads the cells `experiments.reproduce` wrote there (grbal, mb, mbde, rebal per env) and, where present, the
model check (`model_check_<env>.json`), and writes `DIR/README.md`: the endpoints of `DIR/PREREGISTRATION.md`,
each with its interval, the realised spreads (seed SD, episode SD) and the difference the realised design
detects. The unit of replication is the seed: episodes are averaged within a seed first.
"""

from __future__ import annotations

import json
import math
import os

import numpy as np
from scipy import stats

from experiments import model_check
from experiments.figures import folder_notes, load, mean_ci, seed_values, welch_ci
from gralb_jax import runtime
from gralb_jax.errors import GralbError

ENVS = ("hc_disabled", "ant_crippled")
NAMES = {"grbal": "GrBAL", "mb": "MB", "mbde": "MB+DE", "rebal": "ReBAL"}


def paired_ci(a, b) -> tuple[float, float, float]:
    """mean(a - b) over paired seeds and its 95% paired t interval."""
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    if len(d) < 2:
        return float(d.mean()), math.nan, math.nan
    h = stats.t.ppf(0.975, len(d) - 1) * d.std(ddof=1) / math.sqrt(len(d))
    return float(d.mean()), float(d.mean() - h), float(d.mean() + h)


def task_mean(result: dict, letters) -> np.ndarray:
    """[S] each seed's mean return over `letters` (episodes averaged within the seed first)."""
    return np.mean([seed_values(result, k) for k in letters], axis=0)


def spreads(result: dict, letters) -> tuple[float, float]:
    """(seed SD of the per-task seed means, mean within-seed episode SD), averaged over the tasks."""
    seed_sd = float(np.mean([np.std(seed_values(result, k), ddof=1) for k in letters]))
    ep_sd = float(np.mean([np.mean(seed_values(result, k, "return_std")) for k in letters]))
    return seed_sd, ep_sd


def detectable(sd_a: float, sd_b: float, n_a: int, n_b: int) -> float:
    """The difference detected with 80% power by a two-sided 5% test of two independent means."""
    return (stats.norm.ppf(0.975) + stats.norm.ppf(0.8)) * math.sqrt(sd_a**2 / n_a + sd_b**2 / n_b)


def _ci(d, lo, hi) -> str:
    return f"{d:+.1f} [{lo:+.1f}, {hi:+.1f}]"


def _verdict(lo, hi, a: str, b: str) -> str:
    if math.isnan(lo):
        return "one seed: no interval"
    if lo > 0:
        return f"{a} above {b}"
    if hi < 0:
        return f"{a} below {b}"
    return "no difference shown (the interval spans 0)"


def error_figure(mc: dict, path: str) -> None:
    """The model check's K-step error at every step of the recorded episodes (geometric mean over seeds and
    episodes), one panel per split, log scale; the first M + K steps are the start-up (partial windows)."""
    from experiments.figures import _plt

    plt = _plt()
    splits = sorted(next(iter(mc["models"].values()))["per_step"])
    fig, axes = plt.subplots(1, len(splits), figsize=(5 * len(splits), 3.2), squeeze=False)
    for ax, split in zip(axes[0], splits, strict=True):
        for name, m in mc["models"].items():
            if name in ("grbal", "grbal:pre", "mb", "mbde", "rebal"):
                ax.plot(np.arange(1, len(m["per_step"][split]) + 1), m["per_step"][split], label=name,
                        linestyle="--" if ":" in name else "-", linewidth=1.2)
        m0 = next(iter(mc["models"].values()))
        ax.axvline(m0["M"] + m0["K"], color="grey", linewidth=0.6)
        ax.set_yscale("log")
        ax.set_xlabel("end step of the scored window")
        ax.set_ylabel("K-step error (recorded set's scale)")
        ax.set_title(f"{mc['env']}: {split} transitions (grey: M + K, full windows after)", fontsize=9)
    axes[0][-1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def env_section(results: dict, folder: str, env: str) -> list[str]:
    cells = {c: results[(env, c)] for c in NAMES if (env, c) in results}
    if "grbal" not in cells or "mb" not in cells:
        return [f"## {env}", "", f"Not complete: cells present {sorted(cells) or 'none'}.", ""]
    letters = sorted(cells["mb"]["per_seed"][0]["tasks"])
    g, m = cells["grbal"], cells["mb"]
    lines = [f"## {env}", "",
             f"Seeds {g['seeds'][0]}-{g['seeds'][-1]} ({len(g['seeds'])} per algorithm), {g['eval_episodes']} episodes "
             f"per task and seed, tasks {', '.join(f'({k})' for k in letters)}, T = "
             f"{g['per_seed'][0]['tasks'][letters[0]]['episode_length']}.", "",
             "| algorithm | seeds | " + " | ".join(f"({k})" for k in letters) + " | mean of the tasks | seed SD | episode SD |",
             "| --- | --- | " + " | ".join("---" for _ in letters) + " | --- | --- | --- |"]
    for c, r in cells.items():
        per = [mean_ci(seed_values(r, k)) for k in letters]
        mm, mh = mean_ci(task_mean(r, letters))
        ssd, esd = spreads(r, letters)
        lines.append(f"| {NAMES[c]} | {len(r['seeds'])} | " + " | ".join(f"{a:.1f} ± {h:.1f}" for a, h in per)
                     + f" | {mm:.1f} ± {mh:.1f} | {ssd:.1f} | {esd:.1f} |")
    lines += ["", "Mean ± 95% t half-width over seeds; seed SD: of a task's per-seed means; episode SD: within a seed.",
              "", "| endpoint | difference [95% interval] | interval | reading |", "| --- | --- | --- | --- |"]
    def row(label, a, b, names, paired=False):
        d = (paired_ci if paired else welch_ci)(a, b)
        how = ("paired t (same checkpoints)" if "mean" in label else "paired t") if paired else "Welch over seeds"
        lines.append(f"| {label} | {_ci(*d)} | {how} | {_verdict(d[1], d[2], *names)} |")

    row("**primary**: GrBAL - MB, mean of the tasks", task_mean(g, letters), task_mean(m, letters), ("GrBAL", "MB"))
    for k in letters:
        row(f"GrBAL - MB, ({k})", seed_values(g, k), seed_values(m, k), ("GrBAL", "MB"))
    if "mbde" in cells:
        de = cells["mbde"]
        if de["seeds"] != m["seeds"]:
            raise GralbError(f"{env}: the mbde cell's seeds {de['seeds']} are not the mb cell's {m['seeds']}")
        row("MB+DE - MB, mean of the tasks", task_mean(de, letters), task_mean(m, letters), ("MB+DE", "MB"), True)
        for k in letters:
            row(f"MB+DE - MB, ({k})", seed_values(de, k), seed_values(m, k), ("MB+DE", "MB"), True)
        row("GrBAL - MB+DE, mean of the tasks", task_mean(g, letters), task_mean(de, letters), ("GrBAL", "MB+DE"))
    if "rebal" in cells:
        row("ReBAL - MB, mean of the tasks", task_mean(cells["rebal"], letters), task_mean(m, letters), ("ReBAL", "MB"))
    sa, sb = np.std(task_mean(g, letters), ddof=1), np.std(task_mean(m, letters), ddof=1)
    lines += ["", f"Realised design: the seed SD of the mean of the tasks is {sa:.1f} (GrBAL) and {sb:.1f} (MB); with "
              f"{len(g['seeds'])} and {len(m['seeds'])} seeds the primary endpoint detects a difference of "
              f"{detectable(sa, sb, len(g['seeds']), len(m['seeds'])):.1f} with 80% power (two-sided 5%).", ""]
    path = os.path.join(folder, f"model_check_{env}.json")
    if os.path.exists(path):
        mc = read_model_check(path)
        error_figure(mc, os.path.join(folder, f"model_check_{env}.png"))
        lines += [f"### Model check ({mc['episodes']} recorded episodes per task, SHA-256 {mc['sha256'][:12]})", "",
                  f"![K-step error at every step](model_check_{env}.png)", "",
                  "Geometric mean K-step error in the recorded set's scale, [95% t interval over seeds]:", ""]
        lines += model_check.table(mc) + [""]
        for split in sorted({k.split("/")[0] for k in next(iter(mc["models"].values()))["groups"]}
                            & {"test", "validation"}):
            lines += model_check.table(mc, split) + [""]
    return lines


def read_model_check(path: str) -> dict:
    """A model check's results file (`experiments.model_check`), or one line naming why it is not one."""
    try:
        with open(path) as f:
            mc = json.load(f)
    except (OSError, ValueError) as e:
        raise GralbError(f"{path} does not parse ({e.__class__.__name__}): run experiments.model_check again or "
                         "remove it") from None
    models = mc.get("models") if isinstance(mc, dict) else None
    if not isinstance(models, dict) or not models or any(not isinstance(m, dict) or "groups" not in m
                                                         for m in models.values()):
        raise GralbError(f"{path} holds no scored model: run experiments.model_check again or remove it")
    for key in ("env", "episodes", "sha256"):
        if key not in mc:
            raise GralbError(f"{path} lacks {key!r}: not a model check's results; run it again or remove it")
    return mc


def preregistered_results(folder: str) -> dict:
    """The results files of a preregistered study's folder (`figures.load`); one line where the folder has no
    PREREGISTRATION.md (its README reports that file's endpoints) or no results file."""
    if not os.path.exists(os.path.join(folder, "PREREGISTRATION.md")):
        raise GralbError(f"{folder} has no PREREGISTRATION.md: the README reports its preregistered endpoints, so "
                         "the preregistration must be there")
    results = load(folder)
    if not results:
        raise GralbError(f"no results files in {folder}")
    return results


def readme(folder: str) -> str:
    results = preregistered_results(folder)
    lines = ["# The adaptation study at `small`: GrBAL against MB, preregistered", "",
             "The design, the endpoints and the decision rules are fixed in `PREREGISTRATION.md` (committed before any "
             "of these runs). Reproduce: the commands there, then `python -m experiments.study " +
             os.path.relpath(folder) + "`.", ""]
    lines += folder_notes(folder)  # the reading of the endpoints, written once they are in
    for env in ENVS:
        lines += env_section(results, folder, env)
    return "\n".join(lines) + "\n"


def readme_cli(prog: str, doc: str, readme_fn, argv=None) -> None:
    """A study's command line: `prog FOLDER` writes FOLDER/README.md from readme_fn(FOLDER) and prints it."""
    p = runtime.ArgumentParser(prog=prog, description=runtime.summary(doc))
    p.add_argument("folder")
    args = p.parse_args(argv)
    if not os.path.isdir(args.folder):
        raise GralbError(f"{args.folder!r} is not a folder")
    runtime.check_output_file(os.path.join(args.folder, "README.md"), "README")
    text = readme_fn(args.folder)
    runtime.write_text(os.path.join(args.folder, "README.md"), text)
    print(text)


def main(argv=None):
    readme_cli("python -m experiments.study", __doc__, readme, argv)


if __name__ == "__main__":
    runtime.run_cli(main)
