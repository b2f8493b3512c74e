"""The bridge against a hostile network and a failing robot, on 127.0.0.1 only, bounded in time: random and
mutated frames against the decoder (property-based), a spoofed sender, a forged sequence jump, a robot that
restarts its counter, and a robot that goes quiet (the stop within its stated bound)."""

import socket
import threading
import time

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from gralb_jax.robot import protocol as P
from gralb_jax.robot.bridge import POLL_S, Bridge, BridgeConfig, RobotStopped
from gralb_jax.robot.controller import RandomSafePolicy
from gralb_jax.robot.transport import open_transport


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_decode_or_raise_protocol_error(data):
    try:
        msg = P.decode(data)
    except P.ProtocolError as e:
        assert e.reason in {"bad_length", "bad_magic", "bad_version", "bad_type", "bad_checksum", "non_finite"}
    else:
        assert P.encode(msg.kind, msg.seq, msg.stamp, msg.payload) == data


payloads = st.lists(st.floats(allow_nan=False, allow_infinity=False, width=32), min_size=24, max_size=24)


@settings(max_examples=200, deadline=None)
@given(payloads, st.integers(0, 2**32 - 1), st.floats(0, 1e9), st.data())
def test_a_mutated_frame_is_always_refused(values, seq, stamp, data):
    frame = P.encode(P.STATE, seq, stamp, values)
    msg = P.decode(frame)
    assert msg.seq == seq and np.array_equal(msg.payload, np.asarray(values, np.float32))
    i = data.draw(st.integers(0, len(frame) - 1))
    flip = data.draw(st.integers(1, 255))
    bad = bytearray(frame)
    bad[i] ^= flip
    try:
        P.decode(bytes(bad))
        raise AssertionError("a changed byte went through")
    except P.ProtocolError:
        pass


def test_the_filter_refuses_a_forged_jump_and_restarts_on_hello():
    f = P.Filter(P.STATE, max_age=10.0)
    s = np.zeros(24, np.float32)
    for k in range(1, 6):
        assert f.accept(P.encode(P.STATE, k, 100.0 + k, s), 200.0 + k)[1] == "accepted"
    assert f.accept(P.encode(P.STATE, 0xFFFFFFF0, 106.0, s), 206.0)[1] == "seq_jump"
    assert f.accept(P.encode(P.STATE, 6, 106.0, s), 206.0)[1] == "accepted"  # the genuine stream goes on
    assert f.accept(P.encode(P.STATE, 1, 107.0, s), 207.0)[1] == "out_of_order"  # a restart without HELLO
    assert f.accept(P.encode(P.HELLO, 0, 107.0), 207.0)[1] == "hello"
    assert f.accept(P.encode(P.STATE, 1, 107.1, s), 207.1)[1] == "accepted"
    assert f.restarts == 1 and f.counts["seq_jump"] == 1 and f.rejected == 2


class FakeRobot:
    """A robot on 127.0.0.1 streaming STATE at `hz` until `quiet_at` s; restarts its counter (with HELLO
    if `hello`) at `restart_at` s; records when STOP frames arrive."""

    def __init__(self, hz=50.0, quiet_at=None, restart_at=None, hello=True, duration=6.0, flood=0):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.002)
        self.port = self.sock.getsockname()[1]
        self.hz, self.quiet_at, self.restart_at, self.hello, self.duration = hz, quiet_at, restart_at, hello, duration
        self.flood, self.flooded = flood, 0  # garbage datagrams sent after each STATE
        self.peer, self.last_sent, self.stop_times = None, None, []
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        t0, seq, restarted, next_t = time.monotonic(), 0, False, time.monotonic()
        while time.monotonic() - t0 < self.duration:
            try:
                while True:
                    data, addr = self.sock.recvfrom(2048)
                    self.peer = addr
                    try:
                        if P.decode(data).kind == P.STOP:
                            self.stop_times.append(time.monotonic())
                    except P.ProtocolError:
                        pass
            except (TimeoutError, BlockingIOError, OSError):
                pass
            now = time.monotonic() - t0
            if self.peer is not None and time.monotonic() >= next_t and (self.quiet_at is None or now < self.quiet_at):
                if self.restart_at is not None and now >= self.restart_at and not restarted:
                    restarted, seq = True, 0
                    if self.hello:
                        self.sock.sendto(P.encode(P.HELLO, seq, time.monotonic()), self.peer)
                seq += 1
                self.sock.sendto(P.encode(P.STATE, seq, time.monotonic(), np.zeros(24, np.float32)), self.peer)
                self.last_sent = time.monotonic()
                for k in range(self.flood):
                    self.sock.sendto(bytes([k % 256]) * (8 + k % 120), self.peer)
                    self.flooded += 1
                next_t += 1.0 / self.hz

    def close(self):
        self.thread.join(timeout=10)
        self.sock.close()


def _bridge(robot, cfg=None, **kw):
    link = open_transport(f"udp://127.0.0.1:{robot.port}")
    return link, Bridge(link, RandomSafePolicy(0), cfg or BridgeConfig(), log=lambda *_: None, **kw)


def test_a_spoofed_sender_is_refused_and_counted(tmp_path):
    robot = FakeRobot(duration=4.0)
    link, bridge = _bridge(robot, record=str(tmp_path / "rec"))
    spoofer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def spoof():
        time.sleep(0.5)
        for k in range(20):  # valid CRC, a far-ahead sequence number, from another port
            spoofer.sendto(P.encode(P.STATE, 0xFFFFFFF0 + k % 8, time.monotonic(), np.ones(24, np.float32)),
                           link.address)
            time.sleep(0.02)

    threading.Thread(target=spoof, daemon=True).start()
    summary = bridge.run(duration_s=2.0)
    link.close()
    spoofer.close()
    robot.close()
    assert summary["reason"] == "completed" and summary["received"].get("foreign_sender") == 20, summary
    assert summary["ticks"] >= 18  # the genuine stream was never locked out


def test_a_robot_that_restarts_its_counter_with_hello_goes_on():
    robot = FakeRobot(restart_at=0.8, duration=4.0)
    link, bridge = _bridge(robot)
    summary = bridge.run(duration_s=2.0)
    link.close()
    robot.close()
    assert summary["reason"] == "completed" and summary["received"].get("hello", 0) >= 1, summary
    assert bridge.filter.restarts >= 1


def test_a_quiet_robot_is_stopped_within_its_bound():
    """The safe stop fires within state_timeout + POLL_S of the last STATE (plus scheduling slack, generous
    for a loaded machine), at any control rate: here 2 Hz, whose ticks are 0.5 s apart, so a check once per
    tick would stop up to 0.5 s late."""
    robot = FakeRobot(quiet_at=1.0, duration=4.0)
    cfg = BridgeConfig(rate_hz=2.0, state_timeout=0.3)
    link, bridge = _bridge(robot, cfg)
    try:
        bridge.run(duration_s=3.0)
        raise AssertionError("the bridge did not stop")
    except RobotStopped:
        pass
    link.close()
    robot.close()
    latency = robot.stop_times[-1] - robot.last_sent
    print(f"safe stop {latency:.3f} s after the last STATE (timeout {cfg.state_timeout} s)")
    assert cfg.state_timeout < latency < cfg.state_timeout + POLL_S + 0.1, latency


def test_a_flood_of_garbage_keeps_the_rate_and_is_recorded(tmp_path):
    """20 garbage datagrams after every STATE (1000 a second) from the robot's own address."""
    import json
    import os

    robot = FakeRobot(duration=4.0, flood=20)
    rec = str(tmp_path / "rec")
    link, bridge = _bridge(robot, record=rec)
    summary = bridge.run(duration_s=2.0)
    link.close()
    robot.close()
    got = summary["received"]
    assert summary["reason"] == "completed" and summary["ticks"] >= 18, summary
    assert abs(summary["period_median_s"] - 0.1) < 0.01 and got.get("bad_length", 0) + got.get("bad_magic", 0) > 1000
    rx = [json.loads(line) for line in open(os.path.join(rec, "packets.jsonl"))]
    assert sum(p["dir"] == "rx" for p in rx) == sum(got.values())  # every frame recorded with its verdict
