"""Where a cell's compile time goes: each program it compiles, traced, lowered and (optionally) compiled apart.

    python -m benchmarks.compile_cost --env hc_disabled --algo grbal --preset paper --seeds 1,5 [--compile] [--out F]

Per seed count S and program (collection, meta-training, and the final evaluation of each results file the
cell writes: MB's run also writes MB+DE's): seconds to trace and lower, the StableHLO program's size (ops,
while loops, characters) and, with --compile, XLA's compile seconds on this backend and the optimised HLO's
instruction count. The state is given as shapes, so lowering at `paper` size needs no device memory: on the
CPU this measures the lowering and the program's size at the GPU's shapes, without running them. Autotuning
and the other GPU compiler options come from XLA_FLAGS as in any run.
"""

from __future__ import annotations

import datetime
import re
import time

import jax

from benchmarks.run import write_json
from gralb_jax import experiment, runtime, test_tasks
from gralb_jax.configs import get_config, parse_overrides
from gralb_jax.driver import training_programs
from gralb_jax.errors import GralbError

_OP = re.compile(r"\b(?:stablehlo|chlo|mhlo)\.[a-z_]+")


def program_size(text: str) -> dict:
    """{ops, while_loops, dots, dot_shapes, chars} of a StableHLO module's text: dots are the matrix products
    (a GPU compiler autotunes each distinct one), dot_shapes their distinct operand and result types."""
    ops = _OP.findall(text)
    dots = [ln.split(":", 1)[-1].strip() for ln in text.splitlines() if "stablehlo.dot_general" in ln]
    return {"ops": len(ops), "while_loops": sum(op.endswith(".while") for op in ops), "dots": len(dots),
            "dot_shapes": len(set(dots)), "chars": len(text)}


def optimised_size(text: str) -> dict:
    """{instructions, fusions} of an optimised HLO module's text (XLA's `as_text` of a compiled program)."""
    lines = [ln for ln in text.splitlines() if re.match(r"\s+(?:ROOT )?%?[\w.-]+ = ", ln)]
    return {"instructions": len(lines), "fusions": sum(" fusion(" in ln for ln in lines)}


def measure(name: str, lower, compile_too: bool, options: dict, log=print) -> dict:
    """One program: `lower()` -> jax Lowered, timed; then its compile on this backend where asked."""
    t0 = time.perf_counter()
    lowered = lower()
    row = {"program": name, "lower_s": time.perf_counter() - t0, **program_size(lowered.as_text())}
    if compile_too:
        t1 = time.perf_counter()
        compiled = lowered.compile(compiler_options=options)
        row["compile_s"] = time.perf_counter() - t1
        row.update(optimised_size(compiled.as_text() or ""))
    log(f"  {name}: lower {row['lower_s']:.1f} s, {row['ops']} ops ({row['while_loops']} while loops, {row['dots']} "
        f"matrix products of {row['dot_shapes']} shapes)"
        + (f", compile {row['compile_s']:.1f} s, {row['instructions']} optimised instructions" if compile_too else ""))
    return row


def cell_programs(cfg) -> list[tuple[str, callable]]:
    """(name, lower) of every program a cell of cfg compiles, in the driver's order, with the state as shapes."""
    exp = experiment.build(cfg, reuse=False)  # its programs traced afresh: their lowering is what is timed
    keys = experiment.init_keys(cfg)
    state = jax.eval_shape(exp.trainer.init, keys)
    out = [(name, lambda p=program, a=arg: p.lower(a)) for name, (program, arg) in training_programs(exp, state).items()]
    T = experiment.eval_episode_length(cfg)
    letters = test_tasks.resolve_tasks(exp.env, "", T)
    variants = {cfg.algo: exp}
    if cfg.algo == "mb":
        variants["mbde"] = experiment.for_test_time(exp, "mbde")
    for name, e in variants.items():
        fn = experiment.make_evaluator(e, letters, cfg.eval.episodes, T, detail=True)
        out.append((f"evaluation_{name}", lambda fn=fn: fn.precompile(keys, state).lowered))
    return out


def bench(env: str, algo: str, preset: str, seeds: list[int], compile_too: bool, overrides: dict, log=print) -> dict:
    rows = []
    for S in seeds:
        cfg = get_config(env, algo, preset, num_seeds=S, **{"execution.split_timing": True, **overrides})
        log(f"S={S}:")
        options = experiment.compiler_options(cfg)
        for name, lower in cell_programs(cfg):
            rows.append({"seeds": S, **measure(name, lower, compile_too, options, log)})
    return {"bench": "compile_cost", "env": env, "algo": algo, "preset": preset, "overrides": overrides,
            "backend": jax.default_backend(), "device": jax.devices()[0].device_kind, "jax": jax.__version__,
            "date": datetime.date.today().isoformat(), "code": runtime.code_version(), "rows": rows}


def table(result: dict) -> str:
    compiled = any("compile_s" in r for r in result["rows"])
    lines = [f"compile cost: {result['env']} {result['algo']} {result['preset']} on {result['device']}",
             "| seeds | program | lower s | StableHLO ops | while loops | matrix products (shapes) |"
             + (" compile s | optimised instructions |" if compiled else ""),
             "| --- | --- | --- | --- | --- | --- |" + (" --- | --- |" if compiled else "")]
    for r in result["rows"]:
        lines.append(f"| {r['seeds']} | {r['program']} | {r['lower_s']:.1f} | {r['ops']} | {r['while_loops']} | "
                     f"{r['dots']} ({r['dot_shapes']}) |"
                     + (f" {r['compile_s']:.1f} | {r['instructions']} |" if compiled else ""))
    return "\n".join(lines)


def main(argv=None):
    p = runtime.ArgumentParser(prog="python -m benchmarks.compile_cost", description=runtime.summary(__doc__))
    p.add_argument("--env", default="hc_disabled")
    p.add_argument("--algo", default="grbal")
    p.add_argument("--preset", default="paper")
    p.add_argument("--seeds", default="1,5", help="comma-separated seed counts")
    p.add_argument("--compile", action="store_true", help="also compile each program on this backend")
    p.add_argument("--out", default=None)
    p.add_argument("overrides", nargs="*", help="config overrides, field=value")
    args = p.parse_args(argv)
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        seeds = []
    if not seeds or min(seeds) < 1:
        raise GralbError(f"--seeds {args.seeds!r}: give comma-separated seed counts >= 1")
    runtime.setup()
    result = bench(args.env, args.algo, args.preset, seeds, args.compile, parse_overrides(args.overrides))
    if args.out:
        write_json(args.out, result)
    print(table(result))


if __name__ == "__main__":
    runtime.run_cli(main)
