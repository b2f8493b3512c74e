"""Byte transports for protocol frames: UDP (default) and a serial line (pyserial, COBS-framed).

    open_transport("udp://192.168.1.20:9000")            # host side: the robot's address
    open_transport("udp://:9000", listen=True)           # robot side: learns the host from its first frame
    open_transport("serial:///dev/ttyUSB0?baud=115200")  # radio modem on a serial port
    open_transport("serial://loop://")                   # pyserial's loopback, for tests

`recv()` drains every frame that has arrived: a list of (bytes, receive time from
time.monotonic()). Frames are not validated here; `protocol.Filter` does that.
"""

from __future__ import annotations

import select
import socket
import struct
import time
import urllib.parse

from gralb_jax.errors import GralbError
from gralb_jax.robot.protocol import ProtocolError, cobs_decode, cobs_encode, decode

# Linux's SO_TIMESTAMPNS (= SCM_TIMESTAMPNS); the socket module does not export it.
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)


class UDPTransport:
    """One UDP socket locked onto one peer: `peer` is where frames go and the only address frames are taken
    from; with peer=None it is the sender of the first datagram that parses as a protocol frame. Datagrams
    from any other address are kept aside in `foreign` [(frame, time, address)] for the caller to count."""

    max_frame = 2048

    def __init__(self, bind: tuple[str, int] = ("127.0.0.1", 0), peer: tuple[str, int] | None = None):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.sock.bind(bind)
        except OSError as e:
            raise GralbError(f"cannot bind UDP {bind[0]}:{bind[1]}: {e.strerror}") from None
        self.sock.setblocking(False)
        # Kernel arrival timestamps: a frame that waited in the socket buffer until we read it is
        # not late; one the network delayed is.
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
        except OSError:  # not Linux: receive time is when we read the frame
            pass
        if peer is not None:
            try:
                peer = (socket.gethostbyname(peer[0]), int(peer[1]))  # compare as the kernel reports senders
            except OSError as e:
                raise GralbError(f"cannot resolve the robot's host {peer[0]!r}: {e}") from None
        self.peer = peer
        self.foreign: list[tuple[bytes, float, tuple]] = []

    @property
    def address(self) -> tuple[str, int]:
        return self.sock.getsockname()

    def send(self, frame: bytes) -> bool:
        """Send one frame; False if no peer is known yet or the network refused it."""
        if self.peer is None:
            return False
        try:
            self.sock.sendto(frame, self.peer)
            return True
        except OSError:  # e.g. ECONNREFUSED from a previous send's ICMP: the frame is lost, as radio would
            return False

    def recv(self, timeout: float = 0.0) -> list[tuple[bytes, float]]:
        out = []
        if timeout > 0:
            select.select([self.sock], [], [], timeout)
        to_mono = time.monotonic() - time.time()
        while True:
            try:
                data, anc, _, addr = self.sock.recvmsg(self.max_frame, socket.CMSG_SPACE(16))
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # ICMP port unreachable surfaces here on Linux; nothing to read
                continue
            t = time.monotonic()
            for level, kind, raw in anc:
                if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(raw) >= 16:
                    sec, nsec = struct.unpack("qq", raw[:16])
                    t = min(t, sec + nsec * 1e-9 + to_mono)
            if self.peer is None:
                try:
                    decode(data)
                    self.peer = addr  # the first valid sender
                except ProtocolError:
                    pass
            if self.peer is not None and addr != self.peer:
                self.foreign.append((data, t, addr))
                continue
            out.append((data, t))
        return out

    def close(self):
        self.sock.close()


class SerialTransport:
    """Frames over a byte stream: COBS-encoded, each terminated by 0x00. Garbled frames are passed on
    as they came so the receiver's Filter counts them."""

    def __init__(self, port: str, baudrate: int = 115200):
        try:
            import serial
        except ImportError:
            raise GralbError("the serial transport needs pyserial: pip install pyserial") from None
        try:
            self.port = serial.serial_for_url(port, baudrate=baudrate, timeout=0, write_timeout=0.05)
        except (serial.SerialException, ValueError) as e:
            raise GralbError(f"cannot open serial port {port!r}: {e}") from None
        self._buf = bytearray()

    def send(self, frame: bytes) -> bool:
        try:
            self.port.write(cobs_encode(frame))
            return True
        except Exception:  # serial.SerialTimeoutException and OS errors: the frame is lost
            return False

    def recv(self, timeout: float = 0.0) -> list[tuple[bytes, float]]:
        deadline = time.monotonic() + timeout
        out = []
        while True:
            n = self.port.in_waiting
            if n:
                self._buf += self.port.read(n)
            while 0 in self._buf:
                i = self._buf.index(0)
                raw, self._buf = bytes(self._buf[:i]), self._buf[i + 1 :]
                try:
                    frame = cobs_decode(raw)
                except ProtocolError:
                    frame = raw
                out.append((frame, time.monotonic()))
            if out or time.monotonic() >= deadline:
                return out
            time.sleep(0.001)

    def close(self):
        self.port.close()


def open_transport(url: str, listen: bool = False):
    """Transport for `udp://HOST:PORT[?bind=HOST:PORT]` or `serial://PORT[?baud=N]` (see module doc)."""
    parsed = urllib.parse.urlsplit(url)
    query = dict(urllib.parse.parse_qsl(parsed.query))
    if parsed.scheme == "udp":
        try:
            host, port = parsed.hostname or "", parsed.port
        except ValueError:  # urllib's "Port out of range 0-65535" or a non-numeric port
            raise GralbError(f"UDP address {url!r}: the port must be a number from 1 to 65535") from None
        if port is None or not 1 <= port <= 65535:
            raise GralbError(f"UDP address {url!r} needs a port from 1 to 65535: udp://HOST:PORT")
        if listen:
            return UDPTransport(bind=(host or "0.0.0.0", port), peer=None)
        bind = ("0.0.0.0", 0)
        if "bind" in query:
            bhost, _, bport = query["bind"].rpartition(":")
            if not bport.isdigit() or not 0 <= int(bport) <= 65535:
                raise GralbError(f"UDP address {url!r}: bind=HOST:PORT needs a port from 0 to 65535")
            bind = (bhost or "0.0.0.0", int(bport))
        return UDPTransport(bind=bind, peer=(host or "127.0.0.1", port))
    if parsed.scheme == "serial":
        port = url[len("serial://"):].split("?")[0]
        baud = query.get("baud", "115200")
        if not baud.isdigit() or int(baud) < 1:
            raise GralbError(f"serial address {url!r}: baud must be a positive integer")
        return SerialTransport(port, int(baud))
    raise GralbError(f"unknown transport {url!r}: use udp://HOST:PORT or serial://PORT")


__all__ = ["SerialTransport", "UDPTransport", "open_transport"]
