"""The threads behind the pymavlink links of one process: one receiver, one timer.

A link used to own three threads: its receive loop, its keep-alive setpoint stream and its
GCS heartbeat. An agent host of 64 agents then ran 192 of them, each woken for a few
messages, and they spent their time handing the GIL over. Here every link of the process
shares two:

* :class:`Receiver`, one selector over every link's file descriptor. A ready link is
  read until it has nothing left, at most :data:`BURST` messages at a time so that one
  flooded link cannot starve the others (the selector is level-triggered: it comes back).
  A link's descriptor may change under it (``tcpin:`` accepts, ``tcp:`` and serial links
  reconnect inside ``recv``), so it is read again after each read and on every sweep.
* :class:`Timer`, one heap of periodic tasks. :meth:`Timer.every` returns a handle whose
  ``stop`` returns only once the task is not running and never will again, as a thread of
  its own did.

Both start with their first user and end with their last, so a process without links has
neither thread. A lone agent on its companion computer gets the same two threads that an
agent host shares; its link behaves exactly as before.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import os
import selectors
import threading
import time
from collections.abc import Callable
from typing import Any

log = logging.getLogger(__name__)

__all__ = ["BURST", "Receiver", "Timer", "TimerTask", "receiver", "timer"]

BURST = 64
"""Messages read from one ready link before the others get their turn."""
SWEEP_S = 0.25
"""How often every link's descriptor is checked for a change, and a link without one polled."""
_POLL_S = 0.01


class _Reg:
    __slots__ = ("fd_of", "on_ready", "fd", "live", "busy", "resume_at")

    def __init__(self, fd_of: Callable[[], Any], on_ready: Callable[[int], None]):
        self.fd_of = fd_of
        self.on_ready = on_ready
        self.fd: Any = None
        self.live = True
        self.busy = threading.Lock()  # held while on_ready runs
        self.resume_at = 0.0  # paused by its handler until then


class Receiver:
    """One thread that reads every registered link when its descriptor is readable.

    ``register(fd_of, on_ready)``: ``fd_of()`` is the link's current descriptor (an int,
    or None for a link that cannot be selected on: it is polled every 10 ms), and
    ``on_ready(budget)`` reads at most ``budget`` messages from it without blocking. It may
    return a pause in seconds (after a socket error, say) during which the link is not
    read. A handler that raises is logged and the thread goes on."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._regs: list[_Reg] = []
        self._polled: set[_Reg] = set()  # live, unpaused, with nothing to select on
        self._sel: selectors.BaseSelector | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._wake_w: int | None = None  # written to end the thread's select at once

    def register(self, fd_of: Callable[[], Any], on_ready: Callable[[int], None]) -> _Reg:
        reg = _Reg(fd_of, on_ready)
        with self._lock:
            if self._thread is None:
                self._sel = selectors.DefaultSelector()
                self._stop = threading.Event()
                wake_r, self._wake_w = os.pipe()
                os.set_blocking(wake_r, False)
                self._sel.register(wake_r, selectors.EVENT_READ, None)  # (data None: the wake pipe)
                self._thread = threading.Thread(target=self._run, args=(self._sel, self._stop, wake_r),
                                                name="mavlink-rx", daemon=True)
                self._thread.start()
            self._regs.append(reg)
            self._refresh(reg)
        return reg

    def unregister(self, reg: _Reg) -> None:
        """After this returns, ``reg``'s handler is not running and is not called again
        (called from the handler itself, the handler runs to its end)."""
        thread = None
        with self._lock:
            if not reg.live:
                return
            reg.live = False
        if threading.current_thread() is not self._thread:
            with reg.busy:  # a read under way ends first
                pass
        with self._lock:
            self._regs.remove(reg)
            self._forget(reg)
            wake_w = None
            if not self._regs and self._thread is not None:
                thread, self._thread, self._sel = self._thread, None, None
                wake_w, self._wake_w = self._wake_w, None
                self._stop.set()
        if wake_w is not None:
            try:  # the last link has gone: end the select now, not at its timeout (a quarter
                os.write(wake_w, b"x")  # second of every agent's exit)
            except OSError:  # the thread has already gone (and closed its end)
                pass
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=2.0)
        if wake_w is not None:
            os.close(wake_w)

    # the selector is only changed under the lock; select() itself runs outside it
    def _forget(self, reg: _Reg) -> None:
        self._polled.discard(reg)
        if reg.fd is not None and self._sel is not None:
            try:
                self._sel.unregister(reg.fd)
            except (KeyError, ValueError, OSError):
                pass
        reg.fd = None

    def _refresh(self, reg: _Reg) -> None:
        if reg.resume_at:
            if time.monotonic() < reg.resume_at:
                self._forget(reg)
                return
            reg.resume_at = 0.0
        try:
            fd = reg.fd_of()
        except Exception:  # noqa: BLE001 - a closed link: nothing to select on
            fd = None
        if fd is not None and not isinstance(fd, int):
            fd = None
        if fd == reg.fd and fd is not None:
            return
        self._forget(reg)
        if fd is not None and reg.live and self._sel is not None:
            try:
                self._sel.register(fd, selectors.EVENT_READ, reg)
                reg.fd = fd
            except (KeyError, ValueError, OSError):  # a closed or duplicate descriptor: polled
                reg.fd = None
        if reg.fd is None and reg.live:
            self._polled.add(reg)

    def _call(self, reg: _Reg) -> float:
        """Reads ``reg``; returns when it is to be read again if its handler paused it, else 0."""
        with reg.busy:
            if not reg.live:
                return 0.0
            try:
                pause = reg.on_ready(BURST)
            except Exception:  # noqa: BLE001 - one link's fault never stops the others
                log.exception("MAVLink receive handler failed")
                return 0.0
            if pause:
                reg.resume_at = time.monotonic() + float(pause)
                return reg.resume_at
            return 0.0

    def _run(self, sel: selectors.BaseSelector, stop: threading.Event, wake_r: int) -> None:
        # ``sel`` is this thread's own: once the last link has gone, a new first link gets a
        # new thread and selector, and this one must touch neither
        next_sweep = time.monotonic() + SWEEP_S
        try:
            while not stop.is_set():
                with self._lock:
                    if self._sel is not sel:
                        return
                    polled = list(self._polled)
                    selecting = len(sel.get_map()) > 1  # (beside the wake pipe)
                wait_s = _POLL_S if polled else max(0.0, min(SWEEP_S, next_sweep - time.monotonic()))
                try:
                    if selecting:
                        ready = sel.select(wait_s)
                    else:
                        ready = ()
                        stop.wait(wait_s)
                except (OSError, ValueError):  # a descriptor closed under us: sweep it out
                    ready = ()
                    next_sweep = 0.0
                for key, _ in ready:
                    reg = key.data
                    if reg is None:  # woken: stop is set
                        continue
                    resume_at = self._call(reg)
                    if resume_at:
                        next_sweep = min(next_sweep, resume_at)
                    with self._lock:
                        if reg.live and self._sel is sel:
                            self._refresh(reg)
                for reg in polled:
                    resume_at = self._call(reg)
                    if resume_at:
                        next_sweep = min(next_sweep, resume_at)
                        with self._lock:
                            if self._sel is sel:
                                self._refresh(reg)  # paused: not polled until it resumes
                now = time.monotonic()
                if now >= next_sweep:
                    next_sweep = now + SWEEP_S
                    with self._lock:
                        if self._sel is sel:
                            for reg in self._regs:
                                self._refresh(reg)
                                if reg.resume_at:
                                    next_sweep = min(next_sweep, reg.resume_at)
        finally:
            sel.close()
            os.close(wake_r)


class TimerTask:
    """A periodic task of :class:`Timer`; :meth:`stop` it to end it."""

    __slots__ = ("name", "period_s", "fn", "lock", "cancelled", "_timer")

    def __init__(self, timer: "Timer", name: str, period_s: float, fn: Callable[[], None]):
        self._timer = timer
        self.name = name
        self.period_s = float(period_s)
        self.fn = fn
        self.lock = threading.Lock()  # held while fn runs
        self.cancelled = False

    def stop(self) -> None:
        """Returns once ``fn`` is not running and never will again (called from ``fn``
        itself, it only cancels)."""
        self.cancelled = True
        if threading.current_thread() is not self._timer._thread:
            with self.lock:
                pass
        with self._timer._cond:
            self._timer._cond.notify()  # the thread ends with its last task


class Timer:
    """One thread that runs every periodic task: each first at once, then every
    ``period_s`` (a late one is not made up for by a burst). The thread starts with the
    first task and ends with the last."""

    def __init__(self) -> None:
        self._clock = time.monotonic  # (its waits are on this clock: not injectable)
        self._cond = threading.Condition()
        self._heap: list[tuple[float, int, TimerTask]] = []
        self._seq = itertools.count()
        self._thread: threading.Thread | None = None

    def every(self, name: str, period_s: float, fn: Callable[[], None]) -> TimerTask:
        if not (period_s > 0):
            raise ValueError(f"{name}: period_s must be > 0, got {period_s!r}")
        task = TimerTask(self, name, period_s, fn)
        with self._cond:
            heapq.heappush(self._heap, (self._clock(), next(self._seq), task))
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="mavlink-timer", daemon=True)
                self._thread.start()
            self._cond.notify()
        return task

    def _next_due(self) -> tuple[float, TimerTask] | None:
        """The next task to run, once it is due; None when no task is left (the thread
        then ends). Called with the condition held."""
        while True:
            while self._heap and self._heap[0][2].cancelled:
                heapq.heappop(self._heap)
            if not self._heap:
                return None
            due = self._heap[0][0]
            left = due - self._clock()
            if left <= 0:
                return due, heapq.heappop(self._heap)[2]
            self._cond.wait(min(left, 1.0))

    def _run(self) -> None:
        while True:
            with self._cond:
                got = self._next_due()
                if got is None:
                    self._thread = None
                    return
            due, task = got
            with task.lock:
                if task.cancelled:
                    continue
                try:
                    task.fn()
                except Exception:  # noqa: BLE001 - a task's fault never stops the others
                    log.exception("periodic task %s failed", task.name)
            now = self._clock()
            nxt = due + task.period_s
            if nxt < now:
                nxt = now + task.period_s
            with self._cond:
                if not task.cancelled:
                    heapq.heappush(self._heap, (nxt, next(self._seq), task))


_receiver = Receiver()
_timer = Timer()


def _reset_after_fork() -> None:  # a forked child has none of its parent's threads
    global _receiver, _timer
    _receiver, _timer = Receiver(), Timer()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_reset_after_fork)


def receiver() -> Receiver:
    """The process's :class:`Receiver`."""
    return _receiver


def timer() -> Timer:
    """The process's :class:`Timer`."""
    return _timer
