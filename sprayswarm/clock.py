"""Mission clocks, injected into every loop.

``now()`` is mission time in seconds (``t_k = k * period_s`` in lockstep).
:class:`WallClock` follows a monotonic wall clock (realtime runs);
:class:`SimClock` only moves when told (lockstep runs, where the ground
station's ClockTick drives it, and tests that jump time).

``sleep_until(t_s, timeout_s=None) -> bool`` returns True once ``now() >= t_s``,
False if ``timeout_s`` wall seconds passed first or the clock was closed.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Callable, Protocol, runtime_checkable

__all__ = ["Clock", "WallClock", "SimClock", "stack_time"]

log = logging.getLogger(__name__)


def _check_time(value: object, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or math.isnan(value):
        raise ValueError(f"{what}: expected a number of seconds, got {value!r}")
    return float(value)


def _check_timeout(timeout_s: float | None) -> float | None:
    if timeout_s is None:
        return None
    t = _check_time(timeout_s, "timeout_s")
    if t < 0:
        raise ValueError(f"timeout_s: expected >= 0 seconds or None, got {timeout_s!r}")
    return t


def stack_time(speedup: float = 1.0, time_fn: Callable[[], float] = time.monotonic) -> Callable[[], float]:
    """The stack's monotonic seconds in a real-time run: ``time_fn() * speedup``.

    With SITL started ``--speedup N`` the autopilot's seconds pass N times faster than the
    wall clock; every timer of the stack that the autopilot's timers are set against (the
    offboard proof of life, the GCS heartbeat, the control period, the link timeouts) runs on
    this clock, so the whole mission keeps its proportions at N× real time."""
    s = _check_time(speedup, "speedup")
    if not (math.isfinite(s) and s > 0):
        raise ValueError(f"speedup: expected a finite factor > 0, got {speedup!r}")
    if s == 1.0:
        return time_fn
    return lambda: time_fn() * s


@runtime_checkable
class Clock(Protocol):
    """Source of mission time (seconds)."""

    def now(self) -> float: ...

    def sleep_until(self, t_s: float, timeout_s: float | None = None) -> bool: ...


class WallClock:
    """Mission time = ``time_fn() - start`` seconds; ``start`` defaults to the moment of creation.

    ``time_fn`` must be monotonic (default ``time.monotonic``). :meth:`close`
    wakes every sleeper (they return False) so shutdown never waits on a sleep.
    """

    def __init__(self, start: float | None = None, *, time_fn: Callable[[], float] = time.monotonic) -> None:
        self._time_fn = time_fn
        self.start = time_fn() if start is None else _check_time(start, "start")
        self._closed = threading.Event()

    def now(self) -> float:
        return self._time_fn() - self.start

    def sleep_until(self, t_s: float, timeout_s: float | None = None) -> bool:
        target = _check_time(t_s, "t_s")
        timeout = _check_timeout(timeout_s)
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            remaining = target - self.now()
            if remaining <= 0:
                return True
            if self._closed.is_set():
                return False
            wait = remaining
            if deadline is not None:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                wait = min(wait, left)
            # Re-check after each wait: the OS may wake us slightly early.
            if self._closed.wait(wait):
                return self.now() >= target

    def close(self) -> None:
        self._closed.set()

    @property
    def closed(self) -> bool:
        return self._closed.is_set()


class SimClock:
    """A clock that only moves by :meth:`advance_to`; thread-safe.

    ``sleep_until(t)`` returns True at once when ``t <= now()``, otherwise waits
    on a condition until an advance reaches ``t`` (True), ``timeout_s`` wall
    seconds pass (False; ``default_timeout_s`` when not given, None = forever)
    or :meth:`close` is called (False).
    """

    def __init__(self, t0_s: float = 0.0, *, default_timeout_s: float | None = None) -> None:
        t0 = _check_time(t0_s, "t0_s")
        if math.isinf(t0):
            raise ValueError(f"t0_s: expected a finite number of seconds, got {t0_s!r}")
        self._t = t0
        self._default_timeout = _check_timeout(default_timeout_s)
        self._cond = threading.Condition()
        self._closed = False

    def now(self) -> float:
        with self._cond:
            return self._t

    def advance_to(self, t_s: float) -> None:
        """Set mission time to ``t_s`` (must not go backwards) and wake sleepers."""
        t = _check_time(t_s, "t_s")
        if math.isinf(t):
            raise ValueError(f"t_s: expected a finite number of seconds, got {t_s!r}")
        with self._cond:
            if t < self._t:
                raise ValueError(f"t_s: expected >= now ({self._t!r} s), got {t!r}; SimClock never goes back")
            self._t = t
            self._cond.notify_all()

    def advance_by(self, dt_s: float) -> float:
        """Advance by ``dt_s >= 0`` seconds; returns the new time."""
        dt = _check_time(dt_s, "dt_s")
        if dt < 0:
            raise ValueError(f"dt_s: expected >= 0 seconds, got {dt_s!r}")
        with self._cond:
            self.advance_to(self._t + dt)  # Condition's RLock is reentrant
            return self._t

    def sleep_until(self, t_s: float, timeout_s: float | None = None) -> bool:
        target = _check_time(t_s, "t_s")
        timeout = self._default_timeout if timeout_s is None else _check_timeout(timeout_s)
        with self._cond:
            return self._cond.wait_for(lambda: self._t >= target or self._closed, timeout) and self._t >= target

    def close(self) -> None:
        """Wake every sleeper; later sleeps for a future time return False at once."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        with self._cond:
            return self._closed
