"""The model-based family's presets (GrBAL, ReBAL, MB, MB+DE): `small` (the CPU size), `paper` (the appendix's
Tables 3-5, Appendix C for the millirobot) and `tiny` (the tests' size), each a row per robot (the env's
`EnvFacts.robot`: the five half-cheetah envs read Table 3's row).

A row maps `section.field` to a value, or to {algo: value} where the table's columns differ (an algorithm
it leaves out keeps its config class's default). MB+DE trains as MB, so it reads MB's column. The env's own
facts (T, an offline env's dataset) and what every algorithm shares (the evaluation's episodes) are laid
over these by `configs.get_config`; a field no layer sets keeps its config class's default.

`trainer.batch_size` is the tables' "batch size", targets per gradient step; GrBAL and ReBAL take it as
windows of K targets (`windows_per_batch`).
"""

from __future__ import annotations

from gralb_jax.algorithms.base import merge, nested
from gralb_jax.algorithms.model_based.update_rules import LearnerConfig
from gralb_jax.errors import GralbError

# Every robot at `small`: `make train ENV=ant_crippled` finishes in a few minutes on 2 cores.
SMALL = {
    "trainer.num_iterations": 8, "trainer.num_envs": 16, "trainer.num_tasks": 8, "trainer.epochs": 20,
    "trainer.batch_size": 64,
    "learner.hidden_sizes": (64, 64), "learner.rnn_hidden": 64,
    "train_planner.num_samples": 128, "train_planner.horizon": 8,
    "planner.num_samples": 256, "planner.horizon": 10,
}
SMALL_ROWS = {
    "half_cheetah": {"learner.M": 16, "learner.K": 16, "learner.inner_lr": 0.01},
    "ant": {"learner.M": 16, "learner.K": 10, "learner.inner_lr": 1e-3},
    "arm": {"learner.M": 16, "learner.K": 16, "learner.inner_lr": 1e-3},
    # random shooting, as on the real robot
    "millirobot": {"learner.M": 16, "learner.K": 16, "learner.inner_lr": 0.01, "trainer.num_iterations": 4,
                   "trainer.epochs": 10, "train_planner.kind": "rs", "planner.kind": "rs",
                   "planner.num_samples": 500, "planner.horizon": 8},
}

# The reference code's model sizes at `paper`: MLP 3 x 512; LSTM 256. The paper gives no iteration count:
# num_iterations makes the data the "1.5-3 hours of real-world experience" of section 4.1 (HC: 10 x 64000
# steps x 0.01 s = 1.8 h; ant: 12 x 24000 x 0.02 s = 1.6 h for GrBAL).
PAPER = {"learner.hidden_sizes": (512, 512, 512), "learner.rnn_hidden": 256, "learner.rnn_cell": "lstm",
         "trainer.lr": 1e-3}
PAPER_ROWS = {
    "half_cheetah": {  # Table 3
        "trainer.num_iterations": 10, "trainer.epochs": 50, "trainer.batch_size": 500,
        "trainer.num_tasks": {"grbal": 32, "rebal": 32, "mb": 64}, "trainer.num_envs": 64,
        "learner.M": 32, "learner.K": 32, "learner.inner_lr": {"grbal": 0.01, "mb": 0.01},
        "train_planner.num_samples": 1000, "train_planner.horizon": 10,
        "planner.num_samples": 2500, "planner.horizon": 15,
    },
    "ant": {  # Table 4
        "trainer.num_iterations": 12, "trainer.epochs": {"grbal": 50, "rebal": 50, "mb": 70}, "trainer.batch_size": 500,
        "trainer.num_tasks": {"grbal": 32, "rebal": 32, "mb": 10}, "trainer.num_envs": {"grbal": 48, "rebal": 64, "mb": 20},
        "learner.M": 16, "learner.K": {"grbal": 10, "rebal": 32, "mb": 10}, "learner.inner_lr": {"grbal": 1e-3, "mb": 1e-3},
        "train_planner.num_samples": 1000, "train_planner.horizon": 15,
        "planner.num_samples": 1000, "planner.horizon": 15,
    },
    "arm": {  # Table 5
        "trainer.num_iterations": 12, "trainer.epochs": {"grbal": 50, "rebal": 50, "mb": 70},
        "trainer.batch_size": {"grbal": 1500, "rebal": 1500, "mb": 10000},
        "trainer.num_tasks": {"grbal": 32, "rebal": 32, "mb": 10}, "trainer.num_envs": {"grbal": 48, "rebal": 48, "mb": 20},
        "learner.M": 16, "learner.K": 32, "learner.inner_lr": {"grbal": 1e-3, "mb": 1e-3},
        "train_planner.num_samples": 1000, "train_planner.horizon": 15,
        "planner.num_samples": 1000, "planner.horizon": 15,
    },
    # Appendix C gives no table: Table 3's GrBAL column at the robot's 10 Hz, random shooting as on the robot.
    # The training planner is unused (an offline run collects nothing); its values are those runs were saved
    # with, so that they resume.
    "millirobot": {
        "trainer.num_iterations": 4, "trainer.epochs": 50, "trainer.batch_size": 500,
        "learner.M": 16, "learner.K": 16, "learner.inner_lr": {"grbal": 0.01, "mb": 0.01},
        "train_planner.kind": "rs", "train_planner.num_samples": 64, "train_planner.horizon": 5,
        "planner.kind": "rs", "planner.num_samples": 1000, "planner.horizon": 10,
    },
}

# Every robot at `tiny`: compiles and runs in seconds on a CPU.
TINY = {
    "trainer.num_envs": 2, "trainer.num_tasks": 2, "trainer.epochs": 1, "trainer.batch_size": 8,
    "learner.M": 4, "learner.K": 4, "learner.hidden_sizes": (16,), "learner.rnn_hidden": 8,
    "train_planner.num_samples": 8, "train_planner.horizon": 3, "planner.num_samples": 8, "planner.horizon": 3,
}
TINY_ROWS = {"millirobot": {"train_planner.kind": "rs", "planner.kind": "rs"}}

TABLES = {"small": (SMALL, SMALL_ROWS), "paper": (PAPER, PAPER_ROWS), "tiny": (TINY, TINY_ROWS)}
COLUMNS = {"grbal": "grbal", "rebal": "rebal", "mb": "mb", "mbde": "mb"}


def windows_per_batch(targets: int, K: int) -> int:
    """Windows per meta-gradient step whose K targets each hold at least `targets` targets in all.

    The paper's tables give one "batch size" for every algorithm (500 for half-cheetah and ant); for MB
    it counts transitions, each one a target. The presets read it as targets per step for GrBAL and
    ReBAL too: half-cheetah 500 / 32 -> 16 windows, ant 500 / 10 -> 50, `small` 64 / 16 -> 4 (rounded up
    to an even count, so that two devices can share it), and with `epoch_unit=target` an epoch counts
    windows per K, so the meta-model takes MB's gradient steps on MB's targets per step. The reference
    code's meta-batch default is 20 windows of 2 x 16 transitions, but its run script passes 10 windows
    and it stops meta-training early on a validation loss, so it settles no reading. A
    `trainer.batch_size=` override is taken as windows.
    """
    w = max(1, -(-targets // K))
    return w + (w % 2) if w > 1 else w


def _column(row: dict, algo: str) -> dict:
    """{section: {field: value}} of `algo`'s column of a row."""
    col = COLUMNS[algo]
    return nested({name: value[col] if isinstance(value, dict) else value for name, value in row.items()
                   if not isinstance(value, dict) or col in value})


def presets_of(algo: str):
    """The family's `presets(facts, preset)` for `algo`: [(source, {section: {field: value}})] in the order
    they are laid, the last one the windows GrBAL and ReBAL read the batch size as."""

    def of(facts, preset: str) -> list:
        common, rows = TABLES[preset]
        if preset != "tiny" and facts.robot not in rows:
            raise GralbError(f"the model-based presets have no {preset} row for the robot {facts.robot!r} (rows: "
                             f"{', '.join(rows)}): add one to {__name__}, or give the env the robot of its closest")
        here = f"{__name__}.{preset.upper()}"
        layers = [(here, _column(common, algo)),
                  (f"{here}_ROWS[{facts.robot}]", _column(rows.get(facts.robot, {}), algo))]
        if preset != "tiny" and algo in ("grbal", "rebal"):
            merged = merge(*(layer for _, layer in layers))
            K, targets = merged.get("learner", {}).get("K", LearnerConfig.K), merged["trainer"]["batch_size"]
            layers.append((f"{__name__}.windows_per_batch({targets} targets, K={K})",
                           {"trainer": {"batch_size": windows_per_batch(targets, K)}}))
        return layers

    return of


__all__ = ["COLUMNS", "PAPER", "PAPER_ROWS", "SMALL", "SMALL_ROWS", "TABLES", "TINY", "TINY_ROWS", "presets_of",
           "windows_per_batch"]
