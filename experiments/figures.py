"""Figures 3, 4, 7, 8 and 9 and the README of a grid's results folder, from whatever cells exist.

    python -m experiments.figures results/small

Statistics: the unit of replication is the training seed. Each seed's episodes are averaged first;
means over seeds carry a 95% Student-t interval (n - 1 degrees of freedom; none with one seed). A
difference between two algorithms (GrBAL - MB) is a Welch interval over the two sets of seeds, which
share nothing but their seed numbers. Fig. 4 normalises a return affinely per task, with the random
policy at 0 and the MB oracle at 1 (a ratio R / R_oracle flips sign or explodes when returns are near
zero or negative, as many are at `small`), on the tasks where the oracle beats random by a margin (the
95% Welch interval of oracle - random above 0): a gap near or below 0 would flip and stretch every bar,
so those tasks are drawn apart in raw returns. A normalised interval counts the spread over seeds of the
cell and of both anchors (the delta method, Welch-Satterthwaite degrees of freedom).
"""

from __future__ import annotations

import glob
import json
import math
import os
import warnings

import numpy as np
from scipy import stats

from experiments.cells import COLORS, ENV_ORDER, FIG7_RANGES, GRID_ENVS, LABELS, Cell, cells_of, content_digest
from gralb_jax import runtime
from gralb_jax.algorithms.model_based.evaluation import HIST_EDGES
from gralb_jax.configs import Config
from gralb_jax.errors import GralbError

ALGOS = ("grbal", "rebal", "mb", "mbde")
# Fig. 4's bars: the model-based algorithms and TRPO with their data (the low-data regime).
BARS = ALGOS + ("trpo",)
# Fig. 3's dotted lines: the model-free baselines at their converged budget.
CONVERGED = ("trpo_converged", "maml", "ppo")
# Test tasks whose MB oracle the paper says GrBAL beats (pier (g), fast-adapting ant (j)).
ABOVE_ORACLE = ("g", "j")


RESULT_KEYS = ("env", "cell", "per_seed")


def load(folder: str) -> dict:
    """{(env, cell name): result} of every results file in folder; a file that does not parse or lacks a
    results file's keys, or a folder that mixes presets, is a one-line error naming it."""
    out, presets = {}, {}
    for path in sorted(glob.glob(os.path.join(folder, "*__*.json"))):
        try:
            with open(path) as f:
                r = json.load(f)
        except (OSError, ValueError) as e:
            raise GralbError(f"results file {path} does not parse ({e.__class__.__name__}): rerun its cell "
                             "(python -m experiments.reproduce reruns it) or remove it") from None
        missing = [k for k in RESULT_KEYS if not isinstance(r, dict) or k not in r]
        if missing:
            raise GralbError(f"{path} is not a results file (no {', '.join(missing)})")
        if "content_digest" in r and r["content_digest"] != content_digest(r):
            raise GralbError(f"{path}'s content does not match its digest (edited after it was written): rerun its "
                             "cell (python -m experiments.reproduce reruns it) or restore the file")
        out[(r["env"], r["cell"])] = r
        presets.setdefault(r.get("preset"), []).append(os.path.basename(path))
    if len({p for p in presets if p is not None}) > 1:
        raise GralbError(f"{folder} mixes presets: " + "; ".join(f"{p}: {', '.join(v[:3])}{' ...' if len(v) > 3 else ''}"
                                                              for p, v in sorted(presets.items()) if p is not None))
    return out


def seed_values(result: dict, letter: str, key: str = "return_mean") -> np.ndarray:
    """Per-seed value of `key` on task `letter` (episodes averaged within the seed)."""
    return np.asarray([s["tasks"][letter][key] for s in result["per_seed"] if letter in s["tasks"]], np.float64)


def mean_ci(x) -> tuple[float, float]:
    """Mean over seeds and the half-width of its 95% t interval (nan with fewer than 2 seeds)."""
    x = np.asarray(x, np.float64)
    if len(x) < 2:
        return (float(x.mean()) if len(x) else math.nan), math.nan
    return float(x.mean()), float(stats.t.ppf(0.975, len(x) - 1) * x.std(ddof=1) / math.sqrt(len(x)))


def welch_ci(a, b) -> tuple[float, float, float]:
    """mean(a) - mean(b) and its 95% Welch interval (lo, hi)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    d = a.mean() - b.mean()
    if len(a) < 2 or len(b) < 2:
        return float(d), math.nan, math.nan
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    se = math.sqrt(va + vb)
    if se == 0:
        return float(d), float(d), float(d)
    dof = (va + vb) ** 2 / (va**2 / (len(a) - 1) + vb**2 / (len(b) - 1))
    h = stats.t.ppf(0.975, dof) * se
    return float(d), float(d - h), float(d + h)


def verdict(lo: float, hi: float) -> str:
    if math.isnan(lo):
        return "not shown (one seed)"
    if lo > 0:
        return "holds"
    if hi < 0:
        return "does not hold"
    return "not shown (interval spans 0)"


def tasks_of(results: dict, env: str) -> list[str]:
    letters = set()
    for (e, cell), r in results.items():
        if e == env and Cell.parse(e, cell).kind != "fig7":
            for s in r["per_seed"]:
                letters |= set(s["tasks"])
    return sorted(letters)


def oracle_of(results: dict, env: str, letter: str):
    return results.get((env, Cell(env, "oracle", letter).name))


def anchors(results: dict, env: str, letter: str):
    """(random's, the MB oracle's) per-seed returns on `letter`, or None where either cell is missing."""
    rnd, orc = results.get((env, "random")), oracle_of(results, env, letter)
    if rnd is None or orc is None:
        return None
    return seed_values(rnd, letter), seed_values(orc, letter)


def oracle_margin(results: dict, env: str, letter: str) -> bool:
    """Whether the MB oracle beats random on `letter` by a margin: the 95% Welch interval of oracle - random
    lies above 0. Only then does random = 0, oracle = 1 make a scale (a gap near or below 0 would flip and
    stretch every bar)."""
    pair = anchors(results, env, letter)
    if pair is None:
        return False
    _, lo, _ = welch_ci(pair[1], pair[0])
    return not math.isnan(lo) and lo > 0


def normalised(results: dict, env: str, letter: str, result: dict):
    """Per-seed returns of `result` on `letter` with random = 0 and the MB oracle = 1, or None where the
    anchors are missing or the oracle has no margin over random (`oracle_margin`)."""
    if not oracle_margin(results, env, letter):
        return None
    rnd, orc = anchors(results, env, letter)
    return (seed_values(result, letter) - rnd.mean()) / (orc.mean() - rnd.mean())


def normalised_ci(x, rnd, orc) -> tuple[float, float]:
    """(x - r) / (o - r) at the seed means and the half-width of its 95% interval counting the spread over seeds
    of all three cells: the delta method's variance, with Welch-Satterthwaite's degrees of freedom."""
    x, rnd, orc = (np.asarray(v, np.float64) for v in (x, rnd, orc))
    mx, mr, mo = x.mean(), rnd.mean(), orc.mean()
    d = mo - mr
    n = (mx - mr) / d
    if min(len(x), len(rnd), len(orc)) < 2:
        return float(n), math.nan
    grads = (1 / d, (mx - mo) / d**2, -(mx - mr) / d**2)  # dn/dx, dn/dr, dn/do
    terms = [g**2 * v.var(ddof=1) / len(v) for g, v in zip(grads, (x, rnd, orc), strict=True)]
    var = sum(terms)
    if var == 0:
        return float(n), 0.0
    dof = var**2 / sum(t**2 / (len(v) - 1) for t, v in zip(terms, (x, rnd, orc), strict=True))
    return float(n), float(stats.t.ppf(0.975, dof) * math.sqrt(var))


# ---- figures -------------------------------------------------------------------------------------

def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, ax, title: str, path: str) -> bool:
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


def fig3(results: dict, path: str) -> bool:
    """Return on the test tasks (mean over the env's tasks) against the data used, per env; the converged
    model-free runs, trained on far more data than the axis holds, as labelled marks right of the curves."""
    envs_ = [e for e in ENV_ORDER if any((e, a) in results and results[(e, a)]["curve"] for a in ALGOS)]
    if not envs_:
        return False
    plt = _plt()
    fig, axes = plt.subplots(1, len(envs_), figsize=(4.2 * len(envs_), 3.8), squeeze=False)
    handles = {}
    for ax, env in zip(axes[0], envs_, strict=True):
        x_end = 0.0
        for algo in ALGOS:
            r = results.get((env, algo))
            if r is None or not r["curve"]:
                continue
            x = np.asarray([c["env_steps"] for c in r["curve"]], np.float64)
            x_end = max(x_end, float(x[-1]))
            # per iteration: mean over tasks of each seed's return, then mean and interval over seeds
            per = [np.mean([np.asarray(v) for v in c["test_return"].values()], axis=0) for c in r["curve"]]
            m = np.asarray([mean_ci(p)[0] for p in per])
            h = np.nan_to_num(np.asarray([mean_ci(p)[1] for p in per]))
            (line,) = ax.plot(x, m, color=COLORS[algo])
            ax.fill_between(x, m - h, m + h, color=COLORS[algo], alpha=0.15)
            handles.setdefault(LABELS[algo], line)
        # The paper's dotted lines: each converged run's final test return, a short mark past the curves' end
        # labelled with its own budget (it is not a point of this axis).
        for k, cell in enumerate(c for c in CONVERGED if (env, c) in results):
            r = results[(env, cell)]
            per = np.mean([seed_values(r, letter) for letter in r["per_seed"][0]["tasks"]], axis=0)
            m, h = mean_ci(per)
            xm = x_end * (1.06 + 0.07 * k)
            mark = ax.errorbar([xm], [m], yerr=[0 if math.isnan(h) else h], color=COLORS[cell], marker="_",
                               markersize=14, capsize=2, ls="none")
            ax.annotate(f"{env_steps(r) / 1e6:.2g}M", (xm, m), textcoords="offset points", xytext=(4, 3),
                        fontsize=6, color=COLORS[cell])
            handles.setdefault(f"{LABELS[cell]}: final return, its env steps beside the mark", mark)
        ax.axvline(x_end * 1.03, color="0.8", lw=0.6)
        ax.set_xlim(0, x_end * (1.1 + 0.07 * len(CONVERGED)))
        ax.set_xticks([t for t in ax.get_xticks() if 0 <= t <= x_end])  # the marks' x is no step count
        dt = next(results[(env, a)]["dt"] for a in ALGOS if (env, a) in results)
        ax.set_title(f"{env}", fontsize=10)
        ax.set_xlabel(f"env steps (x {dt} s); converged runs right of the line")
        ax.set_ylabel("test return (mean of tasks)")
    fig.legend(list(handles.values()), list(handles), loc="lower center", ncol=min(len(handles), 4), fontsize=7,
               frameon=False)
    fig.suptitle("Fig. 3: test return against data used (95% t over seeds)", fontsize=9)
    fig.tight_layout(rect=(0, 0.12, 1, 0.95))
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


def fig4_rows(results: dict):
    """Fig. 4's two panels: (env, letter, {cell: (mean, half-width)}) of the tasks where the MB oracle beats
    random by a margin, normalised (random 0, oracle 1), and of the other tasks in raw returns, with the
    anchors there as bars of their own."""
    scaled, raw = [], []
    for env in ENV_ORDER:
        for letter in tasks_of(results, env):
            cells = {a: results[(env, a)] for a in BARS if (env, a) in results
                     and len(seed_values(results[(env, a)], letter))}
            if not cells:
                continue
            pair = anchors(results, env, letter)
            if oracle_margin(results, env, letter):
                scaled.append((env, letter, {a: normalised_ci(seed_values(r, letter), *pair) for a, r in cells.items()}))
            else:
                anchors_ = {} if pair is None else {"random": pair[0], "oracle": pair[1]}
                raw.append((env, letter, {**{a: mean_ci(seed_values(r, letter)) for a, r in cells.items()},
                                          **{k: mean_ci(v) for k, v in anchors_.items()}}))
    return scaled, raw


def fig4(results: dict, path: str) -> bool:
    """Return per test task: random = 0 and MB oracle = 1 where the oracle beats random by a margin, mean over
    seeds with 95% intervals that count the anchors' spread too; the other tasks apart, in raw returns."""
    scaled, raw = fig4_rows(results)
    if not scaled and not raw:
        return False
    plt = _plt()
    widths = [max(1, len(scaled)), max(1, len(raw)) * 1.4]
    fig, axes = plt.subplots(1, 2, figsize=(max(8, 0.9 * (len(scaled) + 1.4 * len(raw)) + 2), 4.2),
                             gridspec_kw={"width_ratios": widths}, squeeze=False)
    ax, ax_raw = axes[0]

    def bars(ax, rows, names, colors):
        width = 0.8 / len(names)
        for j, name in enumerate(names):
            xs, ms, hs = [], [], []
            for i, (_, _, vals) in enumerate(rows):
                if name in vals:
                    m, h = vals[name]
                    xs.append(i + (j - (len(names) - 1) / 2) * width)
                    ms.append(m)
                    hs.append(0 if math.isnan(h) else h)
            ax.bar(xs, ms, width, yerr=hs, color=colors[name], label=LABELS.get(name, name), capsize=2)
        ax.set_xticks(range(len(rows)))
        ax.set_xticklabels([f"({letter})\n{env}" for env, letter, _ in rows], fontsize=7)
        ax.axhline(0.0, color="k", lw=0.5)

    bars(ax, scaled, BARS, COLORS)
    ax.axhline(1.0, color="k", lw=0.8, ls="--")
    ax.set_ylabel("return, random 0, MB oracle 1")
    ax.set_title("tasks where the MB oracle beats random (95% Welch interval of the gap above 0)", fontsize=8)
    if raw:
        colors = {**COLORS, "random": "0.75", "oracle": "0.35"}
        bars(ax_raw, raw, ("random", "oracle", *BARS), colors)
        ax_raw.set_ylabel("raw return")
        ax_raw.set_title("oracle not above random:\nraw returns", fontsize=8)
        for label in ax_raw.get_xticklabels():
            label.set_color("firebrick")
    else:
        ax_raw.axis("off")
    handles, labels = (ax_raw if raw else ax).get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=7, frameon=False)
    fig.suptitle("Fig. 4: return per test task, mean over seeds; intervals 95% over seeds, the normalised ones "
                 "counting random's and the oracle's spread too (delta method)", fontsize=8)
    fig.tight_layout(rect=(0, 0.07, 1, 0.95))
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


def _grbal_like(results):
    return [(env, a) for env in ENV_ORDER for a in ("grbal", "rebal") if (env, a) in results]


def _task_panels(results: dict, path: str, title: str, draw, extra: dict | None = None) -> bool:
    """One panel per (GrBAL or ReBAL cell, test task), `draw(ax, result, algo, letter)` filling each."""
    panels = [(env, a, letter) for env, a in _grbal_like(results) for letter in tasks_of(results, env)
              if letter in results[(env, a)]["per_seed"][0]["tasks"]]
    if not panels:
        return False
    plt = _plt()
    cols = 6
    rows_ = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows_, cols, figsize=(2.6 * cols, 2.1 * rows_), squeeze=False)
    for ax, (env, a, letter) in zip(axes.flat, panels, strict=False):
        draw(ax, results[(env, a)], a, letter)
        ax.set_title(f"({letter}) {LABELS[a]} {env}", fontsize=7)
        ax.tick_params(labelsize=6)
    for ax in list(axes.flat)[len(panels):]:
        ax.axis("off")
    # One legend for the figure, with every colour the panels draw in.
    handles = {"pre (before adaptation)": plt.Line2D([], [], color="0.5")}
    for a in sorted({a for _, a, _ in panels}, key=("grbal", "rebal").index):
        handles[f"post (after adaptation), {LABELS[a]}"] = plt.Line2D([], [], color=COLORS[a])
    for label, style in (extra or {}).items():
        handles[label] = plt.Line2D([], [], **style)
    fig.legend(list(handles.values()), list(handles), loc="lower center", ncol=len(handles), fontsize=7,
               frameon=False)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return True


def fig8(results: dict, path: str) -> bool:
    """Histograms of the K-step error before and after adaptation, per task, GrBAL and ReBAL."""
    edges = HIST_EDGES  # the bins every results file's histograms count in (evaluation.HIST_EDGES)
    centers = 0.5 * (edges[1:] + edges[:-1])

    def draw(ax, r, a, letter):
        pre = np.sum([s["tasks"][letter]["hist_pre"] for s in r["per_seed"]], axis=0)
        post = np.sum([s["tasks"][letter]["hist_post"] for s in r["per_seed"]], axis=0)
        ax.step(centers, pre / max(pre.sum(), 1), where="mid", color="0.5", label="pre")
        ax.step(centers, post / max(post.sum(), 1), where="mid", color=COLORS[a], label="post")
        ax.set_xlabel("log10 K-step error", fontsize=7)
        ax.set_ylabel("share of steps", fontsize=7)

    return _task_panels(results, path, "Fig. 8: K-step normalised error before (pre) and after (post) adaptation, "
                        "all seeds' episodes", draw)


def _log_axis(ax):
    """A log y-axis labelled at 1, 2 and 5 of each decade as plain numbers (a panel spans about one decade:
    a few labels, not a crowd of 10^x ones, and never none)."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter  # noqa: PLC0415

    ax.set_yscale("log")
    ax.yaxis.set_major_locator(LogLocator(base=10.0, subs=(1.0, 2.0, 5.0), numticks=8))
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax.yaxis.set_minor_formatter(NullFormatter())


def switch_steps(result: dict, letter: str) -> list[int]:
    """The steps where test task `letter`'s schedule switches, inside the episode: as the results file
    records them, or (files written before they were recorded) from the env's test task of that length."""
    stats_ = result["per_seed"][0]["tasks"][letter]
    if "switch_steps" in stats_:
        return list(stats_["switch_steps"])
    from gralb_jax import envs  # noqa: PLC0415 (only for results files without the steps)

    T = stats_["episode_length"]
    starts = np.asarray(envs.make(result["env"]).test_tasks(T)[letter][1].start_step)
    return [int(t) for t in starts if 0 < t < T]


def fig9(results: dict, path: str) -> bool:
    """The K-step error at each time step, pre vs post adaptation, per task (mean over seeds)."""
    def draw(ax, r, a, letter):
        for key, color, label in (("err_pre_t", "0.5", "pre"), ("err_post_t", COLORS[a], "post")):
            curves = np.asarray([[np.nan if v is None else v for v in s["tasks"][letter][key]] for s in r["per_seed"]])
            with warnings.catch_warnings():  # steps before the first full window have no error: NaN
                warnings.simplefilter("ignore", RuntimeWarning)
                ax.plot(np.nanmean(curves, axis=0), color=color, lw=0.8, label=label)
        for t in switch_steps(r, letter):
            ax.axvline(t, color="k", lw=0.6, ls=":")  # the task switches here
        _log_axis(ax)
        ax.set_xlabel("time step", fontsize=7)
        ax.set_ylabel("K-step error", fontsize=7)

    return _task_panels(results, path, "Fig. 9: K-step error at each step of an episode, pre vs post adaptation "
                        "(mean over seeds)", draw, {"the task switches": dict(color="k", lw=0.6, ls=":")})


def fig7(results: dict, path: str) -> bool:
    """The arm trained with GrBAL on forces from different ranges, tested on (k), (l), (m)."""
    names = [(r, Cell("arm_force", "fig7", r).name) for r in FIG7_RANGES]
    cells = [(r, results[("arm_force", n)]) for r, n in names if ("arm_force", n) in results]
    if not cells:
        return False
    plt = _plt()
    letters = ("k", "l", "m")
    fig, ax = plt.subplots(figsize=(6, 3.4))
    width = 0.8 / len(cells)
    for j, (name, r) in enumerate(cells):
        ms, hs = zip(*[mean_ci(seed_values(r, letter)) for letter in letters], strict=True)
        ax.bar(np.arange(3) + (j - (len(cells) - 1) / 2) * width, ms, width, yerr=np.nan_to_num(hs), capsize=2,
               label=f"{name}: g ~ U{tuple(r['train_force_range'])}")
    ax.set_xticks(range(3))
    ax.set_xticklabels([f"({x})" for x in letters])
    ax.set_ylabel("return (mean over seeds, 95% t)")
    return _save(plt, fig, ax, "Fig. 7: GrBAL on the arm, training forces from different ranges", path)


# Every figure of a results folder: file name -> fn(results, path) -> whether it drew (False: no cell for it).
FIGURES = {"fig3.png": fig3, "fig4.png": fig4, "fig7.png": fig7, "fig8.png": fig8, "fig9.png": fig9}


# ---- the README ----------------------------------------------------------------------------------

def _fmt(m, h, nd=1):
    if math.isnan(m):
        return "-"
    return f"{m:.{nd}f}" + ("" if math.isnan(h) else f" ± {h:.{nd}f}")


def _diff(d, lo, hi, nd=1):
    return f"{d:+.{nd}f}" + ("" if math.isnan(lo) else f" [{lo:+.{nd}f}, {hi:+.{nd}f}]")


def table(results: dict) -> list[str]:
    lines = ["| task | random | MB oracle | GrBAL | ReBAL | MB | MB+DE | TRPO | GrBAL normalised | GrBAL - MB | GrBAL - MB+DE |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for env in ENV_ORDER:
        for letter in tasks_of(results, env):
            cell = {}
            for name, key in (("random", (env, "random")), ("oracle", (env, Cell(env, "oracle", letter).name)),
                              *((a, (env, a)) for a in BARS)):
                r = results.get(key)
                cell[name] = seed_values(r, letter) if r is not None else np.zeros(0)
            row = [f"({letter}) {env}"] + [_fmt(*mean_ci(cell[n])) if len(cell[n]) else "-" for n in
                                           ("random", "oracle", *BARS)]
            if not len(cell["grbal"]) or anchors(results, env, letter) is None:
                row.append("-")
            elif oracle_margin(results, env, letter):
                row.append(_fmt(*normalised_ci(cell["grbal"], cell["random"], cell["oracle"]), nd=2))
            else:
                row.append("no scale (oracle not above random)")
            for other in ("mb", "mbde"):
                row.append(_diff(*welch_ci(cell["grbal"], cell[other])) if len(cell["grbal"]) and len(cell[other])
                           else "-")
            lines.append("| " + " | ".join(row) + " |")
    return lines


FIG3_CELLS = ("grbal", "rebal", "mb") + CONVERGED


def env_steps(result: dict) -> int:
    """Env steps one seed of a cell trained on."""
    return int(Config.from_dict(result["config"]).trainer.num_iterations * result["env_steps_per_iteration"])


def fig3_table(results: dict) -> list[str]:
    """Final test return of the model-based cells and of the converged model-free ones, per task, and the env
    steps each took; MAML-RL's return before its inner step beside its adapted one."""
    heads = [LABELS[c] for c in FIG3_CELLS[:4]] + ["MAML-RL before its step", LABELS["maml"], LABELS["ppo"]]
    lines = ["| task | " + " | ".join(heads) + " |", "| --- " * (len(heads) + 1) + "|"]
    cols = [(c, "return_mean") for c in FIG3_CELLS[:4]] + [("maml", "return_pre_mean"), ("maml", "return_mean"),
                                                          ("ppo", "return_mean")]
    for env in ENV_ORDER:
        for letter in tasks_of(results, env):
            row = [f"({letter}) {env}"]
            for cell, key in cols:
                r = results.get((env, cell))
                v = seed_values(r, letter, key) if r is not None and letter in r["per_seed"][0]["tasks"] else []
                row.append(_fmt(*mean_ci(v)) if len(v) else "-")
            lines.append("| " + " | ".join(row) + " |")
    lines += ["", "Env steps per seed:", "", "| env | " + " | ".join(LABELS[c] for c in FIG3_CELLS) + " |",
              "| --- " * (len(FIG3_CELLS) + 1) + "|"]
    for env in ENV_ORDER:
        if any((env, c) in results for c in FIG3_CELLS):
            lines.append(f"| {env} | " + " | ".join(f"{env_steps(results[(env, c)]):,}" if (env, c) in results else "-"
                                                     for c in FIG3_CELLS) + " |")
    return lines


def _compare(a, b, letter: str) -> tuple[str, str]:
    """(verdict, measured text) of "cell a's return above cell b's" on `letter`, by a Welch interval."""
    if a is None or b is None:
        return "not yet measured", "-"
    d, lo, hi = welch_ci(seed_values(a, letter), seed_values(b, letter))
    return verdict(lo, hi), _diff(d, lo, hi)


def claims(results: dict) -> list[str]:
    """The paper's claims, one line each, per task, with a verdict."""
    rows = ["| claim | task | measured | verdict |", "| --- | --- | --- | --- |"]
    overall = {}
    for env in ENV_ORDER:
        for letter in tasks_of(results, env):
            g = results.get((env, "grbal"))
            for other, claim in (("mb", "GrBAL above MB"), ("mbde", "GrBAL above MB+DE"),
                                 ("trpo", "GrBAL above TRPO with the same data")):
                v, text = _compare(g, results.get((env, other)), letter)
                rows.append(f"| {claim} on every task | ({letter}) {env} | {text} | {v} |")
                overall.setdefault(f"{claim} on every task", []).append(v)
            if letter in ABOVE_ORACLE:
                v, text = _compare(g, oracle_of(results, env, letter), letter)
                rows.append(f"| GrBAL above the MB oracle on (g) and (j) | ({letter}) {env} | {text} | {v} |")
                overall.setdefault("GrBAL above the MB oracle on (g) and (j)", []).append(v)
            if g is None:
                v, text = "not yet measured", "-"
            else:
                # Paired per seed: pre and post are the same episodes' windows; medians, since a few
                # windows far from the data dominate a mean.
                d = seed_values(g, letter, "err_post_median") - seed_values(g, letter, "err_pre_median")
                m, h = mean_ci(d)
                lo, hi = (m - h, m + h) if not math.isnan(h) else (math.nan, math.nan)
                v = verdict(-hi, -lo) if not math.isnan(lo) else "not shown (one seed)"
                text = f"median post - pre {_diff(m, lo, hi, 4)}"
            rows.append(f"| GrBAL's post-update error below pre-update on every task | ({letter}) {env} | {text} | {v} |")
            overall.setdefault("GrBAL's post-update error below pre-update on every task", []).append(v)
    summary = ["| claim | verdict over the measured tasks |", "| --- | --- |"]
    for claim, vs in overall.items():
        if all(v == "holds" for v in vs):
            s = f"holds on all {len(vs)} measured tasks"
        elif any(v == "does not hold" for v in vs):
            s = f"does not hold on {sum(v == 'does not hold' for v in vs)} of {len(vs)} tasks"
        else:
            s = f"holds on {sum(v == 'holds' for v in vs)} of {len(vs)}; not shown or not measured on the rest"
        summary.append(f"| {claim} | {s} |")
    return summary + [""] + rows


def missing(results: dict, preset: str, seeds: int) -> list[str]:
    """Cells of the grid with no results file, and the command that fills them."""
    out = []
    for env in GRID_ENVS:
        for cell in cells_of(env):
            out += [c.id for c in cell.outputs if (c.env, c.name) not in results]
    return out


def wall_table(results: dict, remarks: dict | None = None) -> list[str]:
    """Seconds per cell; `remarks` ({"env__cell": text}, from the folder's remarks.json) notes runs whose
    clock was disturbed (a process paused, a machine shared)."""
    remarks = remarks or {}
    lines = ["| cell | seeds | card | compile s | collection s | meta-training s | model-free training s | per-iteration eval s | final eval s | process s | remark |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for (env, cell), r in sorted(results.items()):
        w = r.get("wall_s", {})
        vals = [w.get(k) for k in ("compile", "collection", "meta_training", "training", "per_iteration_eval",
                                   "final_eval", "process")]
        lines.append(f"| {env}__{cell} | {len(r['seeds'])} | {r['card']} | " +
                     " | ".join("-" if v is None else f"{v:.0f}" for v in vals) + f" | {remarks.get(f'{env}__{cell}', '')} |")
    return lines


def _remarks(folder: str) -> dict:
    path = os.path.join(folder, "remarks.json")
    return json.load(open(path)) if os.path.exists(path) else {}


def folder_notes(folder: str) -> list[str]:
    """README lines of `folder/notes.md` (what holds for the whole folder: the defaults it ran under, the reading
    of its endpoints), then a blank line; none if the file does not exist."""
    path = os.path.join(folder, "notes.md")
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return [f.read().strip(), ""]


def readme(results: dict, folder: str, figures: list[str]) -> str:
    any_r = next(iter(results.values()))
    preset, seeds = any_r["preset"], len(any_r["seeds"])
    cfg = Config.from_dict(any_r["config"])
    miss = missing(results, preset, seeds)
    out_arg = os.path.relpath(folder)
    lines = [f"# Results: the `{preset}` grid", "",
             f"What holds now in `{out_arg}`, generated by `python -m experiments.figures {out_arg}` from the "
             f"results files beside this README (one per cell). {seeds} training seeds per cell, trained in one "
             "program; statistics over seeds (each seed's episodes averaged first), 95% Student-t intervals.", ""]
    if preset == "small":
        lines += ["**`small` is a CPU size, not the paper's.** It trains a 2 x 64 model for 8 iterations of 16 "
                  "rollouts of 150 steps (2400 env steps per iteration, MB oracles 7200), plans with 128-256 "
                  "candidates over 8-10 steps, and evaluates 150-step episodes. Returns at this size are not the "
                  "paper's and say little about its claims at paper size; they are the first complete answer this "
                  "code can give on a CPU, and a check that every part of the pipeline runs. The paper-size cells "
                  "are `python -m experiments.reproduce --preset paper --seeds 5` on a GPU.", ""]
    lines += folder_notes(folder)
    lines += ["Reproduce: `" + f"python -m experiments.reproduce --preset {preset} --seeds {seeds} "
              f"--eval-episodes {any_r.get('eval_episodes', cfg.eval.episodes)} --out {out_arg}` (skips the cells "
              f"that exist), then `python -m experiments.figures {out_arg}`.", "",
              "Cells: `random` (uniform random actions: Fig. 4's 0), `grbal`, `rebal`, `mb`, `mbde` (the mb cell's "
              "models with the test-time gradient step), `mb_oracle_<task>` (MB trained on that test task alone, "
              "its switching schedule included, with 3x MB's data per iteration: Fig. 4's 1), `fig7_<range>` (GrBAL "
              "on the arm with training forces from a range). Fig. 3's curves come from an evaluation on the test "
              "tasks after every iteration (the driver's hook, on the state just checkpointed). The model-free "
              "baselines: `trpo` (TRPO with MB's env steps, Fig. 4's low-data row), `trpo_converged` and `maml` "
              "(TRPO and MAML-RL with the converged budget, Fig. 3's dotted lines at their final test return; "
              "their curves are measured at about 10 iterations). TRPO and MAML-RL act with the policy's mean; "
              "MAML-RL's test episode follows its inner step on one stochastic rollout of the same task (the "
              "whole schedule of a switching task). `ppo` is brax's PPO (its networks, loss and training-notebook "
              "settings for halfcheetah, ant and pusher) with the converged budget, also a dotted line.", ""]
    lines += ["## The paper's claims", ""] + claims(results) + [""]
    lines += ["## Fig. 4 numbers: return per test task", "",
              "Raw returns (mean ± 95% t half-width over seeds), GrBAL normalised (random 0, MB oracle 1; the "
              "interval counts both anchors' spread; no scale where the oracle does not beat random by a margin, "
              "the 95% Welch interval of their gap above 0), and the differences GrBAL - MB and GrBAL - MB+DE "
              "with their 95% Welch intervals.", ""] + table(results) + [""]
    lines += ["## Fig. 3 numbers: the model-free baselines at their converged budget", "",
              "Final return per test task (mean ± 95% t half-width over seeds) of the model-based cells and of the "
              "model-free ones trained on their converged budget, and the env steps each took.", ""] + \
        fig3_table(results) + [""]
    lines += ["## Figures", ""] + [f"![{f}]({f})" for f in figures] + [""]
    lines += ["## Wall time per cell", "", "Seconds on the card named; compile apart from the rest.", ""] + \
        wall_table(results, _remarks(folder)) + [""]
    lines += ["## Missing cells", ""]
    if miss:
        lines += [f"{len(miss)} cells have no results yet: " + ", ".join(f"`{m}`" for m in miss) + ".", "",
                  f"Fill them with `python -m experiments.reproduce --preset {preset} --seeds {seeds} --out {out_arg}` "
                  "(add `--envs ENV` / `--algos KIND` to choose).", ""]
    else:
        lines += ["None.", ""]
    return "\n".join(lines)


def main(argv=None):
    p = runtime.ArgumentParser(prog="python -m experiments.figures", description=runtime.summary(__doc__))
    p.add_argument("folder", help="a results folder of experiments.reproduce")
    args = p.parse_args(argv)
    if not os.path.isdir(args.folder):
        raise GralbError(f"{args.folder} is not a folder")
    results = load(args.folder)
    if not results:
        raise GralbError(f"no results files (*__*.json) in {args.folder}")
    runtime.quiet()
    made = [name for name, fn in FIGURES.items() if fn(results, os.path.join(args.folder, name))]
    runtime.write_text(os.path.join(args.folder, "README.md"), readme(results, args.folder, made))
    print(f"wrote {', '.join(made)} and README.md in {args.folder} from {len(results)} cells")


if __name__ == "__main__":
    runtime.run_cli(main)
