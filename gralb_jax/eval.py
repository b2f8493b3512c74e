"""Evaluate a checkpoint: Algorithm 2 on named test tasks with the test-time planner (n_A, H of Tables 3-5).

`python -m gralb_jax.eval --checkpoint DIR [--tasks b,c] [--episodes N]` prints a table of return
per task and the K-step model error before and after adaptation, and writes it as JSON.
"""

from __future__ import annotations

import os

import jax

from gralb_jax import experiment, runtime, test_tasks
from gralb_jax.configs import EVAL_FIELDS, apply_overrides, matches, parse_overrides
from gralb_jax.errors import GralbError


def main(argv=None):
    p = runtime.ArgumentParser(prog="python -m gralb_jax.eval", description=runtime.summary(__doc__))
    p.add_argument("--checkpoint", required=True, help="training workdir (or its checkpoints/ or checkpoints/N)")
    p.add_argument("--tasks", default="", help="comma-separated test task letters (default: all of the env)")
    p.add_argument("--validation", type=runtime.count(0, 4096), default=0,
                   help="evaluate on N validation tasks (held-out draws from the training distribution) instead")
    p.add_argument("--episodes", type=runtime.count(1, 4096), default=None, help="episodes per task (default: the config's eval.episodes)")
    p.add_argument("--episode-length", type=runtime.count(2, 100_000), default=None, help="steps per episode (default: training T)")
    p.add_argument("--algo", default=None, help="evaluate an MB checkpoint as MB+DE (mbde) or vice versa")
    p.add_argument("--seed", type=int, default=1, help="evaluation key (seed i of a seed batch: seed + i)")
    p.add_argument("--out", default=None, help="JSON output path (default: <workdir>/eval_<algo>.json, beside the "
                   "training run's own eval.json; an existing file is replaced, and said so)")
    p.add_argument("overrides", nargs="*", help=f"test-time config overrides, section.field=value, of {', '.join(EVAL_FIELDS)}")
    args = p.parse_args(argv)
    runtime.setup()
    if args.episodes is not None and args.episodes < 1:
        raise GralbError("--episodes must be at least 1")
    overrides = parse_overrides(args.overrides)
    bad = sorted(k for k in overrides if not matches(k, EVAL_FIELDS))
    if bad:
        raise GralbError(f"eval cannot override {bad}: only test-time fields {', '.join(EVAL_FIELDS)}")
    if not os.path.exists(os.path.abspath(args.checkpoint)):
        raise GralbError(f"checkpoint {args.checkpoint!r} does not exist")
    workdir, step = experiment.workdir_of(args.checkpoint)
    saved = experiment.saved_config(workdir, step)[2]
    apply_overrides(saved, overrides)  # bad values fail before anything loads
    out = runtime.check_output_file(args.out or os.path.join(workdir, f"eval_{args.algo or saved.algo}.json"), "--out")
    if os.path.exists(out):
        print(f"{out} exists: this evaluation replaces it")
    with runtime.phase(f"loading {args.checkpoint}"):
        exp, state = experiment.load(args.checkpoint)
    if exp.env.offline:
        raise GralbError(f"{exp.cfg.env} is evaluated on its simulated robot: python -m gralb_jax.robot evaluate "
                         f"--grbal {args.checkpoint} [--mb MB_CHECKPOINT]")
    exp = experiment.for_test_time(exp, args.algo, overrides)
    cfg = exp.cfg
    precision = cfg.execution.matmul_precision
    if precision != "default":  # the trained (or overridden) precision, before anything is traced
        jax.config.update("jax_default_matmul_precision", precision)
    T = args.episode_length or experiment.eval_episode_length(cfg)
    if not exp.model_free and T < cfg.learner.M + cfg.learner.K + 1:
        raise GralbError(f"--episode-length must exceed learner.M + learner.K = {cfg.learner.M + cfg.learner.K}")
    if args.validation < 0 or (args.validation and args.tasks):
        raise GralbError("--validation takes a count >= 1 and replaces --tasks: choose one")
    letters = test_tasks.validation_tasks(exp.env, args.validation) if args.validation else \
        test_tasks.resolve_tasks(exp.env, args.tasks, T)
    episodes = args.episodes or cfg.eval.episodes
    experiment.check_memory(cfg.replace(**{"eval.episode_length": T, "eval.episodes": episodes}), exp.env)
    keys = jax.numpy.stack([jax.random.PRNGKey(args.seed + i) for i in range(cfg.num_seeds)])
    what = (f"evaluating on {len(letters)} tasks x {episodes} episodes x {cfg.num_seeds} seed(s) of {T} steps, one "
            "program (compiled first: a minute or more on a 2-core CPU)")
    with runtime.phase(what):
        res = experiment.evaluate(exp, state, letters, episodes, keys, T)
    print(experiment.format_tables(exp, res))
    runtime.write_json(out, {"config": cfg.to_dict(), "seeds": list(exp.seeds), "results": res})
    print(f"wrote {out}")


if __name__ == "__main__":
    runtime.run_cli(main)
