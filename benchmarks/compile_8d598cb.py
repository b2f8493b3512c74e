"""Lower and compile the first week's code (commit 8d598cb) at `paper` size: hc_disabled's collection and
meta-training programs of one seed, with XLA's default options, on this machine's backend (the first week's
30.5 s GPU compile, measured again beside today's code: `benchmarks.compile_cost`).

    git worktree add /tmp/old 8d598cb && cp benchmarks/compile_8d598cb.py /tmp/old/ && cd /tmp/old
    PYTHONPATH=. python compile_8d598cb.py grbal        # or mb; LOWER_ONLY=1: sizes only, no compile

It imports that commit's gralb_jax (its API, not today's), so it runs from that tree, not this one. Writes
compile_8d598cb_<algo>.json into $OUT (default: the current folder).
"""

import json
import os
import re
import sys
import time

import jax

_OP = re.compile(r"\b(?:stablehlo|chlo|mhlo)\.[a-z_]+")


def main(algo: str) -> None:
    from gralb_jax.configs import get_config  # noqa: PLC0415 - 8d598cb's, from its tree
    from gralb_jax.train import build  # noqa: PLC0415

    jax.config.update("jax_compilation_cache_dir", "/tmp/jax_cache_8d598cb")
    _, _, trainer = build(get_config("hc_disabled", algo, "paper"))
    state = jax.eval_shape(trainer.init, jax.random.PRNGKey(0))
    after = jax.eval_shape(trainer.collect, state)[0]
    rows = []
    for name, fn, arg in (("collect", trainer.collect, state), ("meta_train", trainer.meta_train, after)):
        t0 = time.perf_counter()
        low = jax.jit(fn).lower(arg)
        t1 = time.perf_counter()
        if not os.environ.get("LOWER_ONLY"):
            low.compile()
        t2 = time.perf_counter()
        text = low.as_text()
        ops = _OP.findall(text)
        dots = [ln.split(":", 1)[-1].strip() for ln in text.splitlines() if "stablehlo.dot_general" in ln]
        rows.append({"program": name, "lower_s": t1 - t0, "compile_s": t2 - t1, "ops": len(ops), "dots": len(dots),
                     "dot_shapes": len(set(dots))})
        print("8d598cb", algo, rows[-1], flush=True)
    with open(os.path.join(os.environ.get("OUT", "."), f"compile_8d598cb_{algo}.json"), "w") as f:
        json.dump({"commit": "8d598cb", "algo": algo, "device": jax.devices()[0].device_kind,
                   "xla_flags": os.environ.get("XLA_FLAGS", ""), "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "grbal")
