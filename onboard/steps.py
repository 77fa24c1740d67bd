"""An agent's mission ticks as steps, and the loop that runs every hosted agent's on one thread.

The mission loop of :class:`onboard.agent.Agent` is a generator: it yields where it has to
wait (a clock tick, its neighbours' states, its sensors' readings, its autopilot's position)
and where it has to do something that blocks (a failsafe's mode change waits for its
acknowledgement). What it yields says what it waits for; how the wait is done is the driver's
business, and the agent's code is the same under both drivers:

* :func:`run_blocking`, a lone agent on its companion computer (and ``run.host_loop =
  "threads"``): each wait blocks the agent's own thread, exactly as the loop always did;
* :class:`HostLoop`, an agent host: one thread steps every hosted agent until it waits, and
  sleeps until a message completes one of those waits or a deadline passes. A host of 32
  agents used to run 32 mission threads, each woken by its own messages, and their GIL
  hand-offs were most of the host's cost (docs/benchmark-log.md). A blocking action runs on
  the agent's own thread, which the loop hands it to, so one agent's mode change never
  holds up the others.

A wait is an object with ``attempt(wake)``: ``(True, value)`` if it is over (what it waited
for came, or its deadline passed: then the value says what is missing), else ``(False, None)``
after arranging that ``wake()`` is called (from any thread, once) when it may be over; the
arrangement and the check are one atomic step of the store it waits on, so no wake-up is
lost. ``deadline`` is in :func:`time.monotonic` seconds; ``cancel()`` undoes the
arrangement; ``block()`` is the same wait done by blocking the calling thread.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import queue
import threading
import time
from collections.abc import Callable, Generator
from typing import Any

from .logtag import SPEAKER

log = logging.getLogger(__name__)

__all__ = ["Call", "Inbox", "TickWait", "Sleep", "HostLoop", "run_blocking", "Steps", "YIELD"]

Steps = Generator[Any, Any, Any]
"""A generator of waits and :class:`Call` s; what it returns is the result of the steps."""


class Call:
    """A blocking action of the steps: run on the agent's own thread; its value (or its
    exception, thrown into the steps) is what the ``yield`` gives back."""

    __slots__ = ("fn",)

    def __init__(self, fn: Callable[[], Any]):
        self.fn = fn

    def block(self):
        return self.fn()


class Yield:
    """A step that waits for nothing but lets the host loop's other ready agents go first (a
    lone agent goes straight on): a real-time tick yields once its setpoint is out, so every
    agent of a host sends its setpoint before any of them does the rest of its tick."""

    __slots__ = ()
    deadline = 0.0

    def attempt(self, wake):
        return True, None

    def cancel(self) -> None:
        pass

    def block(self):
        return None


YIELD = Yield()


class Inbox(queue.Queue):
    """A queue whose consumer may, instead of blocking on :meth:`get`, ask to be woken by the
    next :meth:`put` (:meth:`take_or_watch`)."""

    def __init__(self) -> None:
        super().__init__()
        self._watcher: Callable[[], None] | None = None

    def _put(self, item) -> None:  # (called by put() under the queue's mutex)
        self.queue.append(item)
        w, self._watcher = self._watcher, None
        if w is not None:
            w()

    def take_or_watch(self, wake: Callable[[], None] | None) -> tuple[bool, Any]:
        """``(True, item)`` if an item is queued, else ``(False, None)`` with ``wake`` called
        by the next put."""
        with self.mutex:
            if self._qsize():
                self._watcher = None
                item = self._get()
                self.not_full.notify()
                return True, item
            self._watcher = wake
            return False, None

    def unwatch(self) -> None:
        with self.mutex:
            self._watcher = None


class TickWait:
    """The next item of an :class:`Inbox` (the agent's clock ticks), or None after ``timeout_s``."""

    __slots__ = ("inbox", "timeout_s", "deadline")

    def __init__(self, inbox: Inbox, timeout_s: float):
        self.inbox = inbox
        self.timeout_s = timeout_s
        self.deadline = time.monotonic() + timeout_s

    def attempt(self, wake):
        done, item = self.inbox.take_or_watch(wake)
        if done:
            return True, item
        if time.monotonic() >= self.deadline:
            self.inbox.unwatch()
            return True, None
        return False, None

    def cancel(self) -> None:
        self.inbox.unwatch()

    def block(self):
        try:
            return self.inbox.get(timeout=self.timeout_s)
        except queue.Empty:
            return None


class Sleep:
    """A wait for ``seconds`` to pass (a poll's pause)."""

    __slots__ = ("deadline",)

    def __init__(self, seconds: float):
        self.deadline = time.monotonic() + seconds

    def attempt(self, wake):
        return time.monotonic() >= self.deadline, None

    def cancel(self) -> None:
        pass

    def block(self):
        time.sleep(max(0.0, self.deadline - time.monotonic()))


def run_blocking(steps: Steps):
    """Run ``steps`` on this thread, each wait blocking it; returns what the steps return."""
    value: Any = None
    error: BaseException | None = None
    while True:
        try:
            item = steps.throw(error) if error is not None else steps.send(value)
        except StopIteration as stop:
            return stop.value
        error = None
        try:
            value = item.block()
        except BaseException as e:  # noqa: BLE001 - thrown into the steps, as HostLoop does
            value, error = None, e


class _Task:
    __slots__ = ("steps", "name", "wait", "value", "error", "handoff", "wake", "seq", "done", "queued")

    def __init__(self, steps: Steps, name: str, seq: int):
        self.steps = steps
        self.name = name
        self.wait: Any = None  # what it waits for now (None: ready)
        self.value: Any = None  # what the next send gives it
        self.error: BaseException | None = None  # ... or throws into it
        self.handoff: "queue.SimpleQueue[tuple[str, Any]]" = queue.SimpleQueue()  # to its own thread
        self.wake: Callable[[], None] = lambda: None
        self.seq = seq
        self.done = False
        self.queued = False  # in the loop's ready list (under its lock)


class HostLoop:
    """One thread that runs the steps of every agent of a host.

    :meth:`run` is called by each agent's own thread with its steps; it returns what they
    return (or raises what they raise) and meanwhile runs the :class:`Call` s they yield. The
    thread starts with the first :meth:`run` and ends with the last."""

    def __init__(self, name: str = "host-loop") -> None:
        self.name = name
        self._lock = threading.Lock()
        self._ready: list[_Task] = []  # woken or new, stepped on the next pass
        self._live: set[_Task] = set()
        self._evt = threading.Event()
        self._thread: threading.Thread | None = None
        self._seq = itertools.count()
        self.passes = 0
        """How many times the loop woke and stepped its ready agents (a measure of its wake-ups)."""
        self.busy_s = 0.0
        """Thread CPU seconds the loop spent stepping agents (its share of the host's GIL)."""
        self.steps = 0
        """Agent steps run (each a generator's run from one wait to the next)."""

    # -- the agents' side ------------------------------------------------------------------
    def run(self, steps: Steps, name: str = "agent"):
        task = _Task(steps, name, next(self._seq))
        task.wake = lambda: self._wake(task)
        with self._lock:
            self._live.add(task)
            self._ready.append(task)
            task.queued = True
            if self._thread is None:
                self._thread = threading.Thread(target=self._main, name=self.name, daemon=True)
                self._thread.start()
        self._evt.set()
        while True:
            kind, payload = task.handoff.get()
            if kind == "call":
                try:
                    value, error = payload(), None
                except BaseException as e:  # noqa: BLE001 - thrown into the steps
                    value, error = None, e
                with self._lock:  # (the loop reads both only once woken, under no lock: set both first)
                    task.error, task.value = error, value
                self._wake(task)
            elif kind == "done":
                return payload
            else:  # "raise"
                raise payload

    def _wake(self, task: _Task) -> None:
        with self._lock:
            if task.done or task.queued:
                return
            self._ready.append(task)
            task.queued = True
        self._evt.set()

    # -- the loop's thread -----------------------------------------------------------------
    def _main(self) -> None:
        from sprayswarm.process import profiled_call

        profiled_call(self._loop, self.name)  # (like a hosted agent's thread, when profiling)

    def _loop(self) -> None:
        timers: list[tuple[float, int, _Task, Any]] = []  # (deadline, seq, task, its wait then)
        while True:
            with self._lock:
                ready, self._ready = self._ready, []
                for task in ready:
                    task.queued = False
            self.passes += 1
            self.steps += len(ready)
            t0 = time.thread_time()
            outer = SPEAKER.set(None)
            for task in ready:  # in the order they were woken (a yielded one after the others)
                SPEAKER.set(task.name)  # what its steps log names its agent (onboard.logtag)
                try:
                    self._step(task, timers)
                except BaseException as e:  # noqa: BLE001 - a wait that failed ends its agent, not the loop
                    self._finish(task, "raise", e)
            SPEAKER.reset(outer)
            self.busy_s += time.thread_time() - t0
            if len(timers) > 64 + 8 * len(self._live):  # drop the timers of waits that are over
                timers[:] = [e for e in timers if not e[2].done and e[2].wait is e[3]]
                heapq.heapify(timers)
            with self._lock:
                if not self._live and not self._ready:  # the last agent's steps are over
                    self._thread = None
                    return
            timeout = None
            now = time.monotonic()
            while timers:
                deadline, _, task, wait = timers[0]
                if task.done or task.wait is not wait:  # that wait is over: a stale timer
                    heapq.heappop(timers)
                    continue
                if deadline <= now:
                    heapq.heappop(timers)
                    self._wake(task)
                    continue
                timeout = deadline - now
                break
            self._evt.wait(timeout)
            self._evt.clear()

    def _step(self, task: _Task, timers: list) -> None:
        wait = task.wait
        if wait is not None and not isinstance(wait, Call):
            over, value = wait.attempt(task.wake)  # woken: is it over?
            if not over:
                return
            task.value, task.error = value, None
        elif isinstance(wait, Call) and task.error is None and task.value is _PENDING:
            return  # (a stale wake-up while its own thread runs the call)
        while True:
            try:
                if task.error is not None:
                    error, task.error = task.error, None
                    item = task.steps.throw(error)
                else:
                    item = task.steps.send(task.value)
            except StopIteration as stop:
                self._finish(task, "done", stop.value)
                return
            except BaseException as e:  # noqa: BLE001 - every ending goes to the agent's thread
                self._finish(task, "raise", e)
                return
            task.value = None
            if isinstance(item, Call):
                task.wait, task.value = item, _PENDING
                task.handoff.put(("call", item.fn))
                return
            if item is YIELD:  # to the back: the next pass, after every agent ready now
                task.wait = None
                self._wake(task)
                return
            over, value = item.attempt(task.wake)
            if not over:
                task.wait = item
                heapq.heappush(timers, (item.deadline, next(self._seq), task, item))
                return
            task.value = value

    def _finish(self, task: _Task, kind: str, payload) -> None:
        if task.done:
            return
        task.done = True
        task.wait = None
        with self._lock:
            self._live.discard(task)
        task.handoff.put((kind, payload))


class _Pending:
    def __repr__(self) -> str:
        return "<pending>"


_PENDING = _Pending()
