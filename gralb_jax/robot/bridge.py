"""The host-side bridge: a fixed-rate (10 Hz) loop between a robot that speaks `protocol` and a policy.

    python -m gralb_jax.robot bridge --robot udp://ROBOT_IP:9000 --checkpoint runs/millirobot_grbal \
        --trajectory figure8 --duration 20 --record runs/robot/figure8

Each tick: drain the transport and keep the newest valid STATE (malformed, duplicated, out-of-order
and stale frames are rejected and counted), map it to the observation, give the previous transition
to the policy, compute the action (the compiled adapt-and-plan step), clip it to the robot's
setpoint limits and send it as a SETPOINT. If no fresh STATE arrived for `state_timeout` s, the
bridge sends STOP and ends the run with the reason; Ctrl-C sends STOP before exiting.

Record (`--record DIR`, written as the run goes, so a crash keeps everything up to it):
  packets.jsonl  every frame sent and received: time, direction, type, seq, status, payload (or the
                 raw bytes in hex when it did not parse)
  ticks.jsonl    per tick: period, compute latency, state age, setpoint, missed deadline
  episode_00000.npz + schema.json  the run's states and setpoints in the dataset format
  summary.json   counts, latency percentiles, why the run ended
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import time

import numpy as np

from gralb_jax.envs import millirobot as mr
from gralb_jax.errors import GralbError
from gralb_jax.robot import protocol as P

POLL_S = 0.01  # the longest the loop waits on the link between two looks at the state's age


class RobotStopped(GralbError):
    """The run ended in a safe stop (no fresh state, robot gone); the record is complete."""


@dataclasses.dataclass(frozen=True)
class BridgeConfig:
    rate_hz: float = 10.0
    state_timeout: float = 0.3  # s without a fresh STATE before a safe stop
    max_state_age: float = 0.05  # s of extra latency beyond the best seen before a STATE is stale
    connect_timeout: float = 3.0  # s to wait for the first STATE
    limits: tuple = mr.SETPOINT_LIMITS
    stop_repeats: int = 3  # STOP is sent this many times (UDP may drop one)


class _Recorder:
    def __init__(self, folder: str | None):
        self.folder = folder
        self.packets = self.ticks = None
        if folder:
            os.makedirs(folder, exist_ok=True)
            self.packets = open(os.path.join(folder, "packets.jsonl"), "w")
            self.ticks = open(os.path.join(folder, "ticks.jsonl"), "w")

    def packet(self, t, direction, frame: bytes, status: str, msg: P.Message | None = None):
        if not self.packets:
            return
        row = {"t": round(t, 6), "dir": direction, "status": status, "bytes": len(frame)}
        if msg is not None:
            row.update(type=msg.name, seq=msg.seq, stamp=msg.stamp, payload=[round(float(v), 6) for v in msg.payload])
        else:
            row["hex"] = frame.hex()
        self.packets.write(json.dumps(row) + "\n")

    def tick(self, row: dict):
        if self.ticks:
            self.ticks.write(json.dumps(row) + "\n")
            self.ticks.flush()
            self.packets.flush()

    def close(self):
        for f in (self.packets, self.ticks):
            if f:
                f.close()


class Bridge:
    """Runs `policy` against the robot behind `transport` at cfg.rate_hz (see module doc)."""

    def __init__(self, transport, policy, cfg: BridgeConfig = BridgeConfig(), record: str | None = None,
                 condition: str = "unknown", log=print):
        self.link, self.policy, self.cfg = transport, policy, cfg
        self.record_dir, self.condition, self.log = record, condition, log
        self.filter = P.Filter(P.STATE, cfg.max_state_age)
        self.seq = P.session_start() - 1  # the HELLO, sent first, carries the session's number
        self.rec = _Recorder(record)
        self.stop_sent = 0

    def _send(self, kind, payload=()):
        self.seq += 1
        stamp = time.monotonic()
        frame = P.encode(kind, self.seq, stamp, payload)
        ok = self.link.send(frame)
        msg = P.Message(kind, self.seq, stamp, np.asarray(payload, np.float32).reshape(-1))
        self.rec.packet(time.monotonic(), "tx", frame, "sent" if ok else "send_failed", msg)
        return ok

    def stop_robot(self):
        for _ in range(self.cfg.stop_repeats):
            self._send(P.STOP)
        self.stop_sent += 1

    def _drain(self, latest, wait: float = 0.0):
        """Read every pending frame; returns the newest accepted (STATE, receive time) or `latest`. Frames
        from another address than the robot's are recorded and counted as `foreign_sender`."""
        for frame, t in self.link.recv(wait):
            msg, status = self.filter.accept(frame, t)
            self.rec.packet(t, "rx", frame, status, msg)
            if msg is not None:
                latest = (msg, t)
        foreign = getattr(self.link, "foreign", None)
        while foreign:
            frame, t, _ = foreign.pop(0)
            self.filter.reject("foreign_sender")
            self.rec.packet(t, "rx", frame, "foreign_sender")
        return latest

    def _wait_for_tick(self, latest, next_t: float):
        """Drain the link until the tick at next_t, in slices of at most POLL_S, so that a robot gone quiet
        is noticed within `state_timeout` + POLL_S whatever the control rate; returns (latest, stale age
        or None)."""
        while True:
            remaining = next_t - time.monotonic()
            latest = self._drain(latest, wait=max(0.0, min(remaining, POLL_S)))
            age = time.monotonic() - latest[1]
            if age > self.cfg.state_timeout:
                return latest, age
            if remaining <= POLL_S:
                return latest, None

    def run(self, duration_s: float | None = None, ticks: int | None = None) -> dict:
        """Run until `ticks` ticks, `duration_s` seconds, a safe stop or Ctrl-C; returns the summary.

        A safe stop raises RobotStopped after the record is written (its summary is `.summary`).
        """
        cfg, period = self.cfg, 1.0 / self.cfg.rate_hz
        states, setpoints, rows = [], [], []
        reason, latest, error = "completed", None, None
        start = time.monotonic()
        try:
            # The first frames tell the robot where we are and that our sequence numbers start here; STOP
            # is the safe command to begin with.
            self._send(P.HELLO)
            self._send(P.STOP)
            while latest is None:
                latest = self._drain(None, wait=0.02)
                if latest is None and time.monotonic() - start > cfg.connect_timeout:
                    raise RobotStopped(f"no valid STATE from the robot within {cfg.connect_timeout:.1f} s")
            obs = np.asarray(mr.observation(latest[0].payload))
            self.policy.reset(obs)
            prev = None
            tick, next_t, last_t = 0, time.monotonic(), None
            run_start = time.monotonic()
            while (ticks is None or tick < ticks) and (duration_s is None or time.monotonic() - run_start < duration_s):
                latest, stale = self._wait_for_tick(latest, next_t)
                now = time.monotonic()
                msg, recv_t = latest
                age = stale if stale is not None else now - recv_t
                if age > cfg.state_timeout:
                    reason = f"safe stop: no fresh STATE for {age:.2f} s (timeout {cfg.state_timeout:.2f} s)"
                    break
                obs = np.asarray(mr.observation(msg.payload))
                if prev is not None:
                    self.policy.observe(prev[0], prev[1], obs)
                t0 = time.perf_counter()
                action = np.asarray(self.policy.act(obs), np.float32)
                compute = time.perf_counter() - t0
                if action.shape != (mr.ACTION_SIZE,) or not np.all(np.isfinite(action)):
                    reason = f"safe stop: the policy returned {action!r}"
                    break
                setpoint = mr.to_setpoint(action, cfg.limits)
                self._send(P.SETPOINT, setpoint)
                states.append(obs)
                setpoints.append(setpoint)
                prev = (obs, action)
                done = time.monotonic()
                missed = done > next_t + period
                row = {"tick": tick, "t": round(now - run_start, 6),
                       "period": None if last_t is None else round(now - last_t, 6),
                       "compute_s": round(compute, 6), "state_seq": msg.seq, "state_age_s": round(age, 6),
                       "setpoint": [round(float(v), 4) for v in setpoint], "missed_deadline": bool(missed)}
                self.rec.tick(row)
                rows.append(row)
                last_t, tick = now, tick + 1
                next_t += period
                if time.monotonic() > next_t:  # overran a whole period: skip ahead, keep the phase
                    next_t += period * np.ceil((time.monotonic() - next_t) / period)
        except KeyboardInterrupt as e:
            reason = f"interrupted ({e.args[0] if e.args else 'Ctrl-C'}): robot stopped"
        except RobotStopped as e:
            reason, error = f"safe stop: {e}", e
        finally:
            self.stop_robot()
            # The final state closes the last transition, if one came after the last setpoint.
            latest = self._drain(latest) if latest is not None else None
            if latest is not None and states:
                states.append(np.asarray(mr.observation(latest[0].payload)))
            summary = self._finish(states, setpoints, rows, reason)
        self.summary = summary
        self.log(f"bridge: {reason}; {summary['ticks']} ticks, median period "
                 f"{summary['period_median_s']}, compute p50/p99 {summary['compute_p50_s']}/{summary['compute_p99_s']} s, "
                 f"rejected {summary['rejected']}")
        if reason.startswith("safe stop"):
            err = RobotStopped(reason)
            err.summary = summary
            raise err from error
        return summary

    def _finish(self, states, setpoints, rows, reason) -> dict:
        periods = [r["period"] for r in rows if r["period"] is not None]
        compute = [r["compute_s"] for r in rows]

        def pct(x, q):
            return round(float(np.percentile(x, q)), 6) if x else None

        summary = {
            "reason": reason, "ticks": len(rows), "rate_hz": self.cfg.rate_hz,
            "period_median_s": pct(periods, 50), "period_max_s": pct(periods, 100),
            "compute_p50_s": pct(compute, 50), "compute_p99_s": pct(compute, 99), "compute_max_s": pct(compute, 100),
            "missed_deadlines": int(sum(r["missed_deadline"] for r in rows)),
            "received": dict(self.filter.counts), "rejected": self.filter.rejected, "setpoints_sent": len(setpoints),
            "stop_sent": self.stop_sent,
        }
        if self.record_dir:
            if setpoints and len(states) == len(setpoints) + 1:
                mr.write_episode(self.record_dir, 0, np.stack(states), np.stack(setpoints), self.condition,
                                 {"reason": reason})
            with open(os.path.join(self.record_dir, "summary.json"), "w") as f:
                json.dump(summary, f, indent=1)
        self.rec.close()
        return summary


def _interrupt(signum, frame):
    raise KeyboardInterrupt("Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name)


def stop_on_signals() -> None:
    """SIGINT and SIGTERM end the run through the Ctrl-C path (STOP sent, record closed, exit 130).

    SIGINT is set explicitly: a process started in the background by a non-interactive shell
    (`cmd &`, nohup, many launchers) inherits SIGINT as ignored, and a robot bridge that cannot be
    interrupted is not safe.
    """
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _interrupt)
