"""What a run's ground station receives (:class:`_Inbox`, folded under one condition variable)
and the traffic log of every sample it hears and sends (:class:`TrafficLog`)."""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path


from sprayswarm import keys, wire

from .lost import LostVehicles
from .records import LogHistogram

log = logging.getLogger("ground_station.mission_run")

TRUTH_TOL_S = 1e-9
"""A truth stamped this close below a tick's time is that tick's (the stamps are sums of periods)."""


class _Inbox:
    """Messages the ground station receives, folded under one condition variable.

    While the lockstep loop waits for the vehicles' truths (:meth:`wait_truths`), a truth
    wakes it only once the last one it waits for is in, and a status not at all: with 64
    UAVs, waking on every sample cost the loop 64 wake-ups a tick, each checking every
    vehicle, and the receive thread a GIL hand-off for each."""

    def __init__(self):
        self.cond = threading.Condition()
        self.truth: dict[int, wire.VehicleTruth] = {}
        self.cells: dict[tuple[int, int], wire.UavCell] = {}
        self.status: dict[int, wire.UavStatus] = {}
        self.ready: dict[int, set[str]] = {}
        self.events: list[wire.Event] = []
        self.state: dict[int, wire.UavState] = {}
        self.aborted: str | None = None
        self.t_s = 0.0  # mission time of the tick being run
        self.sense_wall: dict[int, float] = {}  # tick → wall time its sensor readings went out
        self.latency_s = LogHistogram()  # sensor-to-setpoint: readings out → agent's UavStatus in
        self.drops = wire.DropCounter()
        self.lost: LostVehicles | None = None
        self._behind: set[int] | None = None  # a truth wait under way: the vehicles not there yet
        self._behind_t_s = 0.0

    def put_truth(self, m: wire.VehicleTruth):
        with self.cond:
            old = self.truth.get(m.vehicle_id)
            if old is None or m.t_s >= old.t_s:
                self.truth[m.vehicle_id] = m
            behind = self._behind
            if behind is None:
                self.cond.notify_all()
            elif m.t_s >= self._behind_t_s - TRUTH_TOL_S:
                behind.discard(m.vehicle_id)
                if not behind:
                    self.cond.notify_all()

    def truths_behind(self, ids, t_s: float) -> list[int]:
        """The vehicles of ``ids`` whose newest truth is older than ``t_s`` (call holding ``cond``)."""
        return [v for v in ids if v not in self.truth or self.truth[v].t_s < t_s - TRUTH_TOL_S]

    def wait_truths(self, ids, t_s: float, timeout_s: float, check=None) -> bool:
        """Wait until every vehicle of ``ids`` has sent its truth of ``t_s`` or later, or the
        mission was aborted; False after ``timeout_s``. ``check`` runs every 0.2 s meanwhile."""
        with self.cond:
            self._behind, self._behind_t_s = set(self.truths_behind(ids, t_s)), t_s
        try:
            return self.wait(lambda: self.aborted is not None or not self._behind, timeout_s, check=check)
        finally:
            with self.cond:
                self._behind = None

    def put_command(self, m: wire.Command):
        with self.cond:
            if m.kind == "abort" and self.aborted is None:
                self.aborted = m.reason or "abort"
                log.warning("mission aborted by the operator: %s", self.aborted)
            self.cond.notify_all()

    def put_state(self, m: wire.UavState):
        with self.cond:
            self.state[m.vehicle_id] = m

    def put_status(self, m: wire.UavStatus):
        now = time.monotonic()
        with self.cond:
            self.status[m.vehicle_id] = m
            sent = self.sense_wall.get(m.tick)
            if sent is not None:
                self.latency_s.append(now - sent)
            if self._behind is None:  # (no truth wait wants it)
                self.cond.notify_all()

    def put_cell(self, m: wire.UavCell):
        with self.cond:
            self.cells[(m.vehicle_id, m.tick)] = m

    def put_ready(self, m: wire.Ready):
        with self.cond:
            self.ready.setdefault(m.vehicle_id, set()).add(m.stage)
            self.cond.notify_all()
        if m.stage in ("rejoined", "stays_out") and self.lost is not None:
            self.lost.back(m.vehicle_id, m.stage)  # (its event says the same, with the reason)

    def put_agent_ready(self, m: wire.Ready):
        """A Ready on an agent's key (``…/uav/<id>/ready``): a bridge's stage there is dropped."""
        if m.stage in keys.MOCK_STAGES:
            self._wrong_key(m, "ready")
        else:
            self.put_ready(m)

    def put_mock_ready(self, m: wire.Ready):
        """A Ready on the bridge's key (``…/uav/<id>/mock_ready``): only its own stages count."""
        if m.stage in keys.MOCK_STAGES:
            self.put_ready(m)
        else:
            self._wrong_key(m, "mock_ready")

    def _wrong_key(self, m: wire.Ready, key: str) -> None:
        n = self.drops.add("ReadyWrongKey")
        log.log(logging.WARNING if n == 1 else logging.DEBUG, "dropped Ready stage %r of vehicle %d on its %s key "
                "(ReadyWrongKey #%d): the bridge's stages come on mock_ready, the agent's on ready", m.stage,
                m.vehicle_id, key, n)

    def wait(self, pred, timeout_s: float, check=None) -> bool:
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while not pred():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self.cond.wait(min(left, 0.2))
                if check is not None:
                    self.cond.release()
                    try:
                        check()
                    finally:
                        self.cond.acquire()
        return True


class TrafficLog:
    """Every Zenoh sample under the mission, one CSV line each: wall time, key, bytes, kind,
    vehicle id. The kind comes from the key layout (no decoding: this sees every sample)."""

    KINDS = {"sensor": "SensorReading", "sensor_tile": "SensorBatch", "clock": "ClockTick", "uav_state": "UavState", "uav_cell": "UavCell",
             "uav_status": "UavStatus", "uav_truth": "VehicleTruth", "ready": "Ready", "events": "Event",
             "uav_event": "Event",
             "command": "Command", "config": "MissionConfig"}

    def __init__(self, path: Path):
        # whole lines, written with one os.write per flush: a SIGKILL can never leave half a line
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND, 0o644)
        self.lines = ["wall_s,key,bytes,kind,vehicle_id,tick\n"]
        self.closed = False
        self.lock = threading.Lock()
        self.t0 = time.monotonic()

    def __call__(self, sample) -> list[str]:
        """Log a received ``sample``; returns its key's chunks."""
        return self.log(str(sample.key_expr), len(sample.payload))

    def log(self, key: str, n: int) -> list[str]:
        """Log ``n`` bytes on ``key`` (the ground station's own publications are logged here
        as they are sent: its subscriber hears only the other processes); returns its chunks."""
        parts = key.split("/")
        vid = ""
        if len(parts) >= 5 and parts[2] == "uav":
            vid = parts[3]
            kind = self.KINDS.get("ready" if parts[4] in ("ready", "mock_ready") else f"uav_{parts[4]}", parts[4])
        elif len(parts) >= 3:
            kind = self.KINDS.get(parts[2], parts[2])
        else:
            kind = "?"
        line = f"{time.monotonic() - self.t0:.6f},{key},{n},{kind},{vid},\n"
        with self.lock:
            if not self.closed:
                self.lines.append(line)
                if len(self.lines) >= 4096:
                    self._flush_locked()
        return parts

    def _flush_locked(self) -> None:
        if self.lines and not self.closed:
            os.write(self.fd, "".join(self.lines).encode())
            self.lines = []

    def flush(self) -> None:
        """Write what was logged (the plume loop calls it every tick)."""
        with self.lock:
            self._flush_locked()

    def publisher(self, scope, key: str, lossless: bool = False) -> Callable[[bytes], None]:
        """``put`` for ``key`` on ``scope``, logged here and not echoed to the session's own
        subscriber (a local match would run that callback inside every ``put``)."""
        pub = scope.publisher(key, remote_only=True, lossless=lossless)

        def put(payload: bytes) -> None:
            pub.put(payload)
            self.log(key, len(payload))
        return put

    def close(self):
        with self.lock:
            self._flush_locked()
            if not self.closed:
                self.closed = True
                os.close(self.fd)
