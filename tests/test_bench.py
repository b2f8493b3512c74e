"""`make bench` runs: the tiny size exercises every part of the benchmark code (timings are
reported, never asserted)."""

import json

import numpy as np
import pytest

from benchmarks import run


def test_bench_tiny_runs_every_part(tmp_path):
    out = tmp_path / "bench.json"
    run.main(["--size", "tiny", "--physics-envs", "hc_disabled", "--out", str(out)])
    result = json.loads(out.read_text())
    assert result["size"] == "tiny" and result["device"] and result["jax"]
    benches = {r["bench"] for r in result["rows"]}
    assert {"matmul_floor", "mppi_plan", "grbal_meta_step", "alg1_iteration", "physics", "physics_c_mujoco"} <= benches
    for r in result["rows"]:
        for key in ("tflops", "ms_per_step", "steps_per_s", "collect_s", "meta_train_s"):
            if key in r:
                assert np.isfinite(r[key]) and r[key] > 0, (r["bench"], key, r[key])
    phys = next(r for r in result["rows"] if r["bench"] == "physics")
    assert "ratio_ours_over_brax" in phys or "brax" in phys  # brax's env measured, or why not
    if "ratio_ours_over_brax" in phys:  # like for like at frame_skip 1 and at brax's n_frames
        r = phys["ratio_like_for_like_frames"]
        assert phys["brax_n_frames"] > 1 and np.isfinite(r) and r > 0


def test_latency_tool_writes_its_row(tmp_path):
    from benchmarks import latency

    out = tmp_path / "latency.json"
    row = latency.main(["--samples", "8", "--horizon", "3", "--hidden", "8", "--scan-steps", "2", "--out", str(out)])
    assert json.loads(out.read_text()) == json.loads(json.dumps(row))
    for key in ("per_call_ms", "in_scan_ms", "per_call_h1_ms", "in_scan_h1_ms", "control_loop_ms", "control_loop_donated_ms"):
        assert np.isfinite(row[key]) and row[key] > 0, (key, row[key])


def test_latency_sweep_runs_each_flag_set_apart(tmp_path):
    """Each flag set runs in its own process; one the installed XLA rejects becomes an error row, not a
    failed sweep. A flag-set name not in FLAG_SETS is refused before anything runs."""
    from benchmarks import latency

    with pytest.raises(SystemExit):
        latency.main(["--sweep", "--flag-sets", "default,no_such_set"])
    out = tmp_path / "sweep.json"
    rows = latency.main(["--sweep", "--flag-sets", "default,update_skip_temp", "--samples", "8", "--horizon", "2",
                         "--hidden", "8", "--scan-steps", "2", "--out", str(out)])
    assert [r["flag_set"] for r in rows] == ["default", "update_skip_temp"]
    assert json.loads(out.read_text()) == {"flag_sets": json.loads(json.dumps(rows))}
    assert np.isfinite(rows[0]["per_call_ms"]) and rows[0]["horizon"] == 2 and "update_mode" not in rows[0]["xla_flags"]
    skip = rows[1]
    assert ("error" in skip and skip["error"]) or (np.isfinite(skip["per_call_ms"]) and "SKIP_TEMP" in skip["xla_flags"])


def test_obs_pass_tool_compares_passes_with_brax(tmp_path):
    from benchmarks import obs_pass

    out = tmp_path / "obs.json"
    row = obs_pass.main(["--env", "hc_disabled", "--batch", "2", "--steps", "2", "--repeats", "1", "--out", str(out)])
    assert json.loads(out.read_text()) == json.loads(json.dumps(row))
    assert set(row["ratio_over_brax"]) == {"com_pos", "subtree", "none", "frames"}
    assert all(np.isfinite(v) and v > 0 for v in row["physics_steps_per_s"].values())
    assert row["max_obs_diff_subtree_vs_com_pos"] < 1e-5  # the cheaper pass observes the same state


def test_summarize_names_columns_by_file_and_env(tmp_path):
    """experiments/summarize.py: eval files group by their config's env, columns by the name past it."""
    import importlib.util
    import pathlib

    path = pathlib.Path(__file__).resolve().parents[1] / "experiments" / "summarize.py"
    spec = importlib.util.spec_from_file_location("summarize", path)
    summarize = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(summarize)
    cell = lambda r, e0, e1: {"return_mean": r, "return_std": 1.0, "err_pre": e0, "err_post": e1}
    files = {"ant_crippled_mbde": ("ant_crippled", [{"h": cell(2.0, 0.5, 0.4), "_seconds": 3.0}]),
             "ant_crippled_grbal": ("ant_crippled", [{"h": cell(9.0, 0.3, 0.2), "_seconds": 3.0}, {"h": cell(0, 0, 0)}]),
             "hc_disabled_grbal_fixedpsi": ("hc_disabled", {"b": cell(4.0, 0.2, 0.1)})}
    for stem, (env, results) in files.items():
        (tmp_path / f"{stem}_eval.json").write_text(json.dumps({"config": {"env": env}, "results": results}))
    out = summarize.evaluation(str(tmp_path))
    i = out.index("### evaluation ant_crippled")
    assert out[i + 2] == "| task | grbal return | grbal err pre / post | mbde return | mbde err pre / post |"
    assert out[i + 4] == "| h | 9.0 +- 1.0 | 0.3000 / 0.2000 | 2.0 +- 1.0 | 0.5000 / 0.4000 |"
    j = out.index("### evaluation hc_disabled")
    assert out[j + 2].startswith("| task | grbal_fixedpsi return |")
    assert out[j + 4] == "| b | 4.0 +- 1.0 | 0.2000 / 0.1000 |"


def test_profile_tool_sums_kernel_time(tmp_path):
    from benchmarks import profile

    out, hlo = tmp_path / "profile.json", tmp_path / "hlo"
    rows = profile.main(["--samples", "8", "--horizon", "3", "--hidden", "8", "--batches", "1", "--dtypes", "float32",
                         "--calls", "2", "--out", str(out), "--hlo-dir", str(hlo)])
    assert json.loads(out.read_text()) == {"profiles": json.loads(json.dumps(rows))}
    (r,) = rows
    assert r["busy_us_per_call"] > 0 and r["kernels_per_call"] > 0 and r["top"] and r["host"]
    assert abs(sum(k["share"] for k in r["top"]) - 1) < 1e-6 or len(r["top"]) == 12  # shares of the busy time
    assert "HloModule" in (hlo / "hc_disabled_b1_float32_u1.hlo.txt").read_text()
    assert r["timeline"]["span_us"] > 0 and r["scan_steps"] == 0
    # Control steps inside one scan: the program named for it, with its kernels traced.
    (s,) = profile.main(["--samples", "8", "--horizon", "3", "--hidden", "8", "--batches", "1", "--dtypes", "float32",
                         "--calls", "2", "--scan-steps", "2"])
    assert s["program"] == "hc_disabled_b1_float32_u1_scan2" and s["kernels_per_call"] > 0


def test_profile_kernel_table_by_hand():
    from benchmarks.profile import kernel_table

    ev = [("sm90_xmma_gemm", 30.0, "/device:GPU:0", "Stream #1"), ("loop_add_fusion", 10.0, "/device:GPU:0", "Stream #1"),
          ("sm90_xmma_gemm", 50.0, "/device:GPU:0", "Stream #1")]
    t = kernel_table(ev, calls=2)
    assert t["busy_us_per_call"] == 45.0 and t["matmul_us_per_call"] == 40.0 and t["kernels_per_call"] == 1.5
    assert t["top"][0] == {"name": "sm90_xmma_gemm", "us_per_call": 40.0, "count_per_call": 1.0, "share": 80 / 90}


def test_profile_timeline_by_hand():
    """Two calls: execute events at 0 and 100 us; call 1 has kernels [10, 20] and [25, 40] (lead 10,
    span 30, idle 5 before k2); call 2 has [110, 130] and [130, 140] (lead 10, span 30, idle 0)."""
    from benchmarks.profile import timeline_table

    gpu, host = "/device:GPU:0", "/host:CPU"
    dev = [("k1", 10.0, gpu, "Stream #1", 10.0), ("k2", 15.0, gpu, "Stream #1", 25.0),
           ("k1", 20.0, gpu, "Stream #1", 110.0), ("k2", 10.0, gpu, "Stream #1", 130.0)]
    hst = [("CommonPjRtLoadedExecutable::ExecuteHelperOnSingleDevice", 5.0, host, "main", t) for t in (0.0, 100.0)]
    t = timeline_table(dev, hst, calls=2)
    assert (t["lead_us"], t["span_us"], t["idle_us"]) == (10.0, 30.0, 2.5)
    assert t["gaps"] == [{"before": "k2", "us_per_call": 2.5, "count_per_call": 0.5}]
    # Without the host's execute events the calls are split at the device's largest gap.
    t = timeline_table(dev, [], calls=2)
    assert t["lead_us"] is None and t["span_us"] == 30.0 and t["gaps"][0]["us_per_call"] == 2.5


def test_bench_rejects_a_bad_iteration_override_before_running():
    with pytest.raises(SystemExit, match="unknown config field 'bogus'"):
        run.main(["--size", "tiny", "--only", "iteration", "--iteration-overrides", "bogus=3"])
