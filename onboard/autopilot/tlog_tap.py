"""A UDP tap that writes a tlog for a MAVLink library that writes none (MAVSDK).

The tap sits between the autopilot and the library and relays every datagram unchanged,
both ways. It writes each MAVLink frame it relays to a tlog in pymavlink's format (an 8-byte
big-endian timestamp in µs since the epoch, then the frame's bytes), so ``mavlogdump.py``
and MAVProxy read it. A datagram may carry several frames: each gets its own record.

The autopilot side follows the connection string:

* ``udpin:HOST:PORT``: the tap listens there (the autopilot sends to it) and answers the
  address it last heard from;
* ``udpout:HOST:PORT``: the tap sends to that address from a port of its own.

The library side is a loopback port of the tap's own; the library connects to it with
``udpout://127.0.0.1:PORT`` (:attr:`UdpTlogTap.library_url`) and is learned from its first
datagram (MAVSDK's heartbeat).

With a ``signing_key`` the tap also does MAVLink 2 signing for the library (the MAVSDK
Python binding has no signing API): every frame to the autopilot is signed (same system,
component and sequence number, a new signature), and a frame from the autopilot without a
valid signature is dropped and counted (:attr:`UdpTlogTap.rejected`), never relayed. The
tlog holds what crossed the wire: signed frames.
"""

from __future__ import annotations

import logging
import selectors
import socket
import struct
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

__all__ = ["UdpTlogTap", "split_frames", "parse_udp_url", "tap_supported"]

log = logging.getLogger(__name__)

_V2, _V1 = 0xFD, 0xFE
_SIGNED = 0x01


def split_frames(data: bytes) -> Iterator[bytes]:
    """The MAVLink 1/2 frames in ``data``, in order. Bytes before a start marker and a
    truncated frame at the end are skipped (a tlog holds whole frames only)."""
    i, n = 0, len(data)
    while i < n:
        b = data[i]
        if b == _V2 and i + 10 <= n:
            size = 10 + data[i + 1] + 2 + (13 if data[i + 2] & _SIGNED else 0)
        elif b == _V1 and i + 6 <= n:
            size = 6 + data[i + 1] + 2
        else:
            i += 1
            continue
        if i + size > n:
            return
        yield data[i:i + size]
        i += size


def parse_udp_url(url: str) -> tuple[str, str, int]:
    """``udpin:HOST:PORT`` / ``udpout:HOST:PORT`` (``://`` also accepted; ``udp:`` is
    ``udpin``) -> (mode, host, port); ValueError for anything else."""
    scheme, sep, rest = url.replace("://", ":", 1).partition(":")
    host, _, port = rest.rpartition(":")
    scheme = {"udp": "udpin"}.get(scheme, scheme)
    if not sep or scheme not in ("udpin", "udpout") or not host or not port.isdigit():
        raise ValueError(f"tlog tap: expected udpin:HOST:PORT or udpout:HOST:PORT, got {url!r}")
    return scheme, host, int(port)


def tap_supported(url: str) -> bool:
    """Whether a tap can sit on this connection string (UDP only)."""
    try:
        parse_udp_url(url)
    except ValueError:
        return False
    return True


class UdpTlogTap:
    """Relay between the autopilot (``url``) and a library on loopback, writing a tlog.

    ``wall_clock`` gives the tlog timestamps (s since the epoch; injectable for tests)."""

    def __init__(self, url: str, tlog_path: str | Path | None, *, signing_key: bytes | None = None,
                 wall_clock: Callable[[], float] = time.time):
        mode, host, port = parse_udp_url(url)
        self._signer = _Signer(signing_key) if signing_key is not None else None
        self.rejected = 0
        """Frames from the autopilot dropped for a missing or wrong signature."""
        self._listen = mode == "udpin"
        self._wall = wall_clock
        self._outer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._inner = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            if mode == "udpin":
                self._outer.bind((host, port))
                self._autopilot: tuple[str, int] | None = None
            else:
                self._outer.bind(("0.0.0.0" if host not in ("127.0.0.1", "localhost") else "127.0.0.1", 0))
                self._autopilot = (host, port)
            self._inner.bind(("127.0.0.1", 0))
            self._tlog = open(tlog_path, "wb") if tlog_path is not None else None
        except OSError:
            self._outer.close()
            self._inner.close()
            raise
        self._library: tuple[str, int] | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.frames = 0
        """Frames written to the tlog."""
        self.unrelayed = 0
        """Datagrams from the autopilot before the library was heard from (logged, not relayed)."""
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._outer, selectors.EVENT_READ, "outer")
        self._sel.register(self._inner, selectors.EVENT_READ, "inner")
        self._thread = threading.Thread(target=self._run, name="tlog-tap", daemon=True)
        self._thread.start()

    @property
    def library_url(self) -> str:
        """Where the library connects (MAVSDK form)."""
        return f"udpout://127.0.0.1:{self._inner.getsockname()[1]}"

    def _record(self, frames: list[bytes]) -> None:
        if self._tlog is None:
            return
        stamp = struct.pack(">Q", int(self._wall() * 1e6))
        with self._lock:
            if self._tlog.closed:
                return
            for frame in frames:
                self._tlog.write(stamp + frame)
                self.frames += 1

    def _filter(self, data: bytes, to_autopilot: bool) -> bytes:
        """The bytes to relay: as they came, or signed / verified with a signing key."""
        frames = list(split_frames(data))
        if self._signer is not None:
            if to_autopilot:
                frames = [self._signer.sign(f) for f in frames]
            else:
                ok = [f for f in frames if self._signer.verify(f)]
                self.rejected += len(frames) - len(ok)
                frames = ok
            data = b"".join(frames)
        self._record(frames)
        return data

    def _run(self) -> None:
        while not self._stop.is_set():
            for key, _ in self._sel.select(0.2):
                sock = key.fileobj
                try:
                    data, addr = sock.recvfrom(65535)
                except OSError:
                    continue
                data = self._filter(data, to_autopilot=key.data == "inner")
                if not data:
                    continue
                try:
                    if key.data == "outer":
                        if self._listen:
                            self._autopilot = addr  # udpin: answer whom we heard last
                        if self._library is None:
                            self.unrelayed += 1
                        else:
                            self._inner.sendto(data, self._library)
                    else:
                        self._library = addr
                        if self._autopilot is not None:
                            self._outer.sendto(data, self._autopilot)
                except OSError as e:  # the far side is gone for a moment: the tlog has it anyway
                    log.debug("tlog tap: relay failed: %s", e)

    def close(self) -> None:
        """Stop relaying, close both sockets and the tlog (idempotent)."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._sel.close()
        self._outer.close()
        self._inner.close()
        with self._lock:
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
