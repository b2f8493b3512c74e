"""The real-robot path against the simulated millirobot: protocol, transports, the 10 Hz bridge over
loopback UDP, fault injection (drops, delays, garbage, duplicates, a killed robot, Ctrl-C), data
files, and training from them."""

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from gralb_jax.envs import millirobot as mr
from gralb_jax.errors import GralbError
from gralb_jax.robot import paths
from gralb_jax.robot import protocol as P
from gralb_jax.robot.bridge import Bridge, BridgeConfig, RobotStopped
from gralb_jax.robot.controller import RandomSafePolicy
from gralb_jax.robot.sim import MillirobotSim, serve
from gralb_jax.robot.transport import SerialTransport, open_transport

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def start_sim(port, duration, condition="carpet", stop=None):
    sim = MillirobotSim(condition)
    th = threading.Thread(target=serve, args=(sim, f"udp://127.0.0.1:{port}"),
                          kwargs=dict(duration=duration, log=lambda *_: None, stop=stop), daemon=True)
    th.start()
    time.sleep(0.2)
    return sim, th


def read_jsonl(path):
    return [json.loads(line) for line in open(path)]


# ---- protocol --------------------------------------------------------------------------------

def test_frames_round_trip_and_each_corruption_is_named():
    state = np.arange(24, dtype=np.float32) * 0.5
    frame = P.encode(P.STATE, 7, 12.5, state)
    assert len(frame) == 116
    msg = P.decode(frame)
    assert (msg.kind, msg.seq, msg.stamp) == (P.STATE, 7, 12.5) and np.array_equal(msg.payload, state)
    flipped = bytearray(frame)
    flipped[40] ^= 0x01
    cases = {
        "bad_checksum": bytes(flipped),
        "bad_length": frame[:-3],
        "bad_magic": b"XX" + frame[2:],
        "bad_version": frame[:2] + bytes([9]) + frame[3:],
        "bad_type": frame[:3] + bytes([42]) + frame[4:],
    }
    for reason, bad in cases.items():
        with pytest.raises(P.ProtocolError) as e:
            P.decode(bad)
        assert e.value.reason == reason, (reason, e.value)
    with pytest.raises(P.ProtocolError, match="non_finite"):
        P.decode(P.encode(P.SETPOINT, 1, 0.0, [np.nan, 1.0]))
    with pytest.raises(P.ProtocolError, match="2 floats"):
        P.encode(P.SETPOINT, 1, 0.0, [1.0, 2.0, 3.0])


def test_filter_rejects_duplicates_out_of_order_and_stale():
    f = P.Filter(P.STATE, max_age=0.05)
    s = np.zeros(24)
    assert f.accept(P.encode(P.STATE, 1, 100.0, s), 5.000)[1] == "accepted"  # offset -95.000
    assert f.accept(P.encode(P.STATE, 1, 100.0, s), 5.001)[1] == "duplicate"
    assert f.accept(P.encode(P.STATE, 3, 100.02, s), 5.021)[1] == "accepted"
    assert f.accept(P.encode(P.STATE, 2, 100.01, s), 5.022)[1] == "out_of_order"
    assert f.accept(P.encode(P.STATE, 4, 100.04, s), 5.140)[1] == "stale"  # 0.1 s later than the best path
    assert f.accept(P.encode(P.SETPOINT, 5, 100.05, [1, 1]), 5.051)[1] == "wrong_type"
    assert f.accept(b"\x00garbage", 5.06)[1] == "bad_length"
    assert f.accept(P.encode(P.STATE, 6, 100.06, s), 5.061)[1] == "accepted"
    assert f.counts == {"accepted": 3, "duplicate": 1, "out_of_order": 1, "stale": 1, "wrong_type": 1, "bad_length": 1}


def test_a_delayed_frame_from_before_a_reboot_does_not_lock_the_robot_out():
    """After a reboot (HELLO, a new counter) a frame delayed from before it carries the old counter's higher
    number: it is rejected as stale, and the rebooted robot's next frames go on being accepted."""
    f = P.Filter(P.STATE, max_age=0.05)
    s = np.zeros(24)
    for seq in range(1, 40):  # the robot before its reboot, 50 Hz
        assert f.accept(P.encode(P.STATE, seq, 100.0 + 0.02 * seq, s), 5.0 + 0.02 * seq)[1] == "accepted"
    assert f.accept(P.encode(P.HELLO, 1, 200.0, ()), 6.0)[1] == "hello"  # rebooted: its clock and counter restart
    for seq in range(2, 6):
        assert f.accept(P.encode(P.STATE, seq, 200.0 + 0.02 * seq, s), 6.0 + 0.02 * seq)[1] == "accepted"
    assert f.accept(P.encode(P.STATE, 39, 100.78, s), 6.11)[1] == "before_session"  # sent before the reboot
    for seq in range(6, 21):  # the next 15 frames: accepted, none refused as out of order
        assert f.accept(P.encode(P.STATE, seq, 200.0 + 0.02 * seq, s), 6.0 + 0.02 * seq + 0.001)[1] == "accepted"
    assert f.counts["before_session"] == 1 and "out_of_order" not in f.counts
    # A robot whose clock restarts from 0 at boot: the delayed frame's stamp lies after the HELLO's, but on the
    # old clock, seconds away from the session's.
    g = P.Filter(P.STATE, max_age=0.05)
    for seq in range(1, 40):
        g.accept(P.encode(P.STATE, seq, 100.0 + 0.02 * seq, s), 5.0 + 0.02 * seq)
    assert g.accept(P.encode(P.HELLO, 1, 0.5, ()), 6.0)[1] == "hello"
    assert g.accept(P.encode(P.STATE, 2, 0.52, s), 6.02)[1] == "accepted"
    assert g.accept(P.encode(P.STATE, 39, 100.78, s), 6.03)[1] == "other_clock"
    assert all(g.accept(P.encode(P.STATE, seq, 0.5 + 0.02 * seq, s), 6.0 + 0.02 * seq)[1] == "accepted"
               for seq in range(3, 18))


def test_frames_replayed_from_before_a_hello_are_refused():
    """A HELLO starts a session: 50 frames replayed from 3 s before it (the robot's own, re-sent) are all refused
    and move nothing; the robot's fresh frames go on being accepted."""
    f = P.Filter(P.STATE, max_age=0.05)
    s = np.zeros(24)
    old = [P.encode(P.STATE, seq, 100.0 + 0.02 * seq, s) for seq in range(1, 51)]  # 100.02 .. 101.0
    for k, frame in enumerate(old):
        assert f.accept(frame, 5.0 + 0.02 * (k + 1))[1] == "accepted"
    assert f.accept(P.encode(P.HELLO, 1, 104.0, ()), 9.0)[1] == "hello"
    assert [f.accept(frame, 9.1)[1] for frame in old] == ["before_session"] * 50
    assert all(f.accept(P.encode(P.STATE, seq, 104.0 + 0.02 * seq, s), 9.0 + 0.02 * seq)[1] == "accepted"
               for seq in range(2, 12))


def test_cobs_framing_and_serial_loopback():
    rng = np.random.default_rng(0)
    for n in (0, 1, 253, 254, 255, 700):
        data = bytes(rng.integers(0, 3, n).astype(np.uint8))  # many zero bytes
        enc = P.cobs_encode(data)
        assert enc[-1] == 0 and 0 not in enc[:-1] and P.cobs_decode(enc[:-1]) == data
    link = open_transport("serial://loop://?baud=115200")
    assert isinstance(link, SerialTransport)
    frames = [P.encode(P.SETPOINT, i, float(i), [i, 0.0]) for i in range(5)]
    for fr in frames:
        link.send(fr)
    link.port.write(b"\x07\x01garbage\x00")  # a garbled frame on the line
    got = [f for f, _ in link.recv(timeout=0.5)]
    while len(got) < 6:
        more = link.recv(timeout=0.5)
        assert more, got
        got += [f for f, _ in more]
    assert got[:5] == frames
    with pytest.raises(P.ProtocolError):
        P.decode(got[5])
    link.close()
    with pytest.raises(GralbError, match="unknown transport"):
        open_transport("tcp://x:1")


# ---- the bridge over loopback UDP -----------------------------------------------------------------

class ClippingProbe(RandomSafePolicy):
    """Random policy that sometimes asks for far more than the robot's limits."""

    def act(self, obs):
        a = super().act(obs)
        return a * 5.0 if self.t % 4 == 0 else a


def test_bridge_holds_10hz_and_records_everything(tmp_path):
    port = free_port()
    sim, _ = start_sim(port, duration=6.0)
    link = open_transport(f"udp://127.0.0.1:{port}")
    rec = str(tmp_path / "rec")
    summary = Bridge(link, ClippingProbe(0), record=rec, condition="carpet").run(duration_s=4.0)
    link.close()
    assert summary["reason"] == "completed"
    assert abs(summary["period_median_s"] - 0.1) < 0.005, summary
    assert summary["ticks"] >= 38 and summary["rejected"] == 0
    print(f"compute latency p50 {summary['compute_p50_s']} s, p99 {summary['compute_p99_s']} s, "
          f"missed deadlines {summary['missed_deadlines']}")
    ticks = read_jsonl(os.path.join(rec, "ticks.jsonl"))
    packets = read_jsonl(os.path.join(rec, "packets.jsonl"))
    assert len(ticks) == summary["ticks"]
    sent = [p for p in packets if p["dir"] == "tx" and p["type"] == "SETPOINT"]
    assert len(sent) == summary["setpoints_sent"] == summary["ticks"]
    lo, hi = mr.SETPOINT_LIMITS
    assert all(lo <= v <= hi for p in sent for v in p["payload"])
    assert any(v in (lo, hi) for p in sent for v in p["payload"])  # the 5x actions were clipped
    assert [p["type"] for p in packets if p["dir"] == "tx"][-3:] == ["STOP"] * 3
    assert sum(p["status"] == "accepted" for p in packets if p["dir"] == "rx") == summary["received"]["accepted"]
    with np.load(os.path.join(rec, "episode_00000.npz")) as z:
        assert z["states"].shape == (summary["ticks"] + 1, 24) and z["setpoints"].shape == (summary["ticks"], 2)
    moved = np.linalg.norm(sim.true_pose()[:2])
    assert moved > 0.05  # the setpoints reached the robot


class FaultyLink(threading.Thread):
    """A UDP relay between bridge and robot that damages the robot's STATE stream:
    drops a fraction, duplicates some, injects garbage and bit flips, and delays a burst."""

    # The delayed burst is 0.2 s long, so that with drops at its edges the fresh-state gap stays under the
    # bridge's 0.3 s timeout, which it now notices between ticks too.
    def __init__(self, robot_port, drop=0.2, dup=0.1, garbage=0.1, delay_window=(1.5, 1.7), cut_after=None):
        super().__init__(daemon=True)
        self.robot = ("127.0.0.1", robot_port)
        self.host_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.host_side.bind(("127.0.0.1", 0))
        self.robot_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.robot_side.bind(("127.0.0.1", 0))
        self.port = self.host_side.getsockname()[1]
        self.drop, self.dup, self.garbage, self.delay_window, self.cut_after = drop, dup, garbage, delay_window, cut_after
        self.rng = np.random.default_rng(1)
        self.host = None
        self.running = True
        self.injected = {"dropped": 0, "duplicated": 0, "garbage": 0, "delayed": 0}

    def run(self):
        import select

        t0 = time.monotonic()
        pending = []
        while self.running:
            r, _, _ = select.select([self.host_side, self.robot_side], [], [], 0.005)
            now = time.monotonic() - t0
            for s in r:
                data, addr = s.recvfrom(4096)
                if s is self.host_side:
                    self.host = addr
                    self.robot_side.sendto(data, self.robot)
                    continue
                if self.host is None or (self.cut_after is not None and now > self.cut_after):
                    continue
                u = self.rng.random()
                if u < self.drop:
                    self.injected["dropped"] += 1
                    continue
                if self.delay_window[0] < now < self.delay_window[1]:
                    pending.append((time.monotonic() + 0.12, data))
                    self.injected["delayed"] += 1
                    continue
                self.host_side.sendto(data, self.host)
                if u < self.drop + self.dup:
                    self.host_side.sendto(data, self.host)  # same seq twice
                    self.injected["duplicated"] += 1
                elif u < self.drop + self.dup + self.garbage:
                    junk = bytearray(data)
                    junk[int(self.rng.integers(0, len(junk)))] ^= 0xFF
                    self.host_side.sendto(bytes(junk), self.host)
                    self.host_side.sendto(bytes(self.rng.integers(0, 256, 37).astype(np.uint8)), self.host)
                    self.injected["garbage"] += 2
            for item in [p for p in pending if p[0] <= time.monotonic()]:
                self.host_side.sendto(item[1], self.host)
                pending.remove(item)


def test_bridge_rejects_damaged_stream_and_keeps_rate(tmp_path):
    port = free_port()
    start_sim(port, duration=5.0)
    proxy = FaultyLink(port)
    proxy.start()
    link = open_transport(f"udp://127.0.0.1:{proxy.port}")
    rec = str(tmp_path / "rec")
    summary = Bridge(link, RandomSafePolicy(0), record=rec).run(duration_s=3.0)
    proxy.running = False
    link.close()
    got = summary["received"]
    assert summary["reason"] == "completed" and abs(summary["period_median_s"] - 0.1) < 0.005, summary
    assert got["duplicate"] >= 1 and got.get("bad_checksum", 0) + got.get("bad_magic", 0) + got.get("bad_length", 0) >= 2
    assert got.get("stale", 0) >= 1, (got, proxy.injected)
    rx = [p for p in read_jsonl(os.path.join(rec, "packets.jsonl")) if p["dir"] == "rx"]
    assert len(rx) == sum(got.values())  # every received frame is in the record, with its verdict
    assert any("hex" in p for p in rx)  # unparseable frames are kept as raw bytes


def test_lost_state_stream_ends_in_safe_stop(tmp_path):
    port = free_port()
    start_sim(port, duration=5.0)
    proxy = FaultyLink(port, drop=0.0, dup=0.0, garbage=0.0, delay_window=(0, 0), cut_after=1.5)
    proxy.start()
    link = open_transport(f"udp://127.0.0.1:{proxy.port}")
    rec = str(tmp_path / "rec")
    with pytest.raises(RobotStopped, match="no fresh STATE") as e:
        Bridge(link, RandomSafePolicy(0), BridgeConfig(state_timeout=0.3), record=rec).run(duration_s=4.0)
    proxy.running = False
    link.close()
    summary = json.load(open(os.path.join(rec, "summary.json")))
    assert summary["reason"].startswith("safe stop") and summary["stop_sent"] == 1
    assert 10 <= summary["ticks"] <= 20 and e.value.summary == summary


def test_killed_robot_process_and_ctrl_c(tmp_path):
    """The robot as its own process, killed mid-run; then the bridge CLI stopped by SIGINT or SIGTERM."""
    env = {**os.environ, "PYTHONPATH": ROOT}
    port = free_port()
    robot = subprocess.Popen([sys.executable, "-u", "-m", "gralb_jax.robot", "sim", "--port", str(port)], env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert "listening" in robot.stdout.readline()  # imports done, the socket bound
        link = open_transport(f"udp://127.0.0.1:{port}")
        rec = str(tmp_path / "killed")
        threading.Timer(1.5, robot.kill).start()
        with pytest.raises(RobotStopped, match="no fresh STATE"):
            Bridge(link, RandomSafePolicy(0), BridgeConfig(connect_timeout=5.0), record=rec).run(duration_s=10.0)
        link.close()
        packets = read_jsonl(os.path.join(rec, "packets.jsonl"))
        assert [p["type"] for p in packets if p["dir"] == "tx"][-3:] == ["STOP"] * 3
        assert json.load(open(os.path.join(rec, "summary.json")))["ticks"] >= 5
    finally:
        robot.kill()
        robot.wait()

    # SIGINT, also when the bridge was started with SIGINT ignored (as `cmd &` in a script does), and SIGTERM.
    for sig, ignore_int, label in ((signal.SIGINT, False, "Ctrl-C"), (signal.SIGINT, True, "Ctrl-C"),
                                   (signal.SIGTERM, False, "SIGTERM")):
        _bridge_stopped_by_signal(tmp_path / f"{label}_{ignore_int}", env, sig, ignore_int, label)


def _bridge_stopped_by_signal(rec, env, sig, ignore_int, label):
    port = free_port()
    stop = threading.Event()
    sim, _ = start_sim(port, duration=90.0, stop=stop)  # outlives the wait: the bridge must end by the signal
    t0 = time.monotonic()
    rec = str(rec)
    # An ignored SIGINT is inherited across exec, as a shell's `cmd &` passes it on.
    old = signal.signal(signal.SIGINT, signal.SIG_IGN if ignore_int else signal.default_int_handler)
    try:
        bridge = subprocess.Popen([sys.executable, "-m", "gralb_jax.robot", "bridge", "--robot",
                                   f"udp://127.0.0.1:{port}", "--duration", "30", "--record", rec], env=env,
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    finally:
        signal.signal(signal.SIGINT, old)
    try:
        deadline = time.monotonic() + 60
        while not os.path.exists(os.path.join(rec, "ticks.jsonl")) or len(read_jsonl(os.path.join(rec, "ticks.jsonl"))) < 5:
            assert time.monotonic() < deadline and bridge.poll() is None, bridge.communicate()[0]
            time.sleep(0.1)
        waited = time.monotonic() - t0
        bridge.send_signal(sig)
        out, _ = bridge.communicate(timeout=30)
    finally:
        if bridge.poll() is None:
            bridge.kill()
    assert bridge.returncode == 130, f"{label} after {waited:.1f} s, exit after {time.monotonic() - t0:.1f} s: {out}"
    assert f"interrupted ({label}): robot stopped" in out
    assert "Traceback" not in out
    time.sleep(0.1)
    stop.set()
    assert not np.any(sim.setpoint), "the robot did not get STOP"
    summary = json.load(open(os.path.join(rec, "summary.json")))
    assert summary["reason"].startswith("interrupted") and summary["stop_sent"] == 1


# ---- data and training -------------------------------------------------------------------------

def test_dataset_files_round_trip_and_bad_files(tmp_path):
    folder = str(tmp_path / "ds")
    rng = np.random.default_rng(0)
    states = rng.normal(size=(61, 24)).astype(np.float32)
    setpoints = rng.uniform(0, 20, (60, 2)).astype(np.float32)
    mr.write_episode(folder, 0, states, setpoints, "carpet")
    obs, act, nxt, info = mr.read_dataset(folder, 20)
    assert obs.shape == (3, 20, 24) and act.shape == (3, 20, 2) and info["per_condition"] == {"carpet": 60}
    np.testing.assert_array_equal(nxt[0, :-1], obs[0, 1:])
    np.testing.assert_allclose(mr.to_setpoint(act[1]), setpoints[20:40], rtol=1e-5, atol=1e-4)
    with pytest.raises(GralbError, match="want"):
        mr.write_episode(folder, 1, states[:, :23], setpoints, "carpet")
    with open(os.path.join(folder, "episode_00001.npz"), "wb") as f:
        f.write(b"not a zip")
    with pytest.raises(GralbError, match="corrupt dataset file .*episode_00001"):
        mr.read_dataset(folder, 20)
    with pytest.raises(GralbError, match="no millirobot dataset"):
        mr.read_dataset(str(tmp_path / "missing"), 20)


def test_train_from_data_and_control_the_robot(tmp_path):
    """make train ENV=millirobot's path (collect, train GrBAL from files), then the trained model
    drives the simulated robot through the bridge at 10 Hz."""
    from gralb_jax.configs import get_config
    from gralb_jax.driver import train
    from gralb_jax.robot.__main__ import load_policy
    from gralb_jax.robot.collect import collect_sim

    folder = str(tmp_path / "data")
    collect_sim(folder, minutes=0.5, episode_s=15.0, log=lambda *_: None)
    cfg = get_config("millirobot", "grbal", "tiny", **{"data.dataset": folder})
    workdir = str(tmp_path / "run")
    _, history, _ = train(cfg, workdir, progress=False)
    assert len(history) == cfg.trainer.num_iterations and np.isfinite(history[-1]["train_loss_post"])
    policy = load_policy(workdir, trajectory="left")
    port = free_port()
    start_sim(port, duration=5.0)
    link = open_transport(f"udp://127.0.0.1:{port}")
    rec = str(tmp_path / "rec")
    summary = Bridge(link, policy, record=rec).run(duration_s=2.5)
    link.close()
    assert summary["reason"] == "completed" and abs(summary["period_median_s"] - 0.1) < 0.005, summary
    first = read_jsonl(os.path.join(rec, "ticks.jsonl"))[:10]  # the first tick as fast as the others
    assert len(first) == 10 and not any(t["missed_deadline"] for t in first), [t["compute_s"] for t in first]
    print("first ten ticks' compute (s):", [round(t["compute_s"], 4) for t in first])
    print(f"GrBAL control step (tiny): compile {policy.compile_s:.2f} s, per tick p50 {summary['compute_p50_s']} s")
    assert policy.count == summary["ticks"] - 1  # every transition reached the adaptation history


def test_path_tracking_follows_a_figure8_in_order_and_reward_by_hand():
    path = paths.path_in_world("figure8", 0.0, 0.0, 0.0)
    half = len(path) // 2
    full = paths.path_cost(path, path[::3])
    assert full["cost_cm"] < 0.5 and full["progress"] > 0.99
    # Going round the first loop twice: the tracker does not jump to the end at the crossing.
    twice = paths.path_cost(path, np.concatenate([path[:half:3], path[:half:3]]))
    assert 0.45 < twice["progress"] < 0.6 and twice["cost_cm"] > 10, twice
    # Reward on the straight path: 3 cm forward on it = +0.03; 2 cm to the side costs 0.02.
    local = paths.local_path(paths.path_in_world("straight", 0.0, 0.0, 0.0), 0)
    obs, nxt = np.zeros(24, np.float32), np.zeros(24, np.float32)
    nxt[0] = 0.03
    assert abs(float(paths.path_reward(local, obs, None, nxt)) - 0.03) < 1e-6
    nxt[1] = 0.02
    assert abs(float(paths.path_reward(local, obs, None, nxt)) - (0.03 - 0.02)) < 1e-6


def test_control_step_with_the_fused_rollout_acts_as_the_scan_one():
    """The robot's control step (adapt, plan along the path) with the planner's rollout as the Pallas
    kernel (interpreted here): the path reward is written for one transition, and the action and the
    warm start come out as with the scan rollout."""
    import jax
    import jax.numpy as jnp

    from gralb_jax import planners
    from gralb_jax.algorithms.model_based.online import make_control_step
    from gralb_jax.algorithms.model_based.update_rules import make_grbal
    from gralb_jax.models.normalizer import Normalizer
    from gralb_jax.robot.paths import path_reward
    from gralb_jax.transitions import Transitions

    learner = make_grbal(mr.OBS_SIZE, mr.ACTION_SIZE, (32, 32), 4, 4, 0.01)
    params = learner.init(jax.random.PRNGKey(0))
    norm = Normalizer.identity(mr.OBS_SIZE, mr.ACTION_SIZE)
    k = jax.random.split(jax.random.PRNGKey(1), 3)
    window = Transitions(jax.random.normal(k[0], (4, mr.OBS_SIZE)), jax.random.uniform(k[1], (4, 2), minval=-1),
                         jax.random.normal(k[2], (4, mr.OBS_SIZE)), jnp.ones(4))
    path = jnp.asarray(paths.local_path(paths.path_in_world("left", 0.0, 0.0, 0.0), 0), jnp.float32)
    out = {}
    for rollout in ("scan", "fused"):
        cfg = planners.PlannerConfig(num_samples=50, horizon=5, temperature_scale="absolute", temperature=1.0,
                                     rollout=rollout)
        step = jax.jit(make_control_step(learner, cfg), static_argnums=6)
        out[rollout] = step(jax.random.PRNGKey(3), params, norm, window, jnp.zeros(mr.OBS_SIZE), jnp.zeros((5, 2)),
                            lambda o, a, n: path_reward(path, o, a, n))
    np.testing.assert_allclose(out["fused"][0], out["scan"][0], atol=1e-4)
    np.testing.assert_allclose(out["fused"][1], out["scan"][1], atol=1e-4)


def test_millirobot_figures_state_the_table_s_costs(tmp_path):
    """The x-y figures' legends give an algorithm's cost as results.md does (the mean over episodes, with its
    95% t interval) and its progress; both figures draw."""
    from gralb_jax.robot import path_following as ev

    path = [[0.0, 0.0], [0.5, 0.0], [1.0, 0.0]]
    runs = [{"cost_cm": c, "progress": p, "xy": [[0.0, 0.0], [0.4, 0.01], [0.8, 0.02]], "path": path}
            for c, p in ((1.0, 1.0), (3.0, 0.5))]
    cell = {"cost_cm": 2.0, "cost_std": 1.0, "progress": 0.75, "runs": runs}
    results = {"carpet": {"straight": {"grbal": cell, "mb": cell}}}
    assert ev._label("grbal", cell) == f"grbal: 2.0 ± {12.706204736174707 * np.sqrt(2) / np.sqrt(2):.1f} cm, progress 0.75"
    assert "| carpet | grbal | 2.0 (0.75) |" in ev.markdown(results, "t")
    ev.plot_xy(results, str(tmp_path / "xy.png"), "training terrains")
    ev.plot_costs(results, str(tmp_path / "costs.png"))
    assert os.path.getsize(tmp_path / "xy.png") > 1000 and os.path.getsize(tmp_path / "costs.png") > 1000


def test_a_replayed_hello_is_refused_and_moves_nothing():
    """A HELLO and the frames after it, replayed from 3 s earlier: the HELLO's number already began a session,
    so it is refused (and changes nothing), and the frames after it are refused as before the session. A
    fresh HELLO (a reboot's new random number) still starts a session."""
    f = P.Filter(P.STATE, max_age=0.05)
    s = np.zeros(24)
    start = P.session_start()
    hello = P.encode(P.HELLO, start, 100.0, ())
    old = [P.encode(P.STATE, start + k, 100.0 + 0.02 * k, s) for k in range(1, 51)]
    assert f.accept(hello, 5.0)[1] == "hello"
    assert all(f.accept(frame, 5.0 + 0.02 * (k + 1))[1] == "accepted" for k, frame in enumerate(old))
    reboot = P.session_start()
    assert f.accept(P.encode(P.HELLO, reboot, 103.0, ()), 8.0)[1] == "hello"  # a reboot: a new random number
    before = (f.last_seq, f.session_stamp, f.min_offset)
    assert f.accept(hello, 8.1)[1] == "replayed_hello"
    assert (f.last_seq, f.session_stamp, f.min_offset) == before
    assert [f.accept(frame, 8.1)[1] for frame in old] == ["before_session"] * 50
    assert f.accept(P.encode(P.STATE, reboot + 1, 103.02, s), 8.02 + 0.001)[1] == "accepted"
    assert f.counts["replayed_hello"] == 1 and f.restarts == 2
    starts = {P.session_start() for _ in range(1000)}
    assert len(starts) == 1000 and all(1 <= x < 2**31 for x in starts)
