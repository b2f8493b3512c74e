"""Seeds as a batch axis, always: seed i of an S-seed program computes what a one-seed run of seed i
computes, for a collection, a training step and an evaluation; the second iteration compiles nothing; one
seed is the single-seed trainer's computation with the axis added; checkpoints hold every seed and resume,
and a checkpoint written without the seed axis restores with it."""

import json
import os

import jax
import numpy as np
import pytest

from gralb_jax import checkpoint as ckpt
from gralb_jax import experiment
from gralb_jax.algorithms.base import SeedBatch
from gralb_jax.algorithms.model_based.meta_train import MetaTrainer
from gralb_jax.configs import get_config
from gralb_jax.driver import signature, train, training_programs
from gralb_jax.errors import GralbError

SEEDS = 2


def _cfg(**kw):
    return get_config("hc_disabled", "grbal", "tiny", **kw)


def _close(a, b, rtol=2e-4, atol=2e-5, what=""):
    jax.tree.map(lambda x, y: np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol,
                                                         err_msg=what), a, b)


@pytest.fixture(scope="module")
def runs():
    """Two iterations (random actions, then planning) of a 3-seed program and of each seed alone."""
    batch = experiment.build(_cfg(num_seeds=SEEDS))
    assert isinstance(batch.trainer, SeedBatch) and batch.seeds == (0, 1)
    state = batch.trainer.init(experiment.init_keys(batch.cfg))
    collected, _ = _collect(batch)(state)
    it = training_programs(batch, state)["iteration"][0]  # the driver's program, compiled once
    history, signatures = [], [signature(state)]
    for _ in range(2):
        state, m = it(state)
        history.append(jax.device_get(m))
        signatures.append(signature(state))
    singles = []
    for s in batch.seeds:
        one = experiment.build(_cfg(seed=s))  # seed 1 shares seed 0's trainer and programs
        st = one.trainer.init(experiment.init_keys(one.cfg))
        col, _ = _collect(one)(st)
        ms = []
        for _ in range(2):
            st, m = training_programs(one, st)["iteration"][0](st)
            ms.append(jax.device_get(m))
        singles.append((one, col, st, ms))
    return batch, collected, state, history, singles, signatures


def _collect(exp):
    """One jitted collection per trainer (a build of the same config shares it)."""
    return exp.trainer.shared("test_seeds.collect", lambda: jax.jit(exp.trainer.collect))


def test_seed_i_of_a_batch_equals_the_single_seed_run(runs):
    batch, collected, state, history, singles, _ = runs
    for i, (_, col, st, ms) in enumerate(singles):
        pick = lambda tree, i=i: jax.tree.map(lambda x: x[i], tree)
        # A collection (iteration 0, random actions): the same paths, statistics and key.
        _close(pick(collected.data), pick(col.data, 0), what=f"collected data, seed {i}")
        _close(pick(collected.norm), pick(col.norm, 0), what=f"normaliser, seed {i}")
        # Two iterations, the second one planning with the model trained in the first.
        _close(pick(state.params), pick(st.params, 0), rtol=1e-3, atol=1e-4, what=f"params, seed {i}")
        _close(pick(state.opt_state), pick(st.opt_state, 0), rtol=1e-3, atol=1e-4, what=f"optimiser state, seed {i}")
        for it in range(2):
            for k in ("return", "train_loss_pre", "train_loss_post", "train_steps", "data_size"):
                np.testing.assert_allclose(history[it][k][i], ms[it][k][0], rtol=2e-3, atol=1e-4,
                                           err_msg=f"{k} {it} {i}")
    # The seeds really differ: their own tasks and data.
    obs = np.asarray(collected.data.obs)
    assert not np.allclose(obs[0], obs[1])


def test_second_iteration_compiles_nothing(runs):
    """Each iteration returns a state of the types it took, so its one compiled program runs every iteration."""
    *_, signatures = runs
    assert signatures[0] == signatures[1] == signatures[2]


def test_evaluation_of_every_seed_in_one_program(runs):
    batch, _, state, _, singles, _ = runs
    keys = experiment.init_keys(batch.cfg, offset=1)
    res = experiment.evaluate(batch, state, ["a", "c"], 2, keys, 24, detail=True)
    assert len(res) == SEEDS
    for i, (one, _, st, _) in enumerate(singles):
        alone, = experiment.evaluate(one, st, ["a", "c"], 2, experiment.init_keys(one.cfg, offset=1), 24, detail=True)
        for letter in ("a", "c"):
            np.testing.assert_allclose(res[i][letter]["returns"], alone[letter]["returns"], rtol=2e-3, atol=2e-3)
            np.testing.assert_allclose(res[i][letter]["err_post"], alone[letter]["err_post"], rtol=2e-3, atol=1e-5)
            assert len(res[i][letter]["err_pre_t"]) == 24 and sum(res[i][letter]["hist_post"]) > 0
    # Without detail, the same evaluation from the same program: nothing traced again, the host keeps less.
    traced, listening = [], [True]
    jax.monitoring.register_event_duration_secs_listener(
        lambda event, s, **kw: traced.append(kw.get("fun_name")) if listening[0] and event.endswith("trace_duration") else None)
    plain = experiment.evaluate(batch, state, ["a", "c"], 2, keys, 24)
    listening[0] = False
    assert "program" not in traced, traced
    for i in range(SEEDS):
        for letter in ("a", "c"):
            assert plain[i][letter]["return_mean"] == res[i][letter]["return_mean"]
            assert "err_pre_t" not in plain[i][letter] and "_episodes" not in plain[i]


def test_one_seed_is_the_single_seed_trainer_with_the_axis_added():
    exp = experiment.build(_cfg())
    assert isinstance(exp.trainer, SeedBatch) and isinstance(exp.trainer.trainer, MetaTrainer)
    keys = experiment.init_keys(exp.cfg)
    assert keys.shape == (1, 2)
    state = exp.trainer.init(keys)
    assert state.data.obs.shape[:2] == (1, exp.cfg.trainer.num_iterations * exp.cfg.trainer.num_envs) and state.iteration.shape == (1,)
    plain = exp.trainer.trainer.init(keys[0])
    _close(jax.tree.map(lambda x: x[0], state), plain, rtol=0, atol=0, what="init")
    batched, m = _collect(exp)(state)
    single, m1 = jax.jit(exp.trainer.trainer.collect)(plain)
    _close(jax.tree.map(lambda x: x[0], batched.data), single.data, what="collection")
    assert {k: np.shape(v) for k, v in m.items()} == {k: (1, *np.shape(v)) for k, v in m1.items()}


def test_a_checkpoint_without_the_seed_axis_restores_with_it(tmp_path, monkeypatch):
    """A single-seed checkpoint written before every state carried the seed axis and before the nested
    config (no state layout in its metadata, the state without the axis, the flat config that code wrote)
    loads, migrated; one that claims several seeds is refused."""
    exp = experiment.build(_cfg())
    plain = exp.trainer.trainer.init(experiment.init_keys(exp.cfg)[0])
    wd = str(tmp_path / "old")
    monkeypatch.setattr(ckpt, "STATE_LAYOUT", None)  # save as the old layout did
    mngr = ckpt.manager(wd)
    flat = json.load(open(os.path.join(os.path.dirname(__file__), "data", "flat_configs.json")))
    ckpt.save(mngr, 1, plain, flat["hc_disabled/grbal/tiny/converged"], {})
    mngr.close()
    monkeypatch.undo()
    loaded_exp, loaded = experiment.load(wd)
    assert loaded_exp.cfg == exp.cfg and loaded.data.obs.shape[0] == 1 and loaded.iteration.shape == (1,)
    _close(jax.tree.map(lambda x: x[0], loaded), plain, rtol=0, atol=0, what="migrated state")
    res, = experiment.evaluate(exp, loaded, ["a"], 1, experiment.init_keys(exp.cfg, offset=1), 24)
    assert np.isfinite(res["a"]["return_mean"])
    # Resuming it writes the new layout.
    _, rest, _ = train(exp.cfg, wd, resume=True, progress=False)
    assert [h["iteration"] for h in rest] == [1] and ckpt.read_meta(wd)[1]["state_layout"] == ckpt.STATE_LAYOUT
    with pytest.raises(GralbError, match="without a seed axis"):
        ckpt.restore(str(tmp_path / "old"), jax.eval_shape(experiment.build(_cfg(num_seeds=2)).trainer.init,
                                                           experiment.init_keys(_cfg(num_seeds=2))), 1)


def test_checkpoint_holds_every_seed_and_resumes(tmp_path):
    cfg = _cfg(num_seeds=2)
    straight, hist, _ = train(cfg, str(tmp_path / "straight"), progress=False)
    assert hist[-1]["seeds"] == [0, 1] and len(hist[-1]["return"]) == 2
    wd = str(tmp_path / "stopped")
    train(cfg, wd, progress=False, stop_after=1)
    resumed, rest, _ = train(cfg, wd, resume=True, progress=False)
    assert [h["iteration"] for h in rest] == [1]
    _close(resumed.params, straight.params, rtol=1e-4, atol=1e-5, what="resumed params")
    exp, loaded = experiment.load(wd)
    assert exp.seeds == (0, 1) and loaded.data.obs.shape[0] == 2
    _close(loaded.params, resumed.params, rtol=0, atol=0)
    # More iterations: each seed's dataset grows along the path axis, after the seed axis.
    grown, more, _ = train(cfg.replace(**{"trainer.num_iterations": 3}), wd, resume=True, progress=False)
    assert grown.data.obs.shape[:2] == (2, 3 * cfg.trainer.num_envs) and [h["iteration"] for h in more] == [2]
