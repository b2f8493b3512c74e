"""The cells of the experiment grid: one `Cell` type that `reproduce` runs and `figures` draws.

A cell is one (env, algorithm, variant) with all its seeds and one results file `<env>__<name>.json`:

  random             uniform random actions on the test tasks: the 0 anchor of Fig. 4's normalisation
  grbal, rebal, mb   Algorithm 1 with the preset, evaluated on every test task after every iteration
                     (Fig. 3) and at the end (Figs. 4, 8, 9)
  grbal_paper        GrBAL with the paper's step sizes: psi itself, free in sign, one per parameter (Eq. 3,
                     Algorithm 1 line 14), where `grbal` has one bounded psi_max * sigmoid per tensor
  mbde               MB+DE: the mb cell's models with the test-time gradient step, written by the mb cell
  mb_oracle_<task>   MB trained on that test task alone (its switching schedule included) with three times
                     MB's data per iteration (num_envs x 3): the 1 anchor of Fig. 4 for that task
  fig7_<range>       arm_force only: GrBAL with training forces g ~ U(range), the same amount of data
  trpo               TRPO with the model-based runs' data (budget=low_data: MB's env steps; Fig. 4's row)
  trpo_converged     TRPO with the converged budget (two days of experience at paper size; Fig. 3's dotted line)
  maml               MAML-RL with the converged budget (Fig. 3's dotted line)
  ppo                brax's PPO with the converged budget (Fig. 3's dotted line)
"""

from __future__ import annotations

import dataclasses

from gralb_jax import envs
from gralb_jax.configs import Config, get_config
from gralb_jax.errors import GralbError

GRID_ENVS = ("hc_disabled", "ant_crippled", "arm_force", "hc_pier", "hc_slope")
# The order the figures and tables list the envs in.
ENV_ORDER = ("hc_disabled", "hc_slope", "hc_pier", "ant_crippled", "arm_force")
# The kinds of cell `--algos` chooses, in the order they run: the anchors and baselines first.
KINDS = ("random", "mb", "mbde", "grbal", "grbal_paper", "rebal", "oracle", "fig7", "trpo", "trpo_converged", "maml", "ppo")
# Fig. 7's training force ranges of g (the object's weight is m g): none, narrow, the training range, wide.
FIG7_RANGES = {"none": (0.0, 0.0), "narrow": (0.5, 1.0), "train": (0.1, 2.0), "wide": (0.0, 6.0)}
ORACLE_DATA = 3  # the oracle's data per iteration, in multiples of MB's
# kind: (algorithm trained, model-free budget or "", label, colour)
_KIND = {
    "random": ("mb", "", "random", "0.6"),
    "mb": ("mb", "", "MB", "tab:blue"),
    "mbde": ("mbde", "", "MB+DE", "tab:green"),
    "grbal": ("grbal", "", "GrBAL", "tab:red"),
    "grbal_paper": ("grbal", "", "GrBAL (paper's psi)", "tab:pink"),
    "rebal": ("rebal", "", "ReBAL", "tab:orange"),
    "oracle": ("mb", "", "MB oracle", "k"),
    "fig7": ("grbal", "", "GrBAL", "tab:red"),
    "trpo": ("trpo", "low_data", "TRPO", "tab:purple"),
    "trpo_converged": ("trpo", "converged", "TRPO (converged)", "tab:purple"),
    "maml": ("maml", "converged", "MAML-RL (converged)", "tab:brown"),
    "ppo": ("ppo", "converged", "brax PPO (converged)", "tab:gray"),
}
# Settings a kind lays over its algorithm's preset.
OVERRIDES = {"grbal_paper": {"learner.psi_param": "free", "learner.psi_shape": "parameter"}}
LABELS = {kind: v[2] for kind, v in _KIND.items()}
COLORS = {kind: v[3] for kind, v in _KIND.items()}


@dataclasses.dataclass(frozen=True)
class Cell:
    """One cell of the grid: `kind` (of `KINDS`) on `env`, with `variant` the oracle's test task letter or
    Fig. 7's force range (else "")."""

    env: str
    kind: str
    variant: str = ""

    def __post_init__(self):
        if self.kind not in _KIND:
            raise GralbError(f"unknown cell kind {self.kind!r}; choose from {list(KINDS)}")
        if (self.kind in ("oracle", "fig7")) != bool(self.variant):
            raise GralbError(f"cell kind {self.kind!r} {'needs' if self.kind in ('oracle', 'fig7') else 'takes no'} "
                             f"variant, got {self.variant!r}")
        if self.kind == "fig7" and self.variant not in FIG7_RANGES:
            raise GralbError(f"unknown Fig. 7 range {self.variant!r}; choose from {list(FIG7_RANGES)}")

    @property
    def name(self) -> str:
        """The cell's name in file names and tables: grbal, mb_oracle_a, fig7_wide, ..."""
        if self.kind == "oracle":
            return f"mb_oracle_{self.variant}"
        return f"fig7_{self.variant}" if self.kind == "fig7" else self.kind

    @property
    def algo(self) -> str:
        return _KIND[self.kind][0]

    @property
    def budget(self) -> str:
        return _KIND[self.kind][1]

    @property
    def id(self) -> str:
        """`<env>__<name>`: the results file's stem and the run's folder name."""
        return f"{self.env}__{self.name}"

    @property
    def file(self) -> str:
        return f"{self.id}.json"

    @property
    def outputs(self) -> tuple["Cell", ...]:
        """The cells whose results the cell's run writes: MB's and MB+DE's together (the same models)."""
        if self.kind in ("mb", "mbde"):
            return (Cell(self.env, "mb"), Cell(self.env, "mbde"))
        return (self,)

    @property
    def workdir(self) -> str:
        """The run's folder under the results folder's runs/ (the first output's: mbde runs as mb)."""
        return self.outputs[0].id

    @classmethod
    def parse(cls, env: str, name: str) -> "Cell":
        """The cell of a results file's `cell` name on `env`."""
        if name.startswith("mb_oracle_"):
            return cls(env, "oracle", name[len("mb_oracle_"):])
        if name.startswith("fig7_"):
            return cls(env, "fig7", name[len("fig7_"):])
        return cls(env, name)

    def config(self, preset: str, seeds: int, seed: int, eval_episodes: int | None = None) -> Config:
        """The Config the cell trains under (random and mbde train as mb)."""
        over: dict = dict(num_seeds=seeds, seed=seed)
        if eval_episodes:
            over["eval.episodes"] = eval_episodes
        if self.budget:
            return get_config(self.env, self.algo, preset, budget=self.budget, **over)
        cfg = get_config(self.env, "mb" if self.kind == "mbde" else self.algo, preset, **{"execution.split_timing": True},
                         **OVERRIDES.get(self.kind, {}), **over)
        if self.kind == "oracle":
            return cfg.replace(**{"data.train_task": self.variant, "trainer.num_envs": ORACLE_DATA * cfg.trainer.num_envs})
        if self.kind == "fig7":
            return cfg.replace(**{"data.train_force_range": FIG7_RANGES[self.variant]})
        return cfg


def content_digest(result: dict) -> str:
    """SHA-256 of a results file's content (its canonical JSON without this digest): what `reproduce` writes and
    `figures.load` checks, so that an edited number is not trusted."""
    import hashlib  # noqa: PLC0415
    import json  # noqa: PLC0415

    body = {k: v for k, v in result.items() if k != "content_digest"}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


def cells_of(env_name: str, kinds=KINDS) -> list[Cell]:
    """The cells of an env of the given kinds, in the order they run (mbde only without mb, which writes it)."""
    env = envs.make(env_name)
    out = []
    for kind in KINDS:
        if kind not in kinds:
            continue
        if kind == "oracle":
            out += [Cell(env_name, kind, letter) for letter in sorted(env.test_tasks(100))]
        elif kind == "fig7":
            out += [Cell(env_name, kind, r) for r in FIG7_RANGES] if env_name == "arm_force" else []
        elif kind != "mbde" or "mb" not in kinds:
            out.append(Cell(env_name, kind))
    return out


__all__ = ["COLORS", "OVERRIDES", "Cell", "content_digest", "ENV_ORDER", "LABELS", "FIG7_RANGES", "GRID_ENVS", "KINDS", "ORACLE_DATA", "cells_of"]
