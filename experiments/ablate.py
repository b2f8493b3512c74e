"""Ablations of GrBAL's adaptation on the validation tasks (the half-cheetah diagnosis), seeds batched.

    python -m experiments.ablate --env hc_disabled --preset small --seeds 3 [--only a,b] [--out DIR] [--jobs N]
        [field=value ...]

Each ablation is a set of config overrides on the base (env, preset, overrides): `train` ablations train
their own run (resumable, `DIR/runs/<name>`), `eval` ablations evaluate another ablation's checkpoint with
test-time changes. Every one is evaluated on `--validation` tasks drawn from the training distribution
(never the test tasks) with `--episodes` episodes each per seed, and writes `DIR/<name>.json` with the
validation return and K-step errors per seed and the last iteration's instruments (psi, the per-window
post/pre ratio, gradient norms and clipping). `DIR/README.md` tabulates them with 95% t intervals over
seeds; a choice is made on these numbers, never on the test tasks. `--jobs N` trains N ablations at once in
N processes (one core each), then evaluates the `eval` ablations the same way.

The `reference` ablation is GrBAL's meta-model as the reference code has it (every observation entry an input,
2 windows of M + K per step at `small`, an epoch counted in whole windows); `ref_*` each add one of the
current defaults' changes to it, `ref_all` all of them: the measurements behind those defaults.
"""

from __future__ import annotations

import json
import math
import os
import time

import jax
import numpy as np

from experiments import workers
from experiments.figures import folder_notes, mean_ci, welch_ci
from gralb_jax import experiment, runtime, test_tasks
from gralb_jax.configs import Config, apply_overrides, get_config, parse_overrides
from gralb_jax.driver import train
from gralb_jax.errors import GralbError

# The reference code's meta-model: every observation entry an input, an epoch counted in windows of M + K,
# the meta-batch holding about MB's batch in transitions ("reference_windows", filled in per preset), and a
# free step size psi.
REFERENCE = {"learner.model_inputs": "all", "trainer.epoch_unit": "window", "trainer.batch_size": "reference_windows", "learner.psi_param": "free"}
# name -> (kind, algorithm, overrides, the run an eval ablation loads, what it tests). M-relative values
# are filled in from the base config.
ABLATIONS = {
    "grbal": ("train", "grbal", {}, None, "the base: the defaults (psi in (0, 1) per tensor, second order, joint clip)"),
    "adapt_full_window": ("eval", "grbal", {"learner.adapt_min": "learner.M"}, "grbal", "adapt online only once M transitions exist"),
    "partial_windows": ("train", "grbal", {"trainer.partial_windows": True}, None, "meta-train on partial past windows too"),
    "fixed_psi_1e-3": ("train", "grbal", {"learner.learn_psi": False, "learner.inner_lr": 1e-3}, None, "psi fixed at 1e-3"),
    "fixed_psi_1e-2": ("train", "grbal", {"learner.learn_psi": False, "learner.inner_lr": 1e-2}, None, "psi fixed at 1e-2"),
    "fixed_psi_1e-1": ("train", "grbal", {"learner.learn_psi": False, "learner.inner_lr": 1e-1}, None, "psi fixed at 1e-1"),
    "psi_free": ("train", "grbal", {"learner.psi_param": "free"}, None, "a free psi (any sign, unbounded)"),
    "psi_sigmoid": ("train", "grbal", {"learner.psi_param": "sigmoid", "learner.psi_max": 1.0}, None, "psi in (0, 1) by a sigmoid"),
    "clip_apart": ("train", "grbal", {"trainer.clip_apart": True}, None, "theta and psi clipped apart"),
    "adapt_guard": ("eval", "grbal", {"learner.adapt_guard": True}, "grbal", "keep the prior where the step raises its window's loss"),
    "psi_per_parameter": ("train", "grbal", {"learner.psi_shape": "parameter"}, None, "a step size per parameter"),
    "first_order": ("train", "grbal", {"learner.first_order": True}, None, "first-order meta-gradient"),
    "meta_batch_10": ("train", "grbal", {"trainer.batch_size": 10}, None, "10 windows per meta-step (the reference run script)"),
    "meta_batch_32": ("train", "grbal", {"trainer.batch_size": 32}, None, "32 windows per meta-step"),
    "training_planner": ("eval", "grbal", {"planner.num_samples": "train_planner.num_samples", "planner.horizon": "train_planner.horizon"},
                         "grbal", "evaluate with the training planner"),
    "mb": ("train", "mb", {}, None, "MB"),
    "mbde_1e-2": ("eval", "mbde", {"learner.inner_lr": 1e-2}, "mb", "MB+DE, test-time step 1e-2"),
    "mbde_1e-3": ("eval", "mbde", {"learner.inner_lr": 1e-3}, "mb", "MB+DE, test-time step 1e-3"),
    "mbde_1e-4": ("eval", "mbde", {"learner.inner_lr": 1e-4}, "mb", "MB+DE, test-time step 1e-4"),
    # GrBAL's meta-model, from the reference code's to the defaults, one change at a time.
    "reference": ("train", "grbal", REFERENCE, None, "the reference code's meta-model: all inputs, the per-window "
                  "epoch and meta-batch"),
    "ref_batch": ("train", "grbal", {"learner.model_inputs": "all", "learner.psi_param": "free"}, None, "reference + MB's targets "
                  "per step (windows per K), at the reference's gradient steps"),
    "ref_inputs": ("train", "grbal", {**REFERENCE, "learner.model_inputs": "bounded"}, None,
                   "reference + no absolute position input"),
    "ref_sigmoid": ("train", "grbal", {**REFERENCE, "learner.psi_param": "sigmoid", "learner.psi_max": 1.0}, None,
                    "reference + psi in (0, 1) by a sigmoid"),
    "ref_partial": ("train", "grbal", {**REFERENCE, "trainer.partial_windows": True}, None,
                    "reference + meta-training on partial past windows"),
    "ref_all": ("train", "grbal", {"learner.psi_param": "sigmoid", "learner.psi_max": 1.0, "trainer.partial_windows": True}, None,
                "reference + all four changes"),
    "ref_batch_inputs": ("train", "grbal", {"learner.psi_param": "free"}, None, "reference + the meta-batch and the inputs"),
    "mb_all_inputs": ("train", "mb", {"learner.model_inputs": "all"}, None, "MB with the absolute position input"),
}
INSTRUMENTS = ("psi_min", "psi_median", "psi_max", "window_ratio_median", "window_ratio_p99", "window_worse_share",
               "clipped_share", "grad_norm_psi_max", "inner_grad_norm_max", "train_loss_pre", "train_loss_post")


def reference_windows(cfg) -> int:
    """The meta-batch before the per-target reading: windows of M + K holding about MB's batch of transitions."""
    w = max(1, round(get_config(cfg.env, "mb", cfg.preset).trainer.batch_size / (cfg.learner.M + cfg.learner.K)))
    return w + (w % 2) if w > 1 else w


def _resolve(overrides: dict, cfg) -> dict:
    """Overrides with field names as values (e.g. "learner.M") replaced by the base config's value."""
    names = cfg.flat()

    def value(v):
        if v == "reference_windows":
            return reference_windows(cfg)
        return names[v] if isinstance(v, str) and v in names else v

    return {k: value(v) for k, v in overrides.items()}


def _train_config(env: str, preset: str, seeds: int, base: dict, name: str):
    _, algo, over, _, _ = ABLATIONS[name]
    cfg = get_config(env, algo, preset, num_seeds=seeds, **base)
    return apply_overrides(cfg, _resolve(over, cfg))


def run_ablation(name: str, env: str, preset: str, seeds: int, base: dict, out: str, validation: int, episodes: int,
                 progress: bool = False, log=print) -> dict:
    kind, algo, over, source, what = ABLATIONS[name]
    t0 = time.perf_counter()
    run = name if kind == "train" else source
    cfg = _train_config(env, preset, seeds, base, run)
    workdir = os.path.join(out, "runs", run)
    if kind == "train" or not os.path.isdir(os.path.join(workdir, "checkpoints")):
        resume = os.path.isdir(os.path.join(workdir, "checkpoints"))
        train(cfg, workdir, resume=resume, progress=progress)
    exp, state = experiment.load(workdir)
    if kind == "eval":
        exp = experiment.for_test_time(exp, algo if algo != exp.cfg.algo else None,
                                       {k: str(v) for k, v in _resolve(over, exp.cfg).items()})
    table = test_tasks.validation_tasks(exp.env, validation)
    with runtime.phase(f"{name}: evaluating on {validation} validation tasks x {episodes} episodes x {seeds} seeds",
                       progress):
        res = experiment.evaluate(exp, state, table, episodes, experiment.init_keys(exp.cfg, offset=7), None)
    rows = [json.loads(line) for line in open(os.path.join(workdir, "metrics.jsonl")) if line.strip()]
    last = rows[-1]

    def per_seed(key):
        return [float(np.mean([r[v][key] for v in table])) for r in res]

    result = {"name": name, "kind": kind, "what": what, "env": env, "preset": preset, "seeds": list(exp.seeds),
              "config": exp.cfg.to_dict(), "card": jax.devices()[0].device_kind, "validation_tasks": validation,
              "episodes": episodes, "seconds": time.perf_counter() - t0,
              "validation_return": per_seed("return_mean"), "err_pre_median": per_seed("err_pre_median"),
              "err_post_median": per_seed("err_post_median"), "err_post_partial_median":
              per_seed("err_post_partial_median"), "plan_return_gap_median": per_seed("plan_return_gap_median"),
              "failed_episodes": [int(sum(r[v]["failed_episodes"] for v in table)) for r in res],
              "instruments": {k: last[k] for k in INSTRUMENTS if k in last},
              "psi_max_by_iteration": [r.get("psi_max") for r in rows]}
    with open(os.path.join(out, f"{name}.json"), "w") as f:
        json.dump(result, f)
    m, h = mean_ci(result["validation_return"])
    log(f"{name}: validation return {m:.1f} +- {h:.1f}, post-update error {np.mean(result['err_post_median']):.4f} "
        f"({result['seconds']:.0f} s)")
    return result


def _cell(values, nd=1):
    m, h = mean_ci(values)
    return f"{m:.{nd}f}" + ("" if math.isnan(h) else f" ± {h:.{nd}f}")


def _instrument(v):
    if v is None:
        return "-"
    v = np.asarray(v, np.float64)
    return f"{v.mean():.3g}" if v.ndim == 0 or v.size == 1 else f"{v.mean():.3g} ({v.min():.3g}..{v.max():.3g})"


def _read(path: str) -> dict:
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError) as e:
        raise GralbError(f"ablation results file {path} does not parse ({e.__class__.__name__}): rerun it with --only "
                         f"{os.path.basename(path)[:-5]} --force, or remove it") from None


def readme(out: str) -> str:
    results = [_read(os.path.join(out, f"{n}.json")) for n in ABLATIONS if os.path.exists(os.path.join(out, f"{n}.json"))]
    if not results:
        return ""
    r0 = results[0]
    lines = [f"# Ablations: {r0['env']} at `{r0['preset']}`, {len(r0['seeds'])} seeds", "",
             f"Validation: {r0['validation_tasks']} tasks drawn from the training distribution (never the test tasks), "
             f"{r0['episodes']} episodes each per seed. Mean over seeds ± 95% t half-width. Errors are per-seed "
             "medians of the K-step normalised error (partial: adapted on fewer than M transitions). Instruments: the "
             "last iteration's, mean over seeds (min..max).", "",
             f"Reproduce: `python -m experiments.ablate --env {r0['env']} --preset {r0['preset']} --seeds "
             f"{len(r0['seeds'])} --out {os.path.relpath(out)}`.", "",
             "| ablation | what | validation return | err pre | err post | err post, partial windows | plan gap | "
             "failed episodes | psi min / median / max | window post/pre median, p99, worse share | clipped share | s |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    lines[2:2] = folder_notes(out)
    # {"name": text}: runs whose clock was disturbed (a process paused, a machine shared)
    remarks_path = os.path.join(out, "remarks.json")
    remarks = json.load(open(remarks_path)) if os.path.exists(remarks_path) else {}
    for r in results:
        ins = r["instruments"]
        psi = " / ".join(_instrument(ins.get(k)) for k in ("psi_min", "psi_median", "psi_max")) if "psi_max" in ins else "-"
        win = ", ".join(_instrument(ins.get(k)) for k in ("window_ratio_median", "window_ratio_p99", "window_worse_share")) \
            if "window_ratio_median" in ins else "-"
        lines.append(f"| {r['name']} | {r['what']} | {_cell(r['validation_return'])} | {_cell(r['err_pre_median'], 4)} | "
                     f"{_cell(r['err_post_median'], 4)} | {_cell(r['err_post_partial_median'], 4)} | "
                     f"{_cell(r['plan_return_gap_median'])} | {sum(r['failed_episodes'])} | {psi} | {win} | "
                     f"{_instrument(ins.get('clipped_share'))} | {r['seconds']:.0f}"
                     f"{' (' + remarks[r['name']] + ')' if r['name'] in remarks else ''} |")
    return "\n".join(lines + [""] + findings(results)) + "\n"


# What the paper-size half-cheetah run showed (one seed, H200): the learned psi grew to a mean of 3.39,
# windows' post-update loss reached 5.7e16 (pre 1.36), and gradients were clipped.
PAPER_SYMPTOMS = {"psi_max": 3.39, "window_ratio_p99": 1e3}


def findings(results: list[dict]) -> list[str]:
    """Whether this size shows the paper-size symptoms, and which ablations differ from their base."""
    by = {r["name"]: r for r in results}
    grbal_like = [r for r in results if r["config"]["algo"] == "grbal" and r["kind"] == "train"
                  and Config.from_dict(r["config"]).learner.learn_psi]
    psi = [p for r in grbal_like for row in r["psi_max_by_iteration"] if row for p in np.ravel(row)]
    p99 = [v for r in grbal_like for v in np.ravel(r["instruments"].get("window_ratio_p99", []))]
    clip = [v for r in grbal_like for v in np.ravel(r["instruments"].get("clipped_share", []))]
    shown = bool(psi and p99) and (max(psi) >= PAPER_SYMPTOMS["psi_max"] or max(p99) >= PAPER_SYMPTOMS["window_ratio_p99"])
    out = ["## Findings", ""]
    if psi and p99:
        out.append(f"- The paper-size symptoms at this size: the learned psi's largest step size over every iteration "
                   f"of every learned-psi run is {max(psi):.3g} (paper size: a mean of 3.39), the worst last-iteration "
                   f"p99 of the per-window post/pre ratio {max(p99):.3g} (paper size: windows at 1e16), clipping on at "
                   f"most {100 * max(clip):.2g}% of the steps: {'shown' if shown else 'not shown'}.")
    for base, names in (("grbal", [n for n in by if by[n]["config"]["algo"] == "grbal" and n != "grbal"]),
                        ("mb", [n for n in by if n.startswith("mbde")])):
        if base not in by:
            continue
        differ = []
        for n in names:
            d, lo, hi = welch_ci(by[n]["validation_return"], by[base]["validation_return"])
            if not math.isnan(lo) and (lo > 0 or hi < 0):
                differ.append(f"{n} ({d:+.1f} [{lo:+.1f}, {hi:+.1f}])")
        out.append(f"- Validation return against `{base}` (Welch 95%): " +
                   (", ".join(differ) if differ else f"no ablation of {len(names)} differs beyond its interval") + ".")
    if "reference" in by:
        out.append("- The `ref_*` rows decide the meta-model's defaults by the rules of "
                   "`results/study_small/PREREGISTRATION.md`, on the paired model check of these runs "
                   "(`python -m experiments.model_check --split validation`), not on these returns alone.")
    else:
        out.append("- A default changes only on a difference shown here and at paper size; "
                   + ("this size shows the symptoms, so its differences can decide." if shown else
                      "this size does not show the paper-size symptoms, so the decision waits for the paper-size "
                      "ablations on a GPU (the same command with `--preset paper`)."))
    return out


def main(argv=None):
    p = runtime.ArgumentParser(prog="python -m experiments.ablate", description=runtime.summary(__doc__))
    p.add_argument("--env", default="hc_disabled")
    p.add_argument("--preset", default="small")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--only", default="", help=f"comma-separated ablations (default: all of {list(ABLATIONS)})")
    p.add_argument("--out", default=None, help="default: results/ablations_<env>_<preset>")
    p.add_argument("--validation", type=int, default=8, help="validation tasks")
    p.add_argument("--episodes", type=int, default=2, help="episodes per validation task and seed")
    p.add_argument("--force", action="store_true", help="rerun ablations whose results file exists")
    p.add_argument("--readme", action="store_true", help="only rewrite DIR/README.md from the results files there")
    p.add_argument("--jobs", type=int, default=workers.default_jobs(), help="ablations run at once, one process each "
                   "(default: one per core)")
    p.add_argument("--no-progress", action="store_true", help="no status lines (phases, iterations) on stderr")
    p.add_argument("overrides", nargs="*", help="base config overrides, section.field=value")
    args = p.parse_args(argv)
    names = [n.strip() for n in args.only.split(",") if n.strip()] or list(ABLATIONS)
    bad = [n for n in names if n not in ABLATIONS]
    if bad:
        raise GralbError(f"unknown ablations {bad}; choose from {list(ABLATIONS)}")
    if args.seeds < 1 or args.validation < 1 or args.episodes < 1:
        raise GralbError("--seeds, --validation and --episodes must be at least 1")
    base = parse_overrides(args.overrides)
    apply_overrides(get_config(args.env, "grbal", args.preset), base)  # a bad base override fails here, once
    runtime.setup()
    out = runtime.check_output_dir(args.out or os.path.join("results", f"ablations_{args.env}_{args.preset}"), "--out")
    os.makedirs(out, exist_ok=True)
    if args.readme:
        text = readme(out)
        runtime.write_text(os.path.join(out, "README.md"), text)
        print(text)
        return
    with runtime.FolderLock(out, f"ablations of {args.env} at {args.preset}") as lock:
        todo = [n for n in names if args.force or not os.path.exists(os.path.join(out, f"{n}.json"))]
        # An eval ablation needs its source's checkpoint: a source not trained yet trains first.
        sources = {ABLATIONS[n][3] for n in todo if ABLATIONS[n][0] == "eval"}
        todo = [s for s in ABLATIONS if s in sources and s not in todo
                and not os.path.isdir(os.path.join(out, "runs", s, "checkpoints"))] + todo
        t0 = time.perf_counter()
        for kind in ("train", "eval"):
            workers.run_jobs([(n, run_ablation, (n, args.env, args.preset, args.seeds, base, out, args.validation,
                                                 args.episodes), {"progress": not args.no_progress})
                              for n in todo if ABLATIONS[n][0] == kind], args.jobs, on_workers=lock.cover)
            runtime.write_text(os.path.join(out, "README.md"), readme(out))
        print(readme(out))
    print(f"ran {len(todo)} ablations in {time.perf_counter() - t0:.0f} s with {args.jobs} job(s)")


if __name__ == "__main__":
    runtime.run_cli(main)
