"""Trajectory following on the simulated millirobot: Table 1 (GrBAL vs MB on the training
terrains) and Figs. 5-6 (GrBAL vs MB vs MB+DE under a missing leg, a slope, a pose-estimation error
and a pulled payload), with x-y plots.

    python -m gralb_jax.robot evaluate --grbal runs/millirobot_grbal --mb runs/millirobot_mb --out results/millirobot

Each episode starts the robot at the origin with a random heading, places the desired path at its
measured pose, and runs the policy (adapt on the last M transitions, random-shooting plan) at
10 Hz of simulated time for the trajectory's length. Cost: mean distance (cm) from the measured
position to the path (`millirobot.path_cost`); progress: fraction of the path's length reached.
Writes results.json, results.md, table1_xy.png, fig5_costs.png and fig6_xy.png.
"""

from __future__ import annotations

import numpy as np

from gralb_jax.robot import paths
from gralb_jax.robot.collect import run_episode
from gralb_jax.robot.sim import MillirobotSim

TEST_CONDITIONS = ("missing_leg", "slope", "pose_error", "payload")


def follow(policy, condition: str, trajectory: str, seed: int):
    sim = MillirobotSim(condition, seed=seed)
    sim.reset(yaw=float(np.random.default_rng(seed).uniform(-np.pi, np.pi)))
    policy.trajectory = trajectory
    states, setpoints, _ = run_episode(sim, policy, paths.PATHS[trajectory][2])
    xy = states[:, :2]
    return {**paths.path_cost(policy.path, xy), "xy": np.round(xy, 4).tolist(), "path": np.round(policy.path[::4], 4).tolist()}


def run_conditions(policies: dict, conditions, trajectories, episodes: int, seed: int = 0, log=print) -> dict:
    """{condition: {trajectory: {algo: {cost_cm, cost_std, progress, runs}}}} over `episodes` seeds."""
    out = {}
    for cond in conditions:
        for traj in trajectories:
            for algo, policy in policies.items():
                runs = [follow(policy, cond, traj, seed + 7919 * e) for e in range(episodes)]
                costs = [r["cost_cm"] for r in runs]
                out.setdefault(cond, {}).setdefault(traj, {})[algo] = {
                    "cost_cm": float(np.mean(costs)), "cost_std": float(np.std(costs)),
                    "progress": float(np.mean([r["progress"] for r in runs])), "runs": runs}
                log(f"{cond:12s} {traj:9s} {algo:6s} cost {np.mean(costs):6.2f} cm  progress "
                    f"{out[cond][traj][algo]['progress']:.2f}")
    return out


def markdown(results: dict, title: str) -> str:
    algos = list(next(iter(next(iter(results.values())).values())))
    trajs = list(next(iter(results.values())))
    lines = [f"### {title}", "", "cost: mean distance to the path (cm), progress in brackets", "",
             "| condition | algo | " + " | ".join(trajs) + " |", "|---|---|" + "---|" * len(trajs)]
    for cond, per in results.items():
        for algo in algos:
            cells = [f"{per[t][algo]['cost_cm']:.1f} ({per[t][algo]['progress']:.2f})" for t in trajs]
            lines.append(f"| {cond} | {algo} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _mean_ci(values) -> tuple[float, float]:
    """Mean over episodes and the half-width of its 95% t interval (nan with one episode)."""
    from scipy import stats  # noqa: PLC0415

    x = np.asarray(values, np.float64)
    if len(x) < 2:
        return float(x.mean()), float("nan")
    return float(x.mean()), float(stats.t.ppf(0.975, len(x) - 1) * x.std(ddof=1) / np.sqrt(len(x)))


def _label(algo: str, r: dict) -> str:
    """An algorithm's legend entry: the cost over its episodes (mean ± 95% t), as results.md gives it, and its
    progress along the path (a path stopped short has a low cost that means little)."""
    m, h = _mean_ci([run["cost_cm"] for run in r["runs"]])
    pm = ("" if np.isnan(h) else f" ± {h:.1f}")
    return f"{algo}: {m:.1f}{pm} cm, progress {r['progress']:.2f}"


def plot_xy(results: dict, path: str, title: str):
    """The first episode's x-y path of each algorithm on each (condition, trajectory), over the desired path; the
    legend gives every episode's mean cost and progress."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conds, trajs = list(results), list(next(iter(results.values())))
    fig, axes = plt.subplots(len(conds), len(trajs), figsize=(3.4 * len(trajs), 3.2 * len(conds)), squeeze=False)
    colors = {"grbal": "tab:blue", "mb": "tab:red", "mbde": "tab:green"}
    for i, cond in enumerate(conds):
        for j, traj in enumerate(trajs):
            ax = axes[i][j]
            for algo, r in results[cond][traj].items():
                run = r["runs"][0]
                p = np.asarray(run["path"])
                xy = np.asarray(run["xy"])
                ax.plot(xy[:, 0], xy[:, 1], color=colors.get(algo), label=_label(algo, r))
            ax.plot(p[:, 0], p[:, 1], "k:", label="desired path")
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_title(f"{cond} / {traj}", fontsize=9)
            ax.set_xlabel("x (m)", fontsize=7)
            ax.set_ylabel("y (m)", fontsize=7)
            ax.tick_params(labelsize=6)
            ax.legend(fontsize=5.5)
    fig.suptitle(f"{title}: first episode's path; legend: cost over all episodes (mean ± 95% t), progress")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_costs(results: dict, path: str):
    """Fig. 5: cost per condition and algorithm (mean over trajectories of each one's episode mean), with the
    progress reached written on each bar."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conds = list(results)
    algos = list(next(iter(next(iter(results.values())).values())))
    fig, ax = plt.subplots(figsize=(7.5, 3.8))
    width = 0.8 / len(algos)
    for k, algo in enumerate(algos):
        means = [np.mean([results[c][t][algo]["cost_cm"] for t in results[c]]) for c in conds]
        progress = [np.mean([results[c][t][algo]["progress"] for t in results[c]]) for c in conds]
        xs = np.arange(len(conds)) + k * width
        ax.bar(xs, means, width, label=algo)
        for x, m, pr in zip(xs, means, progress, strict=True):
            ax.annotate(f"{pr:.2f}", (x, m), textcoords="offset points", xytext=(0, 2), ha="center", fontsize=6)
    ax.set_xticks(np.arange(len(conds)) + 0.4 - width / 2, conds)
    ax.set_ylabel("mean distance to path (cm)")
    ax.set_xlabel("unseen condition (number on a bar: progress along the path reached, 1 = the whole path)")
    ax.set_title("simulated millirobot: unseen conditions (Fig. 5 style)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


__all__ = ["TEST_CONDITIONS", "follow", "markdown", "plot_costs", "plot_xy", "run_conditions"]
