"""A tap that writes a tlog, and signs, for a MAVLink library that does neither (MAVSDK).

The tap sits between the autopilot and the library and relays every MAVLink frame, both
ways. It writes each frame it relays to a tlog in pymavlink's format (an 8-byte big-endian
timestamp in µs since the epoch, then the frame's bytes), so ``mavlogdump.py`` and MAVProxy
read it. A datagram may carry several frames: each gets its own record.

The autopilot side follows the connection string (:func:`parse_link_url`):

* ``udpin:HOST:PORT``: the tap listens there (the autopilot sends to it) and answers the
  address it last heard from;
* ``udpout:HOST:PORT``: the tap sends to that address from a port of its own;
* ``tcp:HOST:PORT`` (or ``tcpout:``): the tap connects to the autopilot's TCP port (SITL's
  5760, a telemetry radio's TCP bridge) and connects again if the connection drops;
* ``tcpin:HOST:PORT``: the tap listens and takes the autopilot's connection;
* ``/dev/ttyX[:BAUD]`` (or ``,BAUD``; ``COM3:BAUD``; MAVSDK's ``serial:///dev/ttyX:BAUD``):
  the tap opens the serial port (pyserial), as on a companion computer wired to the flight
  controller's TELEM port, and opens it again if the device goes away (a USB adapter
  unplugged and plugged back).

A byte stream (TCP, serial) is cut back into whole frames before they are relayed or
logged (:class:`FrameStream`); bytes that are no frame are skipped.

The library side is always a loopback UDP port of the tap's own; the library connects to it
with ``udpout://127.0.0.1:PORT`` (:attr:`TlogTap.library_url`) and is learned from its first
datagram (MAVSDK's heartbeat).

With a ``signing_key`` the tap also does MAVLink 2 signing for the library (the MAVSDK
Python binding has no signing API): every frame to the autopilot is signed (same system,
component and sequence number, a new signature), and a frame from the autopilot without a
valid signature is dropped and counted (:attr:`TlogTap.rejected`), never relayed. The
tlog holds what crossed the wire: signed frames.
"""

from __future__ import annotations

import logging
import re
import selectors
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from sprayswarm.tlog import TlogWriter

from .link_io import widen_receive_buffer

__all__ = ["TlogTap", "FrameStream", "LinkUrl", "split_frames", "parse_link_url", "is_serial", "serial_device",
           "tap_supported"]

log = logging.getLogger(__name__)

_V2, _V1 = 0xFD, 0xFE
_SIGNED = 0x01
_RECONNECT_S = 1.0
"""How often a dropped TCP connection or a vanished serial port is tried again (s)."""


def _frame_size(data, i: int) -> int | None:
    """The size of the frame starting at ``data[i]``, 0 if no frame starts there, or None if
    its header is not all there yet."""
    b = data[i]
    n = len(data) - i
    if b == _V2:
        return 10 + data[i + 1] + 2 + (13 if data[i + 2] & _SIGNED else 0) if n >= 10 else None
    if b == _V1:
        return 6 + data[i + 1] + 2 if n >= 6 else None
    return 0


def split_frames(data: bytes) -> list[bytes]:
    """The MAVLink 1/2 frames in ``data`` (one datagram), in order. Bytes before a start
    marker and a truncated frame at the end are skipped (a tlog holds whole frames only)."""
    return FrameStream().feed(data)


class FrameStream:
    """Whole MAVLink frames out of a byte stream that arrives in arbitrary pieces.

    :meth:`feed` returns the frames completed by the new bytes and keeps an unfinished one
    for the next call. Bytes outside a frame are skipped and counted (:attr:`skipped`)."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.skipped = 0

    def feed(self, data: bytes) -> list[bytes]:
        buf = self._buf
        buf += data
        out, i = [], 0
        while i < len(buf):
            size = _frame_size(buf, i)
            if size == 0:
                self.skipped += 1
                i += 1
                continue
            if size is None or i + size > len(buf):
                break
            out.append(bytes(buf[i:i + size]))
            i += size
        del buf[:i]
        return out


_SERIAL = re.compile(r"^(?:serial:(?://)?)?(?P<dev>(/dev/\S+?|COM\d+))(?:[:,](?P<baud>\d+))?$")


def is_serial(url: str) -> bool:
    """Whether ``url`` names a serial port (see :func:`serial_device`)."""
    return _SERIAL.match(url) is not None


def serial_device(url: str) -> tuple[str, int]:
    """``/dev/ttyUSB0:57600`` (or ``,57600``, ``COM3:115200``, ``serial:///dev/ttyS0:921600``)
    → (device, baud), 57600 when no baud is given. pymavlink would read ``DEVICE:BAUD`` as a
    UDP address, so serial URLs are split here. Other URLs pass through with baud 115200."""
    m = _SERIAL.match(url)
    if m is None:
        return url, 115200
    return m.group("dev"), int(m.group("baud") or 57600)


@dataclass(frozen=True)
class LinkUrl:
    """The autopilot side of a tap: ``kind`` is udpin, udpout, tcp, tcpin or serial; ``host``
    and ``port``, or for serial the ``device`` and ``baud``."""

    kind: str
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0


def parse_link_url(url: str) -> LinkUrl:
    """A pymavlink- or MAVSDK-style connection string → :class:`LinkUrl`; ValueError (one
    line, naming what is accepted) for anything else."""
    if is_serial(url):
        device, baud = serial_device(url)
        return LinkUrl("serial", device=device, baud=baud)
    scheme, sep, rest = url.replace("://", ":", 1).partition(":")
    host, _, port = rest.rpartition(":")
    scheme = {"udp": "udpin", "tcpout": "tcp"}.get(scheme, scheme)
    if not sep or scheme not in ("udpin", "udpout", "tcp", "tcpin") or not host or not port.isdigit():
        raise ValueError(f"tlog tap: expected udpin:/udpout:/tcp:/tcpin:HOST:PORT or /dev/DEVICE[:BAUD], got {url!r}")
    return LinkUrl(scheme, host=host, port=int(port))


def tap_supported(url: str) -> bool:
    """Whether a tap can sit on this connection string (UDP, TCP or serial)."""
    try:
        parse_link_url(url)
    except ValueError:
        return False
    return True


class _Autopilot:
    """The tap's autopilot side: a UDP socket, a TCP connection or a serial port.

    ``read`` returns the whole frames that arrived (streams are reassembled); ``write``
    sends bytes, or drops them while there is nothing to send to (no peer yet, a TCP
    connection being made again)."""

    def __init__(self, link: LinkUrl):
        self.link = link
        self._stream = FrameStream()
        self._sock: socket.socket | None = None
        self._server: socket.socket | None = None
        self._serial = None
        self._peer: tuple[str, int] | None = None
        self._next_connect = 0.0
        if link.kind in ("udpin", "udpout"):
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            widen_receive_buffer(self._sock, f"tap {link.kind}:{link.host}:{link.port}")
            try:
                if link.kind == "udpin":
                    self._sock.bind((link.host, link.port))
                else:
                    local = "127.0.0.1" if link.host in ("127.0.0.1", "localhost") else "0.0.0.0"
                    self._sock.bind((local, 0))
                    self._peer = (link.host, link.port)
            except OSError:
                self._sock.close()
                raise
        elif link.kind == "tcpin":
            self._server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self._server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                self._server.bind((link.host, link.port))
                self._server.listen(1)
            except OSError:
                self._server.close()
                raise
        elif link.kind == "tcp":
            self._sock = socket.create_connection((link.host, link.port), timeout=5.0)
            self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        else:
            self._serial = self._open_serial()

    def selectables(self) -> list:
        """What to wait on for reading now."""
        return [s for s in (self._serial, self._sock, self._server) if s is not None]

    def _open_serial(self):
        import serial  # pyserial

        try:
            return serial.Serial(self.link.device, self.link.baud, timeout=0)
        except (serial.SerialException, ValueError) as e:
            raise OSError(str(e)) from None

    def _where(self) -> str:
        return self.link.device if self.link.kind == "serial" else f"{self.link.host}:{self.link.port}"

    def fix(self) -> None:
        """Open a dropped TCP connection or serial port again (at most every ``_RECONNECT_S``)."""
        if self.link.kind not in ("tcp", "serial") or self._sock is not None or self._serial is not None:
            return
        if time.monotonic() < self._next_connect:
            return
        self._next_connect = time.monotonic() + _RECONNECT_S
        try:
            if self.link.kind == "serial":
                self._serial = self._open_serial()
            else:
                self._sock = socket.create_connection((self.link.host, self.link.port), timeout=1.0)
                self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._stream = FrameStream()
            log.info("tlog tap: autopilot link %s open again", self._where())
        except OSError as e:
            log.debug("tlog tap: reopening %s failed: %s", self._where(), e)

    def _drop(self, why: str) -> None:
        """The stream is gone (closed, unplugged): close it; :meth:`fix` opens it again."""
        log.warning("tlog tap: autopilot link %s %s", self._where(), why)
        for s in (self._sock, self._serial):
            if s is not None:
                try:
                    s.close()
                except OSError:
                    pass
        self._sock = self._serial = None
        self._stream = FrameStream()
        self._next_connect = time.monotonic() + _RECONNECT_S

    def read(self, ready) -> list[bytes]:
        """The whole frames readable on ``ready`` (one of :meth:`selectables`)."""
        if ready is self._server:
            conn, addr = self._server.accept()
            if self._sock is not None:
                self._sock.close()
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._sock, self._stream = conn, FrameStream()
            log.info("tlog tap: autopilot connected from %s:%d", *addr)
            return []
        if self.link.kind == "serial":
            if self._serial is None:
                return []
            try:
                return self._stream.feed(self._serial.read(self._serial.in_waiting or 1))
            except OSError as e:  # pyserial's SerialException: the device went away
                self._drop(f"failed: {e}")
                return []
        if self.link.kind in ("udpin", "udpout"):
            data, addr = self._sock.recvfrom(65535)
            if self.link.kind == "udpin":
                self._peer = addr  # answer whom we heard last
            return split_frames(data)
        try:
            data = self._sock.recv(65536)
        except OSError as e:
            data, why = b"", f"failed: {e}"
        else:
            why = "closed by the autopilot"
        if not data:
            self._drop(why)
            return []
        return self._stream.feed(data)

    def write(self, data: bytes) -> None:
        if self.link.kind == "serial":
            if self._serial is not None:
                try:
                    self._serial.write(data)
                except OSError as e:
                    self._drop(f"failed: {e}")
        elif self.link.kind in ("udpin", "udpout"):
            if self._peer is not None:
                self._sock.sendto(data, self._peer)
        elif self._sock is not None:
            try:
                self._sock.sendall(data)
            except OSError as e:
                self._drop(f"failed: {e}")

    def close(self) -> None:
        for s in (self._sock, self._server, self._serial):
            if s is not None:
                s.close()


class TlogTap:
    """Relay between the autopilot (``url``, see :func:`parse_link_url`) and a library on
    loopback UDP, writing a tlog and optionally signing.

    ``wall_clock`` gives the tlog timestamps (s since the epoch; injectable for tests).
    OSError if the autopilot side cannot be opened (a port in use, a missing serial device,
    a TCP port nobody listens on) or the tlog cannot be written."""

    def __init__(self, url: str, tlog_path: str | Path | None, *, signing_key: bytes | None = None,
                 wall_clock: Callable[[], float] = time.time):
        link = parse_link_url(url)
        self._signer = _Signer(signing_key) if signing_key is not None else None
        self.rejected = 0
        """Frames from the autopilot dropped for a missing or wrong signature."""
        self._wall = wall_clock
        self._autopilot = _Autopilot(link)
        self._inner = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._inner.bind(("127.0.0.1", 0))
            self._tlog = TlogWriter(tlog_path, self._wall) if tlog_path is not None else None
        except OSError:
            self._autopilot.close()
            self._inner.close()
            raise
        self._library: tuple[str, int] | None = None
        self._stop = threading.Event()
        self.unrelayed = 0
        """Frames from the autopilot before the library was heard from (logged, not relayed)."""
        self._thread = threading.Thread(target=self._run, name="tlog-tap", daemon=True)
        self._thread.start()

    @property
    def frames(self) -> int:
        """Frames written to the tlog."""
        return self._tlog.frames if self._tlog is not None else 0

    @property
    def library_url(self) -> str:
        """Where the library connects (MAVSDK form)."""
        return f"udpout://127.0.0.1:{self._inner.getsockname()[1]}"

    def _record(self, frames: list[bytes]) -> None:
        if self._tlog is not None:
            self._tlog.write_many(frames)

    def _filter(self, frames: list[bytes], to_autopilot: bool) -> bytes:
        """The bytes to relay: the frames as they came, or signed / verified with a key."""
        if self._signer is not None:
            if to_autopilot:
                frames = [self._signer.sign(f) for f in frames]
            else:
                ok = [f for f in frames if self._signer.verify(f)]
                self.rejected += len(frames) - len(ok)
                frames = ok
        self._record(frames)
        return b"".join(frames)

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self._inner, selectors.EVENT_READ, None)
        # the autopilot side by file descriptor: a port that closed under us can still be
        # unregistered by its number, where asking a closed pyserial port for it raises
        watched: list[tuple[int, object]] = []
        try:
            while not self._stop.is_set():
                self._autopilot.fix()
                now = [(s.fileno(), s) for s in self._autopilot.selectables()]
                if [o for _, o in now] != [o for _, o in watched]:  # a link came, went or came back
                    for fd, _ in watched:
                        sel.unregister(fd)
                    for fd, obj in now:
                        sel.register(fd, selectors.EVENT_READ, obj)
                    watched = now
                for key, _ in sel.select(0.2):
                    try:
                        self._relay(key.data)
                    except OSError as e:  # the far side is gone for a moment: the tlog has it anyway
                        log.debug("tlog tap: relay failed: %s", e)
        finally:
            sel.close()

    def _relay(self, autopilot_side) -> None:
        """Relay what is readable: from the autopilot (``autopilot_side``, one of its
        selectables) or, for None, from the library."""
        if autopilot_side is not None:
            data = self._filter(self._autopilot.read(autopilot_side), to_autopilot=False)
            if not data:
                return
            if self._library is None:
                self.unrelayed += 1
            else:
                self._inner.sendto(data, self._library)
            return
        data, addr = self._inner.recvfrom(65535)
        self._library = addr
        data = self._filter(split_frames(data), to_autopilot=True)
        if data:
            self._autopilot.write(data)

    def close(self) -> None:
        """Stop relaying, close both sides and the tlog (idempotent)."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._autopilot.close()
        self._inner.close()
        if self._tlog is not None:
            self._tlog.close()


class _Signer:
    """MAVLink 2 signing on behalf of a library that cannot sign (pymavlink's signing code)."""

    def __init__(self, key: bytes):
        from pymavlink.dialects.v20 import ardupilotmega as dialect

        from sprayswarm.signing import enable_signing

        if len(key) != 32:
            raise ValueError(f"signing_key: expected 32 bytes, got {len(key)}")
        self._rx = dialect.MAVLink(None)
        self._tx = dialect.MAVLink(None)
        self._plain = dialect.MAVLink(None)  # reads the library's unsigned frames
        for m in (self._rx, self._plain, self._tx):
            m.robust_parsing = True
        enable_signing(key, self._tx, self._rx)
        self.unsignable = 0
        """Library frames of a message this dialect does not know: relayed unsigned."""

    def sign(self, frame: bytes) -> bytes:
        msgs = self._plain.parse_buffer(frame) or []
        if len(msgs) != 1 or msgs[0].get_type() in ("BAD_DATA", "UNKNOWN"):
            self.unsignable += 1
            return frame
        msg = msgs[0]
        self._tx.seq = msg.get_seq()
        self._tx.srcSystem, self._tx.srcComponent = msg.get_srcSystem(), msg.get_srcComponent()
        return bytes(msg.pack(self._tx))

    def verify(self, frame: bytes) -> bool:
        msgs = self._rx.parse_buffer(frame) or []
        return len(msgs) == 1 and msgs[0].get_type() != "BAD_DATA"
