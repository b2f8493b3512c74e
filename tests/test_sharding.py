"""Data parallelism: 1 and 4 (forced host) CPU devices give the same training, a 4-device checkpoint
restores on one device, and the weak-scaling bench shards the data and all-reduces the gradient."""

import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Algorithm 1 (train(), which compiles each program once ahead of time, so a sharding that changed
# between iterations would fail the call) on hc_disabled; num_envs divisible by 4.
OVERRIDES = {"trainer.num_envs": 4, "trainer.batch_size": 8, "trainer.num_iterations": 3}

SCRIPT = r"""
import json, sys, jax
from gralb_jax import runtime
from gralb_jax.configs import get_config
from gralb_jax.driver import train
sys.path.insert(0, sys.argv[3])
from test_sharding import _summary
runtime.setup()
assert len(jax.devices()) == 4
state, history, _ = train(get_config("hc_disabled", "grbal", "tiny", **json.loads(sys.argv[2])), sys.argv[1], progress=False)
print("RESULT " + json.dumps(dict(_summary(state, history), num_shards=len(state.data.obs.sharding.device_set))))
"""


def _summary(state, history):
    """What the 1- and 4-device runs must agree on: per-iteration return and loss, parameter and data sums."""
    import jax
    import numpy as np

    return dict(returns=[h["return"] for h in history], losses=[h["train_loss_post"] for h in history],
                params=[float(np.asarray(x).sum()) for x in jax.tree.leaves(state.params)],
                obs_sum=float(np.asarray(state.data.obs).sum()))


def _xla_flags(**extra):
    """This process's XLA flags (the test-time optimisation level) without a forced device count."""
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if "device_count" not in f]
    return " ".join(flags + [f"--{k}={v}" for k, v in extra.items()])


def test_four_devices_agree_with_one_and_their_checkpoint_restores_on_one(tmp_path):
    """Train on 4 CPU devices (GRALB_JAX_CPU_DEVICES=4) in a child process and on this process's one
    device: the same returns, losses, parameters and data come back (the data on 4 shards there).
    The 4-device checkpoint then loads here, placed on this device, and evaluates."""
    import jax
    import numpy as np

    from gralb_jax import experiment
    from gralb_jax.configs import get_config
    from gralb_jax.driver import train

    wd = str(tmp_path / "four")
    env = dict(os.environ, PYTHONPATH=ROOT, GRALB_JAX_CPU_DEVICES="4", JAX_PLATFORMS="cpu", XLA_FLAGS=_xla_flags())
    args = [sys.executable, "-c", SCRIPT, wd, json.dumps(OVERRIDES), os.path.dirname(os.path.abspath(__file__))]
    r = subprocess.run(args, capture_output=True, text=True, cwd=ROOT, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    four = json.loads([ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")][0][len("RESULT "):])
    assert four["num_shards"] == 4

    assert len(jax.devices()) == 1
    state, history, _ = train(get_config("hc_disabled", "grbal", "tiny", **OVERRIDES), str(tmp_path / "one"), progress=False)
    for k, v in _summary(state, history).items():
        np.testing.assert_allclose(v, four[k], rtol=1e-4, atol=1e-4, err_msg=k)

    exp, restored = experiment.load(wd)
    leaves = jax.tree.leaves(restored.params)
    assert all(len(x.sharding.device_set) == 1 for x in leaves)
    np.testing.assert_allclose([float(np.asarray(x).sum()) for x in leaves], four["params"], rtol=1e-6)
    res, = experiment.evaluate(exp, restored, ["a"], 1, experiment.init_keys(exp.cfg))
    assert np.isfinite(res["a"]["return_mean"])


def test_weak_scaling_bench_shards_and_all_reduces(tmp_path):
    """benchmarks.scaling on 1 and 4 forced devices: the data lands on 4 shards, the meta-training
    program holds the gradient all-reduce (the 1-device one none), and the compiled programs take
    the state of a further iteration."""
    out = tmp_path / "scaling.json"
    env = dict(os.environ, PYTHONPATH=ROOT, XLA_FLAGS=_xla_flags(xla_force_host_platform_device_count=4), JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-m", "benchmarks.scaling", "--envs", "hc_disabled", "--preset", "tiny",
                        "--devices", "1,4", "--out", str(out)], capture_output=True, text=True, cwd=ROOT, env=env,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = json.loads(out.read_text())["rows"]
    assert [row["devices"] for row in rows] == [1, 4]
    one, four = rows
    assert four["num_envs"] == 4 * one["num_envs"] and four["batch_size"] == 4 * one["batch_size"]
    assert one["data_shards"] == 1 and four["data_shards"] == 4
    assert one["collectives_meta_train"] == {} and four["collectives_meta_train"].get("all-reduce", 0) >= 1
    for key in ("iteration_s", "iteration2_s", "efficiency_iteration", "speedup_collect"):
        assert key in four and four[key] > 0, key
