"""Seeded faults in an agent's Zenoh receive path: drop, delay or duplicate a fraction of the
samples it receives (``[link_faults]`` of the mission, for tests and benchmarks).

:class:`SampleFaults` wraps a subscriber callback (on Zenoh samples, or on the decoded messages
an agent's bus hands it). Each sample draws once from a seeded
``numpy.random.Generator``: dropped (counted), delivered late by ``delay_s`` from one timer
thread, delivered twice, or passed on. It is inert until :meth:`SampleFaults.start` (the
mission clock's start), so pre-flight runs on a clean link.
"""

from __future__ import annotations

import heapq
import logging
import threading
import time
from collections import Counter
from collections.abc import Callable

import numpy as np

log = logging.getLogger(__name__)

__all__ = ["SampleFaults", "HeldSample", "link_faults"]


class _Payload(bytes):
    def to_bytes(self) -> bytes:
        return bytes(self)


class HeldSample:
    """A received sample kept for later delivery (key and payload copied out of Zenoh's)."""

    __slots__ = ("key_expr", "payload")

    def __init__(self, sample):
        self.key_expr = str(sample.key_expr)
        self.payload = _Payload(sample.payload.to_bytes())


class SampleFaults:
    """``drop``, ``duplicate``, ``delay``: fractions in [0, 1) of the samples; ``delay_s``: how late."""

    def __init__(self, *, drop: float = 0.0, duplicate: float = 0.0, delay: float = 0.0, delay_s: float = 0.05,
                 seed: int = 0, clock: Callable[[], float] = time.monotonic):
        for name, p in (("drop", drop), ("duplicate", duplicate), ("delay", delay)):
            if not 0.0 <= p < 1.0:
                raise ValueError(f"link_faults.zenoh_{name}: expected a fraction in [0, 1), got {p!r}")
        if drop + duplicate + delay >= 1.0:
            raise ValueError(f"link_faults: zenoh_drop + zenoh_duplicate + zenoh_delay must be < 1, got "
                             f"{drop + duplicate + delay:g}")
        self.cuts = np.cumsum([drop, duplicate, delay])
        self.delay_s = float(delay_s)
        self._rng = np.random.default_rng(seed)
        self._clock = clock
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._heap: list[tuple[float, int, Callable, HeldSample]] = []
        self._seq = 0
        self._thread: threading.Thread | None = None
        self._stopped = False
        self.active = False
        self.counts: Counter[str] = Counter()

    def start(self) -> None:
        """Faults from now on (the mission clock started)."""
        self.active = True

    def _draw(self) -> str:
        with self._lock:
            u = self._rng.random()
        i = int(np.searchsorted(self.cuts, u, side="right"))
        return ("drop", "duplicate", "delay", "pass")[i]

    def wrap(self, callback: Callable, when: Callable[[object], bool] | None = None) -> Callable:
        """``callback`` behind the faults; ``when(sample)`` (optional) picks the samples faults apply to."""
        def faulty(sample):
            if not self.active or (when is not None and not when(sample)):
                return callback(sample)
            what = self._draw()
            self.counts[what] += 1
            if what == "drop":
                return None
            if what == "delay":
                # a Zenoh sample is copied out of Zenoh's buffers; a decoded message is immutable
                self._later(callback, HeldSample(sample) if hasattr(sample, "payload") else sample)
                return None
            callback(sample)
            if what == "duplicate":
                callback(sample)
            return None
        return faulty

    def _later(self, callback: Callable, sample: HeldSample) -> None:
        with self._cond:
            if self._stopped:
                return
            self._seq += 1
            heapq.heappush(self._heap, (self._clock() + self.delay_s, self._seq, callback, sample))
            if self._thread is None:
                self._thread = threading.Thread(target=self._deliver, name="zenoh-delay", daemon=True)
                self._thread.start()
            self._cond.notify()

    def _deliver(self) -> None:
        while True:
            with self._cond:
                while not self._stopped and (not self._heap or self._heap[0][0] > self._clock()):
                    self._cond.wait(None if not self._heap else max(0.0, self._heap[0][0] - self._clock()))
                if self._stopped:
                    return
                _, _, callback, sample = heapq.heappop(self._heap)
            try:
                callback(sample)
            except Exception:  # noqa: BLE001 - a delayed sample must not kill the timer
                log.exception("delayed sample delivery failed")

    def stop(self) -> None:
        with self._cond:
            self._stopped = True
            self._heap.clear()
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=2.0)


def link_faults(mission, vehicle_id: int) -> SampleFaults | None:
    """The agent's Zenoh receive faults from ``mission.link_faults`` (None when there are none),
    seeded from ``run.seed`` and the vehicle id."""
    f = mission.link_faults
    if not (f.zenoh_drop or f.zenoh_duplicate or f.zenoh_delay):
        return None
    return SampleFaults(drop=f.zenoh_drop, duplicate=f.zenoh_duplicate, delay=f.zenoh_delay, delay_s=f.zenoh_delay_s,
                        seed=int(np.random.SeedSequence([mission.run.seed, vehicle_id, 1]).generate_state(1)[0]))
