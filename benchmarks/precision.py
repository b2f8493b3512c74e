"""What lower matmul precision does to a trained model: prediction error and returns.

    python -m benchmarks.precision --checkpoint DIR [--variants ...] [--windows 2048] [--tasks b,c]
                                   [--episodes 1] [--out FILE]

Variants (name = matmul precision / model compute dtype):
  highest    float32 matmuls at full precision (the reference)
  tf32       jax_default_matmul_precision=tensorfloat32 (GPU: TF32 tensor cores; the CPU ignores it)
  default    JAX's default (GPU: TF32 for float32 matmuls)
  bf16pass   jax_default_matmul_precision=bfloat16 (GPU: one bf16 pass; the CPU ignores it)
  bf16       model_dtype=bfloat16: inputs, weights and activations rounded to bf16 (any device)
  fp16       model_dtype=float16: the same in fp16 (10-bit mantissa, as TF32's inputs; any device)
For each: the K-step error before and after adaptation (the meta-objective, normalised MSE) on
the same windows of the checkpoint's own dataset; the largest and mean deviation of predicted
normalised deltas from `highest` on those inputs; and, with --tasks, returns of Algorithm 2 on
the test tasks with the same seed (the planner runs at the variant's precision too). The
planner's speed at these precisions is `python -m benchmarks.run` (planner rows per dtype).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.run import write_json
from gralb_jax import dataset as ds_lib
from gralb_jax import experiment, runtime
from gralb_jax.test_tasks import resolve_tasks

VARIANTS = {"highest": ("highest", "float32"), "tf32": ("tensorfloat32", "float32"),
            "default": ("default", "float32"), "bf16pass": ("bfloat16", "float32"), "bf16": ("default", "bfloat16"),
            "fp16": ("default", "float16")}


def study(checkpoint: str, variants, windows: int, tasks: str, episodes: int, seed: int = 0, out_path=None) -> dict:
    """Rows per variant (see the module docstring); written to out_path after each one, if given."""

    exp, seeds_state = experiment.load(checkpoint)
    cfg, env = exp.cfg, exp.env
    if cfg.algo == "rebal":
        raise SystemExit("the precision study is for MLP checkpoints (grbal, mb)")
    state = jax.tree.map(lambda x: x[0], seeds_state)  # the run's first seed
    n = int(state.data.num_transitions())
    if n == 0:
        raise SystemExit(f"{checkpoint}: the checkpoint holds no data to measure prediction error on")
    algo = cfg.algo
    base = exp.learner
    win = ds_lib.sample_windows(state.data, jax.random.PRNGKey(seed), windows, base.train_window)
    T = experiment.eval_episode_length(cfg)
    letters = resolve_tasks(env, tasks, T) if tasks else []
    out = {"checkpoint": checkpoint, "env": cfg.env, "algo": algo, "windows": windows, "window": base.train_window,
           "device": jax.devices()[0].device_kind, "date": datetime.date.today().isoformat(), "rows": []}
    ref_pred = None
    for name in variants:
        precision, dtype = VARIANTS[name]
        vexp = experiment.for_test_time(exp, overrides={"learner.model_dtype": dtype})
        learner = vexp.learner
        with jax.default_matmul_precision(None if precision == "default" else precision):
            def losses(params, norm, w):
                _, aux = jax.vmap(learner.train_loss, in_axes=(None, None, 0))(params, norm, w)
                return jax.tree.map(jnp.mean, aux)

            def preds(params, norm, w):
                th = learner.unadapted(params).theta
                return jax.vmap(lambda o, a: learner.predict(th, norm, (), o, a)[0])(w.obs, w.act)

            aux = jax.device_get(jax.jit(losses)(state.params, state.norm, win))
            pred = np.asarray(jax.jit(preds)(state.params, state.norm, win))
            row = {"variant": name, "matmul_precision": precision, "model_dtype": dtype,
                   "loss_pre": float(aux["loss_pre"]), "loss_post": float(aux["loss_post"])}
            if ref_pred is None and name == "highest":
                ref_pred = pred
            if ref_pred is not None:
                # deviation in observation units, scaled by the data's per-dimension delta std
                dev = np.abs(pred - ref_pred) / np.asarray(state.norm.delta_std)
                row.update(pred_dev_max=float(dev.max()), pred_dev_mean=float(dev.mean()))
            if letters:
                res, = experiment.evaluate(vexp, jax.tree.map(lambda x: x[:1], seeds_state), letters, episodes,
                                           jax.random.PRNGKey(seed + 1)[None], T)
                row["returns"] = {k: v["return_mean"] for k, v in res.items() if not k.startswith("_")}
                row["err_post"] = {k: v["err_post"] for k, v in res.items() if not k.startswith("_")}
        out["rows"].append(row)
        print(json.dumps(row), flush=True)
        if out_path:
            write_json(out_path, out)  # partial results survive a timeout
    return out


def table(result) -> str:
    lines = [f"precision study: {result['env']} {result['algo']} on {result['device']}, "
             f"{result['windows']} windows of {result['window']}",
             "| variant | K-step loss pre / post | pred. deviation from highest (max / mean, in delta stds) | returns |",
             "| --- | --- | --- | --- |"]
    for r in result["rows"]:
        dev = f"{r['pred_dev_max']:.2e} / {r['pred_dev_mean']:.2e}" if "pred_dev_max" in r else "-"
        ret = ", ".join(f"{k} {v:.1f}" for k, v in r.get("returns", {}).items()) or "-"
        lines.append(f"| {r['variant']} | {r['loss_pre']:.5f} / {r['loss_post']:.5f} | {dev} | {ret} |")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m benchmarks.precision", description=runtime.summary(__doc__))
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--variants", default="highest,tf32,default,bf16pass,bf16,fp16")
    p.add_argument("--windows", type=int, default=2048)
    p.add_argument("--tasks", default="", help="test task letters to run Algorithm 2 on (default: none)")
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    runtime.setup()
    variants = [v for v in args.variants.split(",") if v]
    bad = [v for v in variants if v not in VARIANTS]
    if bad:
        raise SystemExit(f"unknown variants {bad}; choose from {list(VARIANTS)}")
    if "highest" in variants:
        variants = ["highest"] + [v for v in variants if v != "highest"]  # the reference first
    out = args.out or os.path.join(os.path.dirname(__file__), "results",
                                   f"precision_{jax.devices()[0].device_kind.replace(' ', '_')}.json")
    result = study(args.checkpoint, variants, args.windows, args.tasks, args.episodes, out_path=out)
    print(table(result))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
