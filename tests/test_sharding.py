"""Data parallelism: 1 and 4 (forced host) devices give the same collection and training step,
and nothing recompiles across iterations."""

import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

SCRIPT = r"""
import json, sys, jax, numpy as np
from gralb_jax import envs, runtime
from gralb_jax.configs import get_config
from gralb_jax.meta_train import Trainer
from gralb_jax.update_rules import make_learner
runtime.quiet()
ndev = int(sys.argv[1])
assert len(jax.devices()) >= ndev
cfg = get_config("hc_disabled", "grbal", "tiny", num_envs=4, batch_size=8, num_iterations=3)
env = envs.make("hc_disabled")
from gralb_jax.sharding import data_mesh
trainer = Trainer(cfg, env, make_learner(cfg, env.observation_size, env.action_size), mesh=data_mesh(jax.devices()[:ndev]))
traces = []
def it(s):
    traces.append(1)
    return trainer.iteration(s)
f = jax.jit(it)
state = trainer.init(jax.random.PRNGKey(0))
out = {}
for i in range(3):
    state, m = f(state)
    out[f"return_{i}"] = float(m["return"]); out[f"loss_{i}"] = float(m["train_loss_post"])
leaf = jax.tree.leaves(state.params["theta"])[0]
out["param_sum"] = float(np.asarray(leaf).sum())
out["obs_sum"] = float(np.asarray(state.data.obs).sum())
out["traces"] = len(traces)
out["num_shards"] = len(jax.tree.leaves(state.data.obs)[0].sharding.device_set)
print("RESULT " + json.dumps(out))
"""


def _run(ndev):
    env = dict(os.environ, PYTHONPATH=ROOT, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", SCRIPT, str(ndev)], capture_output=True, text=True, cwd=ROOT, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")][0]
    return json.loads(line[len("RESULT "):])


def test_one_and_four_devices_agree():
    one, four = _run(1), _run(4)
    assert one["traces"] == 1 and four["traces"] == 1
    for k in one:
        if k in ("traces", "num_shards"):
            continue
        assert abs(one[k] - four[k]) <= 1e-4 * max(1.0, abs(one[k])), (k, one[k], four[k])


def test_weak_scaling_bench_shards_and_all_reduces(tmp_path):
    """benchmarks.scaling on 1 and 4 forced devices: the data lands on 4 shards, the meta-training
    program holds the gradient all-reduce (the 1-device one none), and the compiled programs take
    the state of a further iteration."""
    out = tmp_path / "scaling.json"
    env = dict(os.environ, PYTHONPATH=ROOT, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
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


def test_checkpoint_from_four_devices_restores_on_one(tmp_path):
    """Train on 4 CPU devices (GRALB_JAX_CPU_DEVICES=4), then load and evaluate the checkpoint in this
    1-device process: the same parameters come back, placed on this process's device."""
    wd = str(tmp_path / "four")
    env = dict(os.environ, PYTHONPATH=ROOT, GRALB_JAX_CPU_DEVICES="4", JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    code = ("import sys, json, jax, numpy as np; from gralb_jax.configs import get_config; from gralb_jax.train import train; "
            "assert len(jax.devices()) == 4; "
            "cfg = get_config('hc_disabled', 'grbal', 'tiny', num_envs=4, batch_size=8); "
            "s, _, _ = train(cfg, sys.argv[1], progress=False); "
            "print('RESULT ' + json.dumps([float(np.asarray(x).sum()) for x in jax.tree.leaves(s.params)]))")
    r = subprocess.run([sys.executable, "-c", code, wd], capture_output=True, text=True, cwd=ROOT, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    sums = json.loads([ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")][0][len("RESULT "):])
    import jax
    import numpy as np

    from gralb_jax import eval as eval_lib

    cfg, env_, learner, state = eval_lib.load(wd)
    leaves = jax.tree.leaves(state.params)
    assert len(jax.devices()) == 1 and all(len(x.sharding.device_set) == 1 for x in leaves)
    np.testing.assert_allclose([float(np.asarray(x).sum()) for x in leaves], sums, rtol=1e-6)
    res = eval_lib.evaluate(cfg, env_, learner, state.params, state.norm, ["a"], 1, jax.random.PRNGKey(0))
    assert np.isfinite(res["a"]["return_mean"])
