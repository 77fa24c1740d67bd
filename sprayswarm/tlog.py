"""The one tlog writer of every process (agents, the MAVSDK tap, the mock autopilots).

A tlog is pymavlink's format: for each frame, an 8-byte big-endian timestamp in µs since the
epoch, then the frame's bytes, both directions in one file. A frame waits at most
:attr:`TlogWriter.FLUSH_S` in the buffer, so a reader, or a process killed mid-mission, sees
all but the last half second.
"""

from __future__ import annotations

import struct
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path

__all__ = ["TlogWriter"]


class TlogWriter:
    """Appends (``append=True``: a restarted agent's tlog covers both lives) or writes anew."""

    FLUSH_S = 0.5
    """Longest a written frame waits in the buffer: a process killed or hung loses at most this."""

    def __init__(self, path: str | Path, wall_clock: Callable[[], float] = time.time, *, append: bool = True):
        self._f = open(path, "ab" if append else "wb")
        self._lock = threading.Lock()
        self._wall = wall_clock
        self._flushed = time.monotonic()
        self.frames = 0
        """Frames written so far."""

    def write(self, frame: bytes) -> None:
        self.write_many((frame,))

    def write_many(self, frames: Iterable[bytes]) -> None:
        """Frames that came or went together, under one timestamp."""
        stamp = struct.pack(">Q", int(self._wall() * 1e6) & ~3)
        with self._lock:
            if self._f.closed:
                return
            for frame in frames:
                self._f.write(stamp + bytes(frame))
                self.frames += 1
            if time.monotonic() - self._flushed > self.FLUSH_S:
                self._f.flush()
                self._flushed = time.monotonic()

    def close(self) -> None:
        with self._lock:
            self._f.close()
