"""Wire format between the host bridge and a legged robot (version 2), and the receive-side filter.

Every message is one little-endian frame:

    offset size field
    0      2    magic     b"GJ"
    2      1    version   2 (1 is read too: it has no HELLO)
    3      1    type      1 STATE (robot -> host), 2 SETPOINT (host -> robot), 3 STOP (host -> robot),
                          4 HELLO (either way: "my sequence numbers start again here")
    4      4    seq       uint32, increases by at least 1 per message from each sender
    8      8    stamp     float64, sender's clock in seconds (any epoch; only differences are used)
    16     4*n  payload   float32 x n: STATE n=24 (`STATE_FIELDS`), SETPOINT n=2 (left, right leg
                          velocity setpoints in rad/s), STOP n=0, HELLO n=0
    16+4n  4    crc32     zlib.crc32 of bytes [0, 16+4n)

So a STATE frame is 116 bytes, SETPOINT 28, STOP and HELLO 20. Over UDP one datagram is one frame; over
a serial line frames are COBS-encoded and terminated by a zero byte (`cobs_encode`).

The receiver takes a stream's sequence numbers as they rise, within a window: a number more than
`Filter.max_jump` ahead of the last one is refused (a forged or corrupted frame must not become the new
normal and lock the genuine stream out), and so is any number at or below the last one. A sender that
restarts its counter (a rebooted robot) sends HELLO first; the HELLO starts a new session of the stream,
its own seq becoming the last one seen and its stamp the start of the session's clock: a frame stamped
before it (replayed or delayed from before the HELLO), or on a clock seconds away from it (sent before a
reboot restarted the clock), is refused. A HELLO's seq is the session's number: a sender draws its
counter's start at random whenever the counter starts (`session_start`, 31 random bits), so a HELLO whose
number already began a session of this stream is a replay and is refused (`replayed_hello`). A refused frame
moves nothing. Over UDP the bridge also takes frames only from the robot's address.

What this guards against: corruption, loss, duplicates, reordering, delay, and frames or HELLOs replayed
from the robot's own address. It cannot tell a HELLO forged with a fresh number (by someone who can send
from that address) from a reboot: the protocol holds no secret, so an active forger on the link needs a
message authentication code, which this version does not have.

The robot's side must: send from the address the bridge sends to, start its counter at a random number
and send HELLO with it whenever the counter starts, apply the newest SETPOINT (by seq), stop its motors on
STOP, and stop on its own if no SETPOINT arrives for its watchdog period (the simulated robot uses 0.5 s).
"""

from __future__ import annotations

import dataclasses
import secrets
import struct
import zlib

import numpy as np

from gralb_jax.envs.millirobot import STATE_FIELDS

VERSION = 2
VERSIONS_READ = (1, 2)
MAGIC = b"GJ"
STATE, SETPOINT, STOP, HELLO = 1, 2, 3, 4
TYPE_NAMES = {STATE: "STATE", SETPOINT: "SETPOINT", STOP: "STOP", HELLO: "HELLO"}
PAYLOAD_LEN = {STATE: 24, SETPOINT: 2, STOP: 0, HELLO: 0}
_HEADER = struct.Struct("<2sBBId")
_CRC = struct.Struct("<I")

assert len(STATE_FIELDS) == PAYLOAD_LEN[STATE]


def session_start() -> int:
    """A counter's first number, the HELLO's seq: 31 random bits (a number an earlier boot repeats only by
    chance, 1 in 2^31; below 2^31, so that 2^31 frames, 497 days at 50 Hz, follow before uint32 wraps)."""
    return 1 + secrets.randbelow(2**31 - 1)


class ProtocolError(ValueError):
    """A frame that is not a valid version-1 message; `reason` is a short machine-readable tag."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


@dataclasses.dataclass(frozen=True)
class Message:
    kind: int
    seq: int
    stamp: float
    payload: np.ndarray  # float32 [n]

    @property
    def name(self) -> str:
        return TYPE_NAMES[self.kind]


def encode(kind: int, seq: int, stamp: float, payload=()) -> bytes:
    """One frame of `kind` carrying `payload` (float32 [PAYLOAD_LEN[kind]])."""
    if kind not in PAYLOAD_LEN:
        raise ProtocolError("bad_type", f"unknown message type {kind}")
    values = np.asarray(payload, np.float32).reshape(-1)
    if values.size != PAYLOAD_LEN[kind]:
        raise ProtocolError("bad_length", f"{TYPE_NAMES[kind]} carries {PAYLOAD_LEN[kind]} floats, got {values.size}")
    body = _HEADER.pack(MAGIC, VERSION, kind, seq & 0xFFFFFFFF, float(stamp)) + values.astype("<f4").tobytes()
    return body + _CRC.pack(zlib.crc32(body))


def decode(frame: bytes) -> Message:
    """Parse and validate one frame; raises ProtocolError naming what is wrong."""
    if len(frame) < _HEADER.size + _CRC.size:
        raise ProtocolError("bad_length", f"frame of {len(frame)} bytes is shorter than a header")
    magic, version, kind, seq, stamp = _HEADER.unpack_from(frame)
    if magic != MAGIC:
        raise ProtocolError("bad_magic", f"frame starts with {magic!r}, not {MAGIC!r}")
    if version not in VERSIONS_READ:
        raise ProtocolError("bad_version", f"protocol version {version}, this side reads {list(VERSIONS_READ)}")
    if kind not in PAYLOAD_LEN or (kind == HELLO and version < 2):
        raise ProtocolError("bad_type", f"unknown message type {kind} in version {version}")
    want = _HEADER.size + 4 * PAYLOAD_LEN[kind] + _CRC.size
    if len(frame) != want:
        raise ProtocolError("bad_length", f"{TYPE_NAMES[kind]} frame is {len(frame)} bytes, expected {want}")
    (crc,) = _CRC.unpack_from(frame, want - _CRC.size)
    if crc != zlib.crc32(frame[: want - _CRC.size]):
        raise ProtocolError("bad_checksum", f"crc32 mismatch in {TYPE_NAMES[kind]} seq {seq}")
    payload = np.frombuffer(frame, "<f4", PAYLOAD_LEN[kind], _HEADER.size).astype(np.float32)
    if not np.all(np.isfinite(payload)) or not np.isfinite(stamp):
        raise ProtocolError("non_finite", f"{TYPE_NAMES[kind]} seq {seq} carries NaN or inf")
    return Message(kind, seq, stamp, payload)


class Filter:
    """Receive-side checks for one sender's stream: rejects malformed, duplicated, out-of-order, too far
    ahead (`seq_jump`) and stale messages and counts each reason; a HELLO starts a new session of the
    stream. Only an accepted message moves the stream's sequence window or its clock estimate.

    Staleness compares clocks without assuming they agree: the smallest (receive - send) time seen
    estimates the clock offset plus the best-case latency; a message whose (receive - send) exceeds
    it by more than `max_age` seconds arrived late and is rejected.
    A session: a HELLO whose seq already began a session is a replay (`replayed_hello`) and changes nothing;
    otherwise the HELLO's stamp anchors the sender's clock (its receive - send time is the offset to start
    from), so a frame stamped before the HELLO (replayed or delayed from before it: `before_session`), or
    whose receive - send time lies more than `max_clock_jump` below the session's (a frame of another clock,
    sent before a reboot restarted it: `other_clock`), is refused and changes nothing.
    max_jump: how far ahead of the last accepted sequence number a message may be (1000 frames: 20 s of
    a 50 Hz stream with every frame between them lost).
    """

    def __init__(self, kind: int, max_age: float = 0.05, max_jump: int = 1000, max_clock_jump: float = 1.0):
        self.kind, self.max_age, self.max_jump, self.max_clock_jump = kind, max_age, max_jump, max_clock_jump
        self.restarts = 0
        self.last_seq: int | None = None
        self.min_offset: float | None = None
        self.session_stamp: float | None = None  # the stamp of the HELLO that started the session
        self.sessions: set[int] = set()  # the seq of every HELLO that started a session
        self.counts: dict[str, int] = {"accepted": 0}

    def reject(self, reason: str):
        """Count a frame rejected for `reason`; returns (None, reason)."""
        self.counts[reason] = self.counts.get(reason, 0) + 1
        return None, reason

    def accept(self, frame: bytes, recv_time: float):
        """(Message, "accepted") or (None, reason)."""
        try:
            msg = decode(frame)
        except ProtocolError as e:
            return self.reject(e.reason)
        return self.check(msg, recv_time)

    def check(self, msg: Message, recv_time: float):
        """accept() for a frame already decoded; a HELLO returns (None, "hello") after restarting the stream."""
        if msg.kind == HELLO:
            if msg.seq in self.sessions:
                return self.reject("replayed_hello")
            self.sessions.add(msg.seq)
            self.last_seq, self.session_stamp, self.min_offset = msg.seq, msg.stamp, recv_time - msg.stamp
            self.restarts += 1
            self.counts["hello"] = self.counts.get("hello", 0) + 1
            return None, "hello"
        if msg.kind != self.kind:
            return self.reject("wrong_type")
        offset = recv_time - msg.stamp
        if self.session_stamp is not None and msg.stamp < self.session_stamp:
            return self.reject("before_session")
        if self.session_stamp is not None and offset < self.min_offset - self.max_clock_jump:
            return self.reject("other_clock")
        if self.last_seq is not None:
            if msg.seq == self.last_seq:
                return self.reject("duplicate")
            if msg.seq < self.last_seq:
                return self.reject("out_of_order")
            if msg.seq - self.last_seq > self.max_jump:
                return self.reject("seq_jump")
        if self.min_offset is not None and offset - self.min_offset > self.max_age:
            # A rejected frame moves nothing: a delayed frame from before a reboot (the old counter's higher
            # numbers) would otherwise lock the rebooted robot's next frames out as out of order.
            return self.reject("stale")
        self.min_offset = offset if self.min_offset is None else min(self.min_offset, offset)
        self.last_seq = msg.seq
        self.counts["accepted"] += 1
        return msg, "accepted"

    @property
    def rejected(self) -> int:
        return sum(v for k, v in self.counts.items() if k not in ("accepted", "hello"))


def cobs_encode(data: bytes) -> bytes:
    """Consistent-overhead byte stuffing plus the 0x00 terminator (serial framing)."""
    out, block = bytearray(), bytearray()
    for b in data:
        if b == 0:
            out.append(len(block) + 1)
            out += block
            block.clear()
        else:
            block.append(b)
            if len(block) == 254:
                out.append(255)
                out += block
                block.clear()
    out.append(len(block) + 1)
    out += block
    out.append(0)
    return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    """Inverse of cobs_encode for one frame without its terminator; raises ProtocolError if garbled."""
    out, i = bytearray(), 0
    while i < len(data):
        code = data[i]
        if code == 0:
            raise ProtocolError("bad_framing", "zero byte inside a COBS frame")
        block = data[i + 1 : i + code]
        if len(block) != code - 1 or 0 in block:
            raise ProtocolError("bad_framing", "COBS block is truncated or holds a zero byte")
        out += block
        i += code
        if code != 255 and i < len(data):
            out.append(0)
    return bytes(out)


__all__ = ["Filter", "HELLO", "Message", "ProtocolError", "STATE", "SETPOINT", "STOP", "STATE_FIELDS", "VERSION",
           "cobs_decode", "cobs_encode", "decode", "encode"]
