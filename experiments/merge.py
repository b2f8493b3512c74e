"""A cell's seeds trained in separate calls, merged into one results file.

    python -m experiments.merge OUT PART [PART ...]

Each PART is a results folder that `experiments.reproduce` filled with its own `--seed` and `--seeds` (one
GPU call each, say: `--seed 2 --seeds 1 --out results/paper/seeds/2`). For every results file
(`<env>__<cell>.json`) in a PART, the cell's files in the PARTs and in OUT (a file already merged there counts
as one more part, and a part already merged there is left out) are checked and merged into
`OUT/<env>__<cell>.json` (one part alone is copied there, with its `parts` record, for later parts to join):

- each file is whole: its schema, its content digest, and its config digest against its own config
  (`reproduce.usable`);
- their configs are equal but for `seed` and `num_seeds`, and so are what they ran on besides the code and
  the card (env, algorithm, evaluation episodes, the curve's iterations, task levels);
- their seeds are disjoint and, together, seed, seed + 1, ... with no gap.

The merged file is the one a run of all the seeds in one program writes, but for floating point: per-seed
results in seed order, each curve point's per-seed values joined, wall times summed, and the config (and its
digest) of `--seed <first> --seeds <all>`, so `reproduce` trusts it for that grid. `parts` names each part's
seeds, code, card, date, wall times and content digest. The evaluated episodes (`runs/<cell>/episodes_*.npz`)
are merged where every part has them. Anything else is refused with one line, and OUT is left as it was.
"""

from __future__ import annotations

import json
import os

import numpy as np

from experiments import reproduce
from experiments.cells import Cell
from gralb_jax import runtime
from gralb_jax.configs import Config
from gralb_jax.errors import GralbError

# What every part must share, besides the config (compared without seed and num_seeds).
SAME = ("schema", "cell", "env", "algo", "preset", "oracle_task", "train_force_range", "dt", "env_steps_per_iteration",
        "eval_episodes", "iteration_episodes", "task_levels", "trained_as", "budget")
# What may differ from part to part: recorded per part, summed (wall_s) or joined at the top.
PER_PART = ("code", "card", "devices", "versions", "date", "wall_s")


def _load(path: str) -> dict:
    """A results file, checked whole against its own config; one line where it is not."""
    try:
        with open(path) as f:
            r = json.load(f)
        cfg = Config.from_dict(r["config"])
    except (OSError, ValueError, KeyError, TypeError, GralbError) as e:
        raise GralbError(f"{path}: not a readable results file ({e.__class__.__name__}: {e})") from None
    why = reproduce.usable(path, cfg)
    if why is not None:
        raise GralbError(f"{path}: {why}")
    return r


def _seedless(r: dict) -> Config:
    return Config.from_dict(r["config"]).replace(seed=0, num_seeds=1)


def _join(values: list, what: str):
    """Per-seed values of several parts joined: lists concatenated, dicts key by key, equal scalars kept."""
    first = values[0]
    if all(isinstance(v, list) for v in values):
        return [x for v in values for x in v]
    if all(isinstance(v, dict) for v in values):
        if any(set(v) != set(first) for v in values):
            raise GralbError(f"{what}: the parts' keys differ ({[sorted(v) for v in values]})")
        return {k: _join([v[k] for v in values], f"{what}.{k}") for k in first}
    if any(v != first for v in values):
        raise GralbError(f"{what}: the parts differ ({values})")
    return first


def _common(values: list):
    """The one value all parts share, else each distinct one (in part order)."""
    distinct = []
    for v in values:
        if v not in distinct:
            distinct.append(v)
    return distinct[0] if len(distinct) == 1 else distinct


def _parts_of(r: dict, path: str) -> list[dict]:
    """The part records a file stands for: its own `parts` where it was merged already, else itself."""
    if "parts" in r:
        return r["parts"]
    return [{"seeds": r["seeds"], "file": path, "content_digest": r.get("content_digest"),
             "config_digest": r["config_digest"], **{k: r.get(k) for k in PER_PART}}]


def merge_results(files: list[tuple[str, dict]]) -> dict:
    """The results file of every seed of `files` [(path, results)], each a part of one cell (module doc)."""
    if not files:
        raise GralbError("merge: no parts")
    files = sorted(files, key=lambda f: min(f[1]["seeds"]))
    first_path, first = files[0]
    base = _seedless(first)
    for path, r in files[1:]:
        for k in SAME:
            if r.get(k) != first.get(k):
                raise GralbError(f"{path}: its {k} is {r.get(k)!r}, {first_path}'s {first.get(k)!r}: not parts of "
                                 "one cell")
        if _seedless(r) != base:
            diff = [k for k, v in _seedless(r).to_dict().items() if base.to_dict().get(k) != v]
            raise GralbError(f"{path}: its config differs from {first_path}'s in {diff} (beyond seed and num_seeds): "
                             "not parts of one cell")
    seeds = [s for _, r in files for s in r["seeds"]]
    if len(set(seeds)) != len(seeds):
        twice = sorted({s for s in seeds if seeds.count(s) > 1})
        raise GralbError(f"{first['cell']} on {first['env']}: seed(s) {twice} are in more than one part "
                         f"({[p for p, r in files if set(r['seeds']) & set(twice)]}): keep one of each")
    lo, hi = min(seeds), max(seeds)
    missing = sorted(set(range(lo, hi + 1)) - set(seeds))
    if missing:
        raise GralbError(f"{first['cell']} on {first['env']}: seeds {lo}..{hi} lack {missing}: run those parts "
                         "first (the merged file stands for seed, seed + 1, ... with no gap)")
    if [len(r["curve"]) for _, r in files] != [len(first["curve"])] * len(files):
        raise GralbError(f"{first['cell']} on {first['env']}: the parts' curves have different lengths "
                         f"({[len(r['curve']) for _, r in files]})")
    cfg = Config.from_dict(first["config"]).replace(seed=lo, num_seeds=len(seeds))
    parts = [p for path, r in files for p in _parts_of(r, path)]
    out = {k: v for k, v in first.items() if k not in ("content_digest", "parts")}
    out.update({"config": cfg.to_dict(), "config_digest": reproduce.config_digest(cfg), "seeds": sorted(seeds),
                "per_seed": sorted((s for _, r in files for s in r["per_seed"]), key=lambda s: s["seed"]),
                "curve": [_join([r["curve"][i] for _, r in files], f"curve[{i}]") for i in range(len(first["curve"]))],
                "wall_s": {k: sum(r["wall_s"].get(k, 0.0) for _, r in files)
                           for k in sorted({k for _, r in files for k in r["wall_s"]})},
                **{k: _common([p.get(k) for p in parts]) for k in ("code", "card", "devices", "versions", "date")},
                "parts": sorted(parts, key=lambda p: min(p["seeds"]))})
    if isinstance(out["card"], list):
        out["card"] = " + ".join(out["card"])
    if isinstance(out["code"], list):  # parts from several commits: each named, dirty if any was
        out["code"] = {"commit": "+".join((c or {}).get("commit") or "unrecorded" for c in out["code"]),
                       "dirty": any((c or {}).get("dirty") for c in out["code"])}
    return out


def merge_episodes(paths: list[str], out_path: str) -> None:
    """The evaluated episodes of parts (`reproduce.save_episodes`, seed-first arrays), given in seed order,
    as one file."""
    parts = [np.load(p) for p in paths]
    if any(not np.array_equal(p["tasks"], parts[0]["tasks"]) for p in parts):
        raise GralbError(f"{paths}: the parts' episodes are of different tasks")
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in parts[0].files if k != "tasks"}
    os.makedirs(os.path.dirname(out_path), exist_ok=True)
    tmp = f"{out_path}.tmp{os.getpid()}.npz"
    np.savez_compressed(tmp, tasks=parts[0]["tasks"], **arrays)
    os.replace(tmp, out_path)


def _episodes_path(folder: str, r: dict) -> str:
    cell = Cell.parse(r["env"], r["cell"])
    return os.path.join(folder, "runs", cell.workdir, f"episodes_{r['cell']}.npz")


def merge(out: str, parts: list[str], log=print) -> list[str]:
    """Merge every cell found in `parts` (results folders) into `out` (module doc); returns the files written.
    Every cell is checked before any file is written."""
    for p in parts:
        if not os.path.isdir(p):
            raise GralbError(f"part {p!r} is not a folder")
    if len({os.path.realpath(p) for p in parts + [out]}) != len(parts) + 1:
        raise GralbError("a part is named twice, or is OUT itself")
    names = sorted({f for p in parts for f in os.listdir(p) if f.endswith(".json") and "__" in f})
    if not names:
        raise GralbError(f"no results files in {parts}")
    os.makedirs(out, exist_ok=True)
    with runtime.FolderLock(out, "merging seeds"):
        plans = []
        for name in names:
            folders = [p for p in parts if os.path.exists(os.path.join(p, name))]
            if os.path.exists(os.path.join(out, name)):
                folders.append(out)
            files = [(os.path.join(f, name), _load(os.path.join(f, name))) for f in folders]
            if folders[-1] == out:  # a part merged there already (the same content) is not merged again
                known = {p.get("content_digest") for p in _parts_of(files[-1][1], "")}
                fresh = [(f, pf) for f, pf in zip(folders[:-1], files[:-1], strict=True)
                         if pf[1].get("content_digest") not in known]
                if not fresh:
                    log(f"{name}: every part is in {out} already")
                    continue
                folders, files = [f for f, _ in fresh] + [out], [pf for _, pf in fresh] + [files[-1]]
            merged = merge_results(files)
            episodes = [_episodes_path(f, r) for f, (_, r) in sorted(zip(folders, files, strict=True),
                                                                      key=lambda x: min(x[1][1]["seeds"]))]
            plans.append((name, merged, episodes if all(os.path.exists(e) for e in episodes) else None))
        written = []
        for name, merged, episodes in plans:
            if episodes:
                merge_episodes(episodes, _episodes_path(out, merged))
            path = os.path.join(out, name)
            reproduce.write_results(path, merged)
            written.append(path)
            log(f"{name}: seeds {merged['seeds'][0]}..{merged['seeds'][-1]} from {len(merged['parts'])} parts"
                + (", with their episodes" if episodes else ""))
    return written


def main(argv=None):
    p = runtime.ArgumentParser(prog="python -m experiments.merge", description=runtime.summary(__doc__))
    p.add_argument("out", help="the results folder that gets the merged files")
    p.add_argument("parts", nargs="+", help="results folders, each from one reproduce call")
    args = p.parse_args(argv)
    out = runtime.check_output_dir(args.out, "OUT")
    merge(out, args.parts)


if __name__ == "__main__":
    runtime.run_cli(main)
