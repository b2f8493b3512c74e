"""Markdown tables from a results folder of `experiments/gpu_session.sh` (or `compare.sh`).

    python -m experiments.summarize DIR

Training: per env and algorithm, per iteration, return, collection / meta-training seconds and the
collection K-step error before / after adaptation; totals with compile time. Evaluation: per test
task, return (mean +- std over episodes) and K-step error pre / post, for GrBAL, MB and MB+DE side
by side. Physics: steps/s per env and batch against brax and C MuJoCo.
"""

from __future__ import annotations

import argparse
import glob
import json
import os

from gralb_jax import runtime


def _fmt(x, nd=2):
    return "-" if x is None else (f"{x:.{nd}f}" if isinstance(x, float) else str(x))


def training(d):
    out = []
    for f in sorted(glob.glob(os.path.join(d, "*_metrics.jsonl"))):
        name = os.path.basename(f)[: -len("_metrics.jsonl")]
        rows = [json.loads(line) for line in open(f) if line.strip()]
        if not rows:
            continue
        out += [f"### training {name}", "",
                "| iteration | return | collect s | meta-train s | err pre / post (collection, mean) | median | data |",
                "| --- | --- | --- | --- | --- | --- | --- |"]
        for r in rows:
            out.append(f"| {r['iteration']} | {_fmt(r.get('return'))} | {_fmt(r.get('collect_s'))} | "
                       f"{_fmt(r.get('train_s'))} | {_fmt(r.get('collect_err_pre'), 4)} / "
                       f"{_fmt(r.get('collect_err_post'), 4)} | {_fmt(r.get('collect_err_pre_median'), 4)} / "
                       f"{_fmt(r.get('collect_err_post_median'), 4)} | {int(r.get('data_size', 0))} |")
        run = sum(r.get("iteration_s", 0.0) for r in rows)
        comp = sum(r.get(k, 0.0) for r in rows for k in r if k.startswith("compile_"))
        out += ["", f"{len(rows)} iterations: run {run:.1f} s (collection {sum(r.get('collect_s', 0) for r in rows):.1f}"
                f", meta-training {sum(r.get('train_s', 0) for r in rows):.1f}), compile {comp:.1f} s", ""]
    return out


def evaluation(d):
    out, by_env = [], {}
    for f in sorted(glob.glob(os.path.join(d, "*_eval.json"))):
        res = json.load(open(f))
        stem = os.path.basename(f)[: -len("_eval.json")]
        env = res.get("config", {}).get("env") or stem.rsplit("_", 1)[0]
        # the column is the file's name past the env ("grbal", "mbde", "grbal_fixedpsi", ...)
        label = stem[len(env) + 1:] if stem.startswith(env + "_") else stem
        results = res["results"]  # a list over seeds (older files: one dict); the table shows the first seed
        by_env.setdefault(env, {})[label] = results[0] if isinstance(results, list) else results
    known = ("grbal", "rebal", "mb", "mbde")
    for env, algos in by_env.items():
        names = [a for a in known if a in algos] + sorted(a for a in algos if a not in known)
        out += [f"### evaluation {env}", "", "| task | " + " | ".join(f"{a} return | {a} err pre / post" for a in names) + " |",
                "| --- |" + " --- | --- |" * len(names)]
        for t in [k for k in algos[names[0]] if not k.startswith("_")]:
            cells = []
            for a in names:
                r = algos[a].get(t, {})
                cells += [f"{_fmt(r.get('return_mean'), 1)} +- {_fmt(r.get('return_std'), 1)}",
                          f"{_fmt(r.get('err_pre'), 4)} / {_fmt(r.get('err_post'), 4)}"]
            out.append(f"| {t} | " + " | ".join(cells) + " |")
        out.append("")
    return out


def physics(d):
    out = []
    for f in sorted(glob.glob(os.path.join(d, "physics*.json"))):
        res = json.load(open(f))
        out += [f"### physics ({res.get('device')}, {os.path.basename(f)})", "",
                "| env | batch | ours steps/s | brax steps/s | ours / brax | ours with brax's solver / brax | same, brax's n_frames / brax | C mj_step | C rollout |",
                "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        c = {(r["env"], r["bench"]): r.get("steps_per_s") for r in res["rows"] if r["bench"].startswith("physics_c")}
        for r in res["rows"]:
            if r["bench"] != "physics":
                continue
            out.append(f"| {r['env']} | {r['batch']} | {r['steps_per_s']:.3g} | {_fmt(r.get('brax_physics_steps_per_s'))} | "
                       f"{_fmt(r.get('ratio_ours_over_brax'))} | {_fmt(r.get('ratio_like_for_like'))} | "
                       f"{_fmt(r.get('ratio_like_for_like_frames'))} | "
                       f"{_fmt(c.get((r['env'], 'physics_c_mujoco')), 0)} | {_fmt(c.get((r['env'], 'physics_c_mujoco_rollout')), 0)} |")
        out.append("")
    return out


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m experiments.summarize", description=runtime.summary(__doc__))
    p.add_argument("folder", help="a results folder of experiments/gpu_session.sh")
    args = p.parse_args(argv)
    if not os.path.isdir(args.folder):
        raise SystemExit(f"error: {args.folder} is not a folder")
    print("\n".join(training(args.folder) + evaluation(args.folder) + physics(args.folder)))


if __name__ == "__main__":
    main()
