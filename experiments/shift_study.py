"""The preregistered shift dose-response study's endpoints, from its results folder.

    python -m experiments.shift_study results/shift_small

Reads the cells `experiments.reproduce` wrote there (grbal, grbal_paper, mb, mbde, rebal on each shift family,
each file's `task_levels` naming the level of every task) and, where present, the model check
(`model_check_<env>.json`, with each model's errors on its own evaluation episodes), and writes `DIR/README.md`
and `DIR/shift_gain.png`: the endpoints of `DIR/PREREGISTRATION.md` (which must exist), each with its interval.
The unit of replication is the seed; arms of one seed index are paired (common random numbers).
"""

from __future__ import annotations

import json
import math
import os

import numpy as np
from scipy import stats

from experiments.figures import folder_notes, welch_ci
from experiments.study import paired_ci, preregistered_results, read_model_check, readme_cli
from gralb_jax import runtime
from gralb_jax.errors import GralbError

FAMILIES = ("hc_mass_damping", "hc_unseen_joint")
ARMS = ("grbal", "grbal_paper")
NAMES = {"grbal": "GrBAL (ours)", "grbal_paper": "GrBAL (paper)", "mb": "MB", "mbde": "MB+DE", "rebal": "ReBAL"}
LEVELS = (0, 1, 2)
BOOTSTRAP = 10_000


def level_returns(result: dict) -> np.ndarray:
    """[S, 3]: each seed's mean return at each shift level (episodes averaged within a task, then tasks
    within the level), from the results file's `task_levels`."""
    levels = result.get("task_levels")
    if not levels:
        raise GralbError(f"{result['env']}__{result['cell']}: the results file names no task levels (not a shift "
                         "family's cell, or written before results carried them): rerun the cell")
    out = np.zeros((len(result["per_seed"]), len(LEVELS)))
    for s, seed in enumerate(result["per_seed"]):
        for lvl in LEVELS:
            vals = [t["return_mean"] for k, t in seed["tasks"].items() if levels[k] == lvl]
            if not vals:
                raise GralbError(f"{result['env']}__{result['cell']}: seed {seed['seed']} scored no level-{lvl} task")
            out[s, lvl] = np.mean(vals)
    return out


def paired_p(d) -> float:
    """Two-sided p of the paired t test of mean(d) = 0."""
    d = np.asarray(d, np.float64)
    return float(stats.ttest_1samp(d, 0.0).pvalue) if len(d) > 1 and d.std() > 0 else math.nan


def holm(pvalues: dict) -> dict:
    """Holm's step-down adjusted p-values of {name: p}."""
    names = sorted(pvalues, key=lambda k: pvalues[k])
    out, running = {}, 0.0
    for i, k in enumerate(names):
        running = max(running, min(1.0, (len(names) - i) * pvalues[k]))
        out[k] = running
    return out


def _ci(d, lo, hi) -> str:
    return f"{d:+.1f} [{lo:+.1f}, {hi:+.1f}]"


def _reading(lo, hi, grows="grows", shrinks="shrinks") -> str:
    if lo > 0:
        return grows
    if hi < 0:
        return shrinks
    return "no change shown (the interval spans 0)"


def detectable_paired(sd: float, n: int) -> float:
    """The mean paired difference a two-sided 5% paired t test detects with 80% power (n pairs, SD sd)."""
    return (stats.t.ppf(0.975, n - 1) + stats.t.ppf(0.8, n - 1)) * sd / math.sqrt(n)


def family_cells(results: dict, env: str) -> dict:
    """{cell: result} of a family, each checked to share the mb cell's seeds (the pairing)."""
    cells = {c: results[(env, c)] for c in NAMES if (env, c) in results}
    if "mb" in cells:
        for c, r in cells.items():
            if r["seeds"] != cells["mb"]["seeds"]:
                raise GralbError(f"{env}__{c}: seeds {r['seeds']} are not the mb cell's {cells['mb']['seeds']}: "
                                 "the arms are paired by seed")
    return cells


def endpoints(results: dict) -> dict:
    """{env: {...}} every endpoint's numbers: level returns, the contrasts with paired and Welch intervals,
    the p-values and Holm's adjustment over the primary four."""
    out, primary_p = {}, {}
    for env in FAMILIES:
        cells = family_cells(results, env)
        if "mb" not in cells:
            continue
        R = {c: level_returns(r) for c, r in cells.items()}
        m = R["mb"]
        e = {"cells": sorted(cells), "seeds": cells["mb"]["seeds"], "levels": {}, "contrasts": {}}
        for c, r in R.items():
            e["levels"][c] = [list(map(float, r[:, lvl])) for lvl in LEVELS]
        for c in (k for k in ("grbal", "grbal_paper", "mbde", "rebal") if k in R):
            D = R[c] - m  # [S, 3]
            C = D[:, 2] - D[:, 0]
            row = {"per_level": [paired_ci(R[c][:, lvl], m[:, lvl]) for lvl in LEVELS],
                   "contrast": paired_ci(D[:, 2], D[:, 0]),
                   "contrast_welch": welch_ci(R[c][:, 2] - R[c][:, 0], m[:, 2] - m[:, 0]),
                   "slope": paired_ci(D[:, 2] / 2, D[:, 0] / 2), "p": paired_p(C), "sd": float(C.std(ddof=1)),
                   "n": len(C)}
            e["contrasts"][c] = row
            if c in ARMS:
                primary_p[(env, c)] = row["p"]
        if "grbal" in R and "grbal_paper" in R:
            e["paper_minus_ours"] = [paired_ci(R["grbal_paper"][:, lvl], R["grbal"][:, lvl]) for lvl in LEVELS]
        out[env] = e
    adjusted = holm({k: p for k, p in primary_p.items() if not math.isnan(p)})
    for (env, c), p in adjusted.items():
        out[env]["contrasts"][c]["p_holm"] = p
    return out


def psi_spread(folder: str, env: str, cell: str) -> tuple[float, float, float] | None:
    """(min, median, max) over seeds of the last iteration's psi_min, psi_median, psi_max of a run (its metrics)."""
    path = os.path.join(folder, "runs", f"{env}__{cell}", "metrics.jsonl")
    if not os.path.exists(path):
        return None
    rows = [json.loads(line) for line in open(path) if line.strip()]
    if not rows or "psi_min" not in rows[-1]:
        return None
    last = rows[-1]
    return (float(np.min(last["psi_min"])), float(np.median(last["psi_median"])), float(np.max(last["psi_max"])))


# ---- the model check on each model's own episodes ---------------------------------------------------------
def own_table(mc: dict, levels: dict) -> dict:
    """{model: {"return", "kstep", "open_loop"}: [S, 3]} per seed and level, from the model check's `own`
    entries (return: mean over the level's tasks; errors: geometric mean over them)."""
    out = {}
    for name, m in mc["models"].items():
        own = m.get("own")
        if not own:
            continue
        arr = {}
        for key in ("return", "kstep", "open_loop"):
            per = np.zeros((len(m["seeds"]), len(LEVELS)))
            for lvl in LEVELS:
                vals = np.asarray([own[t][key] for t in own if levels[t] == lvl], np.float64)  # [tasks, S]
                per[:, lvl] = vals.mean(0) if key == "return" else np.exp(np.log(vals).mean(0))
            arr[key] = per
        out[name] = arr
    return out


def tracking(own: dict, rng_seed: int = 0, resamples: int = BOOTSTRAP) -> dict:
    """Spearman correlations, within each level over every model's seeds, of the seed's return with its log
    open-loop and log K-step error; their averages over the levels, and the 95% bootstrap interval (seed
    indices resampled, every model's seed s kept together) of avg(open) - avg(K-step)."""
    names = sorted(own)
    S = own[names[0]]["return"].shape[0]

    def rho(idx):
        out = {"open_loop": [], "kstep": []}
        for lvl in LEVELS:
            ret = np.concatenate([own[n]["return"][idx, lvl] for n in names])
            for key in out:
                err = np.concatenate([np.log(own[n][key][idx, lvl]) for n in names])
                out[key].append(stats.spearmanr(ret, err).statistic)
        return out

    base = rho(np.arange(S))
    rng = np.random.default_rng(rng_seed)
    diffs = []
    for _ in range(resamples):
        r = rho(rng.integers(0, S, S))
        diffs.append(np.nanmean(r["open_loop"]) - np.nanmean(r["kstep"]))
    lo, hi = np.nanpercentile(diffs, [2.5, 97.5])
    return {"models": names, "per_level": base, "mean": {k: float(np.mean(v)) for k, v in base.items()},
            "difference": (float(np.mean(base["open_loop"]) - np.mean(base["kstep"])), float(lo), float(hi))}


def gain_figure(ends: dict, path: str) -> None:
    """Adaptation's gain over MB against the shift level, one panel per family, paired 95% intervals."""
    from experiments.figures import _plt

    plt = _plt()
    fams = [f for f in FAMILIES if f in ends]
    fig, axes = plt.subplots(1, len(fams), figsize=(5 * len(fams), 3.4), squeeze=False)
    colors = {"grbal": "tab:red", "grbal_paper": "tab:pink", "mbde": "tab:green", "rebal": "tab:orange"}
    for ax, env in zip(axes[0], fams, strict=True):
        for i, (c, row) in enumerate(ends[env]["contrasts"].items()):
            x = np.asarray(LEVELS) + 0.06 * (i - 1.5)
            d = np.asarray([r[0] for r in row["per_level"]])
            err = np.asarray([[r[0] - r[1] for r in row["per_level"]], [r[2] - r[0] for r in row["per_level"]]])
            ax.errorbar(x, d, yerr=err, marker="o", capsize=3, color=colors[c], label=f"{NAMES[c]} - MB")
        ax.axhline(0, color="grey", linewidth=0.7)
        ax.set_xticks(LEVELS, ["0 (training)", "1 (moderate)", "2 (extreme)"])
        ax.set_xlabel("shift level")
        ax.set_ylabel("return difference to MB (paired by seed)")
        ax.set_title(f"{env}: {len(ends[env]['seeds'])} seeds, 95% paired t intervals", fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def family_section(env: str, e: dict, folder: str, results: dict) -> list[str]:
    levels = results[(env, "mb")]["task_levels"]
    per_level = {lvl: sorted(k for k, v in levels.items() if v == lvl) for lvl in LEVELS}
    mb = results[(env, "mb")]
    lines = [f"## {env}", "",
             f"Seeds {e['seeds'][0]}-{e['seeds'][-1]} ({len(e['seeds'])} per arm, paired by seed), "
             f"{mb['eval_episodes']} episodes per task and seed, T = "
             f"{next(iter(mb['per_seed'][0]['tasks'].values()))['episode_length']}; tasks per level: "
             + "; ".join(f"{lvl}: {', '.join(per_level[lvl])}" for lvl in LEVELS) + ".", "",
             "| arm | level 0 | level 1 | level 2 | seed SD (levels 0, 1, 2) |", "| --- | --- | --- | --- | --- |"]
    for c in e["levels"]:
        r = np.asarray(e["levels"][c])  # [3, S]
        h = [stats.t.ppf(0.975, r.shape[1] - 1) * x.std(ddof=1) / math.sqrt(r.shape[1]) for x in r]
        lines.append(f"| {NAMES[c]} | " + " | ".join(f"{x.mean():.1f} ± {hh:.1f}" for x, hh in zip(r, h, strict=True))
                     + " | " + ", ".join(f"{x.std(ddof=1):.1f}" for x in r) + " |")
    lines += ["", "Mean return ± 95% t half-width over seeds.", "",
              "| endpoint | level 2 - level 0 contrast [paired 95%] | Welch check | p (paired) | Holm p | reading |",
              "| --- | --- | --- | --- | --- | --- |"]
    for c, row in e["contrasts"].items():
        label = ("**primary**: " if c in ARMS else "") + f"{NAMES[c]} - MB"
        holm_p = f"{row['p_holm']:.3f}" if "p_holm" in row else "-"
        lines.append(f"| {label} | {_ci(*row['contrast'])} | {_ci(*row['contrast_welch'])} | {row['p']:.3f} | {holm_p} | "
                     f"{_reading(row['contrast'][1], row['contrast'][2])} |")
    lines += ["", "| difference to MB per level [paired 95%] | level 0 | level 1 | level 2 | slope per level |",
              "| --- | --- | --- | --- | --- |"]
    for c, row in e["contrasts"].items():
        lines.append(f"| {NAMES[c]} - MB | " + " | ".join(_ci(*x) for x in row["per_level"]) + f" | {_ci(*row['slope'])} |")
    if "paper_minus_ours" in e:
        lines.append("| GrBAL (paper) - GrBAL (ours) | " + " | ".join(_ci(*x) for x in e["paper_minus_ours"]) + " | - |")
    lines += ["", "The least-squares slope over levels 0, 1, 2 is half the level 2 - level 0 contrast (three equally "
              "spaced levels).", ""]
    for c in ARMS:
        if c in e["contrasts"]:
            row = e["contrasts"][c]
            lines.append(f"- Realised design, {NAMES[c]}: the contrast's SD over seeds is {row['sd']:.1f}; with "
                         f"{row['n']} pairs it is detected with 80% power at {detectable_paired(row['sd'], row['n']):.1f} "
                         "(two-sided 5%, unadjusted).")
    spreads = {c: psi_spread(folder, env, c) for c in ARMS}
    for c, sp in spreads.items():
        if sp:
            lines.append(f"- {NAMES[c]}'s step sizes after training: min {sp[0]:.4g}, median {sp[1]:.4g}, "
                         f"max {sp[2]:.4g} (over tensors or parameters and seeds; start 0.01).")
    lines.append("")
    path = os.path.join(folder, f"model_check_{env}.json")
    if os.path.exists(path):
        lines += model_check_section(read_model_check(path), levels)
    return lines


def model_check_section(mc: dict, levels: dict) -> list[str]:
    own = own_table(mc, levels)
    lines = [f"### Model check: open-loop H-step against K-step error (H = "
             f"{next(iter(mc['models'].values()))['H']})", "",
             "Geometric mean error over seeds (recorded set's scale), on each model's own test episodes and on the "
             f"recorded set ({mc['episodes']} true-physics episodes per task, SHA-256 {mc['sha256'][:12]}); an "
             "open-loop prediction that overflowed counts as 1e12 (its share of the scored steps is given):", "",
             "| model | level | own: K-step | own: open-loop | own: open-loop overflowed | recorded: K-step | "
             "recorded: open-loop |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for name, m in mc["models"].items():
        for lvl in LEVELS:
            tasks = [t for t, v in levels.items() if v == lvl]
            rec_k = np.exp(np.mean([np.log(m["groups"][f"{t}/full"]) for t in tasks]))
            rec_o = np.exp(np.mean([np.log(m["open_loop"][t]) for t in tasks]))
            o = own.get(name)
            ok = f"{np.exp(np.log(o['kstep'][:, lvl]).mean()):.4f}" if o else "-"
            oo = f"{np.exp(np.log(o['open_loop'][:, lvl]).mean()):.4f}" if o else "-"
            share = (np.mean([m["own"][t].get("open_loop_nonfinite", [0.0]) for t in tasks]) if o else None)
            of = f"{100 * share:.1f}%" if share is not None else "-"
            lines.append(f"| {name} | {lvl} | {ok} | {oo} | {of} | {rec_k:.4f} | {rec_o:.4f} |")
    if own:
        tr = tracking(own)
        lo_d, hi_d = tr["difference"][1], tr["difference"][2]
        verdict = ("the open-loop error tracks return better" if hi_d < 0 else
                   "the K-step error tracks return better" if lo_d > 0 else "no difference shown (the interval spans 0)")
        lines += ["", f"Spearman correlation of a seed's level return with its log error on its own episodes, within "
                  f"each level over the seeds of {', '.join(tr['models'])}:", "",
                  "| error | level 0 | level 1 | level 2 | mean |", "| --- | --- | --- | --- | --- |"]
        for key, label in (("open_loop", "open-loop H-step"), ("kstep", "K-step")):
            lines.append(f"| {label} | " + " | ".join(f"{v:+.3f}" for v in tr["per_level"][key])
                         + f" | {tr['mean'][key]:+.3f} |")
        lines += ["", f"Open-loop minus K-step mean correlation: {tr['difference'][0]:+.3f} [{lo_d:+.3f}, {hi_d:+.3f}] "
                  f"(95% bootstrap over seed indices, {BOOTSTRAP} resamples): {verdict}.", ""]
    return lines


def readme(folder: str) -> str:
    results = preregistered_results(folder)
    ends = endpoints(results)
    if not ends:
        raise GralbError(f"{folder}: no shift family has its mb cell yet")
    gain_figure(ends, os.path.join(folder, "shift_gain.png"))
    commits = sorted({(r.get("code") or {}).get("commit") or "unrecorded" for r in results.values()})
    dirty = any((r.get("code") or {}).get("dirty") for r in results.values())
    lines = ["# Does adaptation's gain grow with the shift? (`small`, preregistered)", "",
             "The design and the endpoints are fixed in `PREREGISTRATION.md` (committed before any run). Reproduce: "
             "the commands there, then `python -m experiments.shift_study " + os.path.relpath(folder) + "`. "
             f"Results files computed by commit {', '.join(c[:12] for c in commits)}"
             f"{' (a tree with uncommitted changes)' if dirty else ' (a clean tree)'}.", ""]
    lines += folder_notes(folder)
    lines += ["![GrBAL and the others minus MB against the shift level](shift_gain.png)", ""]
    for env in FAMILIES:
        if env in ends:
            lines += family_section(env, ends[env], folder, results)
    return "\n".join(lines) + "\n"


def main(argv=None):
    readme_cli("python -m experiments.shift_study", __doc__, readme, argv)


if __name__ == "__main__":
    runtime.run_cli(main)
