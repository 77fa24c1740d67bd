"""Two helpers of an autopilot link: a periodic task on its own thread (a keep-alive
setpoint stream, the GCS heartbeat) and a tlog writer.

The tlog is pymavlink's format (an 8-byte big-endian timestamp in µs since the epoch, then
the frame's bytes, both directions), appended to, so a restarted agent's tlog covers both
lives; :mod:`onboard.autopilot.tlog_tap` writes the same format for MAVSDK.
"""

from __future__ import annotations

import logging
import struct
import threading
import time
from collections.abc import Callable
from pathlib import Path

log = logging.getLogger(__name__)

__all__ = ["Periodic", "TlogWriter"]


class Periodic:
    """Calls ``fn`` every ``period_s`` in a daemon thread until :meth:`stop`."""

    def __init__(self, name: str, period_s: float, fn: Callable[[], None]):
        self._stop = threading.Event()
        self._period = period_s
        self._fn = fn
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._fn()
            except Exception:
                log.exception("periodic task %s failed", self._thread.name)
            self._stop.wait(self._period)

    def stop(self) -> None:
        self._stop.set()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout=2.0)


class TlogWriter:
    """Telemetry log: 8-byte big-endian µs timestamp + raw frame, both directions."""

    def __init__(self, path: str | Path, wall_clock: Callable[[], float] = time.time):
        self._f = open(path, "ab")  # appended: a restarted agent's tlog covers both lives
        self._lock = threading.Lock()
        self._wall = wall_clock
        self._flushed = time.monotonic()

    FLUSH_S = 0.5
    """Longest a written frame waits in the buffer: a process killed or hung loses at most this."""

    def write(self, frame: bytes) -> None:
        usec = int(self._wall() * 1e6) & ~3
        with self._lock:
            if not self._f.closed:
                self._f.write(struct.pack(">Q", usec) + bytes(frame))
                if time.monotonic() - self._flushed > self.FLUSH_S:
                    self._f.flush()
                    self._flushed = time.monotonic()

    def close(self) -> None:
        with self._lock:
            self._f.close()
