"""MockGroup: many mock autopilots driven by two threads instead of two each."""

from __future__ import annotations

import math
import selectors
import threading
import time

from sim_bridge.mock.autopilot import MockAutopilot

__all__ = ["MockGroup"]


class MockGroup:
    """Many mock autopilots on two threads instead of two each: one selector over every
    socket, one timer that ticks every mock. With 64 vehicles in one process that is 2
    threads instead of 128 fighting for the GIL. Each mock behaves exactly as when started
    alone (the same :meth:`MockAutopilot.receive_one` and :meth:`MockAutopilot.tick_once`)."""

    def __init__(self, mocks: list[MockAutopilot], rate_hz: float):
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz: expected a finite rate > 0, got {rate_hz!r}")
        self.mocks = list(mocks)
        self.rate_hz = float(rate_hz)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._sel: selectors.BaseSelector | None = None

    def start(self) -> "MockGroup":
        self._sel = selectors.DefaultSelector()
        for m in self.mocks:
            m.start(threads=False)
            self._sel.register(m._sock, selectors.EVENT_READ, m)
        for name, fn in (("rx", self._rx_loop), ("tick", self._tick_loop)):
            t = threading.Thread(target=fn, name=f"mocks-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def _rx_loop(self) -> None:
        sel = self._sel
        while not self._stop.is_set():
            try:
                ready = sel.select(0.05)
            except (OSError, ValueError):  # a socket closed under us: stopping
                return
            for key, _ in ready:
                key.data.receive_one()

    def _tick_loop(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            for m in self.mocks:
                m.tick_once(m._now())
            next_t += period
            self._stop.wait(max(0.0, next_t - time.monotonic()))
            if time.monotonic() - next_t > 1.0:
                next_t = time.monotonic()

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads.clear()
        if self._sel is not None:
            self._sel.close()
            self._sel = None
        for m in self.mocks:
            m.stop()
