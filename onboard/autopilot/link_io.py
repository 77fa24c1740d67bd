"""Two helpers of an autopilot link: a periodic task on its own thread (a keep-alive
setpoint stream, the GCS heartbeat) and the tlog writer (:class:`sprayswarm.tlog.TlogWriter`,
shared with the MAVSDK tap and the mocks; appended to, so a restarted agent's tlog covers
both lives).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

from sprayswarm.tlog import TlogWriter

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
