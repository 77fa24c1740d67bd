"""What one UAV knows, and the controller run on it (no I/O).

:class:`Knowledge` folds the messages an agent received (sensor readings,
neighbours' states and cells) into arrays; :class:`Brain` runs the same
``cell_stats`` and ``CONTROLLERS[...]`` functions as ``sim`` on those arrays.
The agent process (``onboard.agent``) is only the shell that feeds it.

Ordering matters for exact agreement with ``sim``: sensors are kept in global
sensor-id order and vehicles in mission vehicle order, so the same floating-point
sums happen in the same order.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from onboard.control import CONTROLLERS, CellStats, Plan, cell_stats, in_range_of
from sprayswarm import wire
from sprayswarm.config import Mission

__all__ = ["Knowledge", "Brain", "CellResult", "PlanResult", "NeighbourWait", "ReadingsWait"]


WAIT_SLICE_S = 0.05
"""Waits re-check what they wait for at least this often (s), so a missed wake-up costs at
most this much instead of the whole timeout."""


_last_batch: tuple = (None, 0, None, None)
"""(message, sensor count, ids, values) of the last tile converted: a host hands one decoded
tile to each of its agents in turn, so each converts it once, not once an agent."""


def _batch_arrays(b: wire.SensorBatch, n_sensors: int) -> tuple[np.ndarray, np.ndarray]:
    """A tile's ids (those of this mission's sensors) and values as read-only arrays."""
    global _last_batch
    last = _last_batch  # one read: another receive thread may replace it meanwhile
    if last[0] is b and last[1] == n_sensors:
        return last[2], last[3]
    ids = np.asarray(b.sensor_ids, dtype=np.int64)
    vals = np.asarray(b.values, dtype=float)
    ok = (ids >= 0) & (ids < n_sensors)
    if not ok.all():
        ids, vals = ids[ok], vals[ok]
    ids.setflags(write=False)
    vals.setflags(write=False)
    _last_batch = (b, n_sensors, ids, vals)
    return ids, vals


class Knowledge:
    """Thread-safe store of the latest messages one agent has received.

    Receive callbacks wake a waiting tick only once what it waits for is complete, so a
    tick waiting for N messages is woken once, not N times (the GIL hand-offs were a large
    part of an agent's time)."""

    def __init__(self, n_sensors: int):
        self._lock = threading.Lock()
        self.values = np.full(n_sensors, np.nan)
        self.reading_t = np.full(n_sensors, -np.inf)
        self.reading_tick = np.full(n_sensors, -1, dtype=np.int64)
        self.states: dict[int, wire.UavState] = {}
        self.cells: dict[int, wire.UavCell] = {}
        self.state_rx_s: dict[int, float] = {}
        self.cell_rx_s: dict[int, float] = {}
        self.last_rx_s = -np.inf
        self._cond = threading.Condition(self._lock)
        self._want_readings: tuple[np.ndarray, int] | None = None  # (ids, tick) a tick waits for
        self._want: dict[str, tuple[set[int], int]] = {}  # kind -> (ids still missing, tick)
        self._wake_fn: dict[str, Callable[[], None]] = {}  # kind ('readings' too) -> a watcher's wake-up
        self.gone: set[int] = set()
        """Vehicles whose agent is gone (liveliness): never waited for, never planned with."""

    def reading(self, r: wire.SensorReading, rx_s: float) -> None:
        with self._cond:
            if 0 <= r.sensor_id < len(self.values):
                self.values[r.sensor_id] = r.value
                self.reading_t[r.sensor_id] = r.t_s
                self.reading_tick[r.sensor_id] = r.tick
            self.last_rx_s = rx_s
            self._wake_readings()

    def batch(self, b: wire.SensorBatch, rx_s: float) -> None:
        """A tile's readings (sensors.transport = "tiles")."""
        ids, vals = _batch_arrays(b, len(self.values))
        with self._cond:
            self.values[ids] = vals
            self.reading_t[ids] = b.t_s
            self.reading_tick[ids] = b.tick
            self.last_rx_s = rx_s
            self._wake_readings()

    def _wake_readings(self) -> None:
        w = self._want_readings
        if w is not None and bool(np.all(self.reading_tick[w[0]] >= w[1])):
            self._want_readings = None
            self._cond.notify_all()
            self._fire("readings")

    def watch_readings(self, ids: np.ndarray, tick: int, wake: Callable[[], None] | None) -> np.ndarray:
        """The sensors of ``ids`` without their reading of ``tick`` yet; when there are some
        and ``wake`` is given, ``wake()`` is called once they all have it (the non-blocking
        :meth:`wait_readings`, for :class:`onboard.steps.HostLoop`)."""
        with self._cond:
            missing = ids[self.reading_tick[ids] < tick]
            if missing.size and wake is not None:
                self._want_readings = (missing, tick)
                self._wake_fn["readings"] = wake
            else:
                self._unwatch("readings")
            return missing

    def watch_for(self, kind: str, ids: set[int], tick: int, wake: Callable[[], None] | None) -> set[int]:
        """The vehicles of ``ids`` without a ``kind`` message of ``tick`` or later yet; when
        there are some and ``wake`` is given, ``wake()`` is called once they have all come or
        gone (the non-blocking :meth:`wait_for`)."""
        store = self.states if kind == "state" else self.cells
        with self._cond:
            missing = {v for v in ids if v not in self.gone and (v not in store or store[v].tick < tick)}
            if missing and wake is not None:
                self._want[kind] = (set(missing), tick)
                self._wake_fn[kind] = wake
            else:
                self._unwatch(kind)
            return missing

    def unwatch(self, kind: str) -> None:
        """Undo :meth:`watch_for` / :meth:`watch_readings` (``kind`` "readings")."""
        with self._cond:
            self._unwatch(kind)

    def _fire(self, kind: str) -> None:
        """Call (once) the wake-up of the watcher of ``kind``, if there is one."""
        fn = self._wake_fn.pop(kind, None)
        if fn is not None:
            fn()

    def _unwatch(self, kind: str) -> None:
        if self._wake_fn.pop(kind, None) is not None:
            if kind == "readings":
                self._want_readings = None
            else:
                self._want.pop(kind, None)

    def wait_readings(self, ids: np.ndarray, tick: int, timeout_s: float) -> np.ndarray:
        """Block until every sensor in ``ids`` has its reading of ``tick``; returns the ids
        still missing after ``timeout_s`` (lockstep: Zenoh orders no samples across keys). A
        sensor already past ``tick`` (a rejoining agent catching up) is not waited for."""
        deadline = time.monotonic() + timeout_s
        ids = np.asarray(ids, dtype=np.int64)
        with self._cond:
            try:
                while True:
                    missing = ids[self.reading_tick[ids] < tick]
                    left = deadline - time.monotonic()
                    if missing.size == 0 or left <= 0:
                        return missing
                    self._want_readings = (missing, tick)
                    self._cond.wait(min(left, WAIT_SLICE_S))
            finally:
                self._want_readings = None

    def state(self, s: wire.UavState, rx_s: float) -> None:
        self._latest("state", self.states, self.state_rx_s, s, rx_s)

    def cell(self, c: wire.UavCell, rx_s: float) -> None:
        self._latest("cell", self.cells, self.cell_rx_s, c, rx_s)

    def _latest(self, kind: str, store: dict, rx: dict, msg, rx_s: float) -> None:
        """Keep ``msg`` if it is the newest of its vehicle, then wake a complete wait. (Every
        hosted agent runs this for every neighbour's message: it takes the plain lock, not the
        condition's Python-level wrapper.)"""
        vid, tick = msg.vehicle_id, msg.tick
        with self._lock:
            if vid in self.gone:
                return
            old = store.get(vid)
            if old is None or tick >= old.tick:
                store[vid] = msg
                rx[vid] = rx_s
            self.last_rx_s = rx_s
            w = self._want.get(kind)
            if w is not None and tick >= w[1]:
                self._wake(kind, w, vid)

    def _wake(self, kind: str, w: tuple[set[int], int], vid: int) -> None:
        w[0].discard(vid)
        if not w[0]:
            del self._want[kind]
            self._cond.notify_all()
            self._fire(kind)

    def forget(self, vid: int) -> None:
        """Vehicle ``vid``'s agent is gone: drop what it sent, and stop waiting for it."""
        with self._cond:
            self.gone.add(vid)
            self.states.pop(vid, None)
            self.cells.pop(vid, None)
            for kind, (missing, _tick) in list(self._want.items()):
                missing.discard(vid)
                if not missing:
                    del self._want[kind]
                    self._fire(kind)
            self._cond.notify_all()

    def unforget(self, vid: int) -> None:
        with self._cond:
            self.gone.discard(vid)

    def wait_for(self, kind: str, ids: set[int], tick: int, timeout_s: float) -> set[int]:
        """Block until every vehicle in ``ids`` has a ``kind`` ('state'/'cell') message of
        ``tick`` or later. Returns the ids still missing (empty on success)."""
        store = self.states if kind == "state" else self.cells
        deadline = time.monotonic() + timeout_s
        with self._cond:
            try:
                while True:
                    missing = {v for v in ids if v not in self.gone and (v not in store or store[v].tick < tick)}
                    left = deadline - time.monotonic()
                    if not missing or left <= 0:
                        return missing
                    self._want[kind] = (set(missing), tick)
                    self._cond.wait(min(left, WAIT_SLICE_S))
            finally:
                self._want.pop(kind, None)

    def neighbour_snapshot(self, kind: str) -> tuple[dict, dict[int, float]]:
        """Copies of the latest ``kind`` ('state'/'cell') messages and their receive times:
        the receive threads keep adding to the live dicts."""
        with self._lock:
            if kind == "state":
                return dict(self.states), dict(self.state_rx_s)
            return dict(self.cells), dict(self.cell_rx_s)

    def sensor_snapshot(self, tick: int | None, now_s: float, max_age_s: float) -> np.ndarray:
        """Values usable now: in lockstep exactly this tick's, else not older than max_age_s."""
        with self._lock:
            if tick is not None:
                ok = self.reading_tick == tick
            else:
                ok = (now_s - self.reading_t) <= max_age_s
            return np.where(ok, self.values, np.nan)


class NeighbourWait:
    """A tick's wait for its neighbours' ``kind`` messages (a step of :mod:`onboard.steps`);
    its value: the vehicles still missing (empty: all came)."""

    __slots__ = ("know", "kind", "ids", "tick", "timeout_s", "deadline")

    def __init__(self, know: Knowledge, kind: str, ids: set[int], tick: int, timeout_s: float):
        self.know, self.kind, self.ids, self.tick, self.timeout_s = know, kind, ids, tick, timeout_s
        self.deadline = time.monotonic() + timeout_s

    def attempt(self, wake):
        late = time.monotonic() >= self.deadline
        missing = self.know.watch_for(self.kind, self.ids, self.tick, None if late else wake)
        done = not missing or late
        return done, (missing if done else None)

    def cancel(self) -> None:
        self.know.unwatch(self.kind)

    def block(self) -> set[int]:
        return self.know.wait_for(self.kind, self.ids, self.tick, self.timeout_s)


class ReadingsWait:
    """A tick's wait for its sensors' readings (a step of :mod:`onboard.steps`); its value:
    the sensors still missing."""

    __slots__ = ("know", "ids", "tick", "timeout_s", "deadline")

    def __init__(self, know: Knowledge, ids: np.ndarray, tick: int, timeout_s: float):
        self.know, self.ids, self.tick, self.timeout_s = know, np.asarray(ids, dtype=np.int64), tick, timeout_s
        self.deadline = time.monotonic() + timeout_s

    def attempt(self, wake):
        late = time.monotonic() >= self.deadline
        missing = self.know.watch_readings(self.ids, self.tick, None if late else wake)
        done = not missing.size or late
        return done, (missing if done else None)

    def cancel(self) -> None:
        self.know.unwatch("readings")

    def block(self) -> np.ndarray:
        return self.know.wait_readings(self.ids, self.tick, self.timeout_s)


@dataclass(frozen=True)
class CellResult:
    stats_row: CellStats  # length-1 arrays for this UAV
    neighbours: tuple[int, ...]  # vehicle ids within comm range, in vehicle order


@dataclass(frozen=True)
class PlanResult:
    setpoint: np.ndarray  # (2,)
    spray_rate: float
    in_area: bool
    mode: int
    p_total: float


class Brain:
    """The controller of one UAV, on only what it received."""

    def __init__(self, mission: Mission, vehicle_id: int, sensor_xy: np.ndarray, sensor_area_m2: float, params):
        self.mission = mission
        self.vid = vehicle_id
        self.order = list(mission.vehicle_ids)
        self.index = {v: i for i, v in enumerate(self.order)}
        self.sensor_xy = np.asarray(sensor_xy, float)
        # the sensors by east coordinate, so near_sensors tests only the strip within r_s of the
        # UAV instead of the whole mesh (4,096 sensors in the 256-UAV example: 98 µs a tick)
        self._by_east = np.argsort(self.sensor_xy[:, 0], kind="stable")
        self._east_sorted = np.ascontiguousarray(self.sensor_xy[self._by_east, 0])
        self._north_by_east = np.ascontiguousarray(self.sensor_xy[self._by_east, 1])
        span = float(self._east_sorted[-1] - self._east_sorted[0]) if self._east_sorted.size else 0.0
        self._strip = 4 * params.r_s < span  # a strip 2 r_s wide holds less than half the mesh
        self.area = sensor_area_m2
        self.params = params
        self._reach = params.r_s * (1 + 1e-9) + 1e-12  # r_s with a hair of slack against round-off
        self._close = 2 * self._reach * (1 + 1e-9) + 1e-12  # beyond it no UAV can take one of those sensors
        self.plan_fn = CONTROLLERS[mission.control.algorithm]

    def _local_rows(self, own_xy, others: dict[int, np.ndarray]) -> tuple[list[int], np.ndarray]:
        ids = sorted(set(others) | {self.vid}, key=self.index.__getitem__)
        pos = np.array([own_xy if v == self.vid else others[v] for v in ids], float).reshape(-1, 2)
        return ids, pos

    def neighbours(self, own_xy, others: dict[int, np.ndarray]) -> tuple[int, ...]:
        return self._neighbour_rows(own_xy, others)[0]

    def _neighbour_rows(self, own_xy, others) -> tuple[tuple[int, ...], list[int], np.ndarray]:
        """(the neighbours' ids, then the ids and positions of this UAV and its neighbours in
        swarm order): :meth:`neighbours` and, without building the rows twice, :meth:`_local_rows`
        of those neighbours."""
        ids, pos = self._local_rows(own_xy, others)
        if len(ids) == 1:
            return (), ids, pos
        me = ids.index(self.vid)
        row = in_range_of(pos, me, self.params.comm_range_m)  # its row of the adjacency
        nbrs = tuple(ids[j] for j in np.flatnonzero(row).tolist())
        if len(nbrs) == len(ids) - 1:  # everyone in range: the rows already are these
            return nbrs, ids, pos
        row[me] = True
        return nbrs, [v for v, keep in zip(ids, row.tolist()) if keep], pos[row]

    def near_sensors(self, own_xy) -> np.ndarray:
        """The indices, ascending, of the sensors within r_s of ``own_xy`` (with a hair of
        slack against round-off): the only ones that can count toward this UAV's cell."""
        own = np.asarray(own_xy, float)
        reach = self._reach
        if not self._strip:  # the paper's r_s: the strip would be most of the mesh
            return np.flatnonzero(np.hypot(*(self.sensor_xy - own).T) <= reach)
        # a sensor outside the strip |east − own east| <= reach (plus a margin far above the
        # roundoff of the bounds) fails the test below anyway, since hypot(dx, dy) >= |dx|: the
        # same indices as testing every sensor
        margin = 1e-9 * (1.0 + abs(float(own[0])) + reach)
        east = self._east_sorted
        lo = int(np.searchsorted(east, own[0] - reach - margin, side="left"))
        hi = int(np.searchsorted(east, own[0] + reach + margin, side="right"))
        ok = np.hypot(east[lo:hi] - own[0], self._north_by_east[lo:hi] - own[1]) <= reach
        return np.sort(self._by_east[lo:hi][ok])

    def cell(self, own_xy, others: dict[int, np.ndarray], values: np.ndarray,
             near: np.ndarray | None = None) -> CellResult:
        """Phase A: this UAV's cell statistics over V_i ∩ C_i from its sensors and the
        positions of itself and its neighbours. ``near``: :meth:`near_sensors` of ``own_xy``
        when the caller has it already."""
        nbrs, ids, pos = self._neighbour_rows(own_xy, others)
        # only the sensors within r_s of this UAV can count toward its own row, so the cell
        # statistics run on those alone: the row is the same, bit for bit (each sensor's nearest
        # agent and the sums over this UAV's sensors, in sensor order, do not change)
        if near is None:
            near = self.near_sensors(own_xy)
        me = ids.index(self.vid)
        if len(ids) > 1:
            # and only the UAVs within 2 r_s can be nearer to one of those sensors than this one
            # (or tie with it): the others are left out, which changes no sensor's nearest
            # agent among the rest nor the order of the rows kept (ties still go to the lower)
            d = np.hypot(pos[:, 0] - pos[me, 0], pos[:, 1] - pos[me, 1])
            close = d <= self._close  # (twice near_sensors' radius)
            if not close.all():
                me = int(np.count_nonzero(close[:me]))
                pos = pos[close]
        area = self.area if np.ndim(self.area) == 0 else np.asarray(self.area)[near]
        stats = cell_stats(self.sensor_xy[near], np.asarray(values, float)[near], pos, self.params.r_s, area)
        return CellResult(stats_row=stats.take(slice(me, me + 1)), neighbours=nbrs)

    def plan(
        self,
        own_xy,
        own_vel,
        own: CellResult,
        own_sprayed: float,
        states: dict[int, wire.UavState],
        cells: dict[int, wire.UavCell],
        swarm_sprayed: float | None = None,
    ) -> PlanResult:
        """Phase B: the registered controller on this UAV and its neighbours' shared cells.
        ``swarm_sprayed``: this UAV's ledger bound on the swarm's total (swarm budget)."""
        nbrs = [v for v in own.neighbours if v in states and v in cells]
        ids = sorted(set(nbrs) | {self.vid}, key=self.index.__getitem__)
        n = len(ids)
        me = ids.index(self.vid)
        # one row per UAV, built in one call (a row at a time cost more than the plan itself):
        # east, north, vel east, vel north, P_total, mean ρ, centroid east, north, sprayed
        rows = [(st.east_m, st.north_m, st.vel_east_mps, st.vel_north_mps, c.p_total, c.mean_concentration,
                 c.centroid_east_m, c.centroid_north_m, c.sprayed_total)
                for st, c in ((states[v], cells[v]) for v in ids[:me] + ids[me + 1:])]
        s = own.stats_row
        rows.insert(me, (*own_xy, *own_vel, s.p_total[0], s.mean_rho[0], *s.centroid[0], own_sprayed))
        a = np.array(rows, float).reshape(n, 9)
        pos, vel, p_total, mean = a[:, 0:2], a[:, 2:4], a[:, 4], a[:, 5]
        centroid, sprayed = a[:, 6:8], a[:, 8]
        mass = p_total / self.area if self.area > 0 else np.zeros(n)
        count = np.ones(n)
        mass[me], count[me] = s.mass[0], s.count[0]
        stats = CellStats(mass=mass, p_total=p_total, mean_rho=mean, count=count, centroid=centroid)
        adj = np.ones((1, n), bool)  # its own row of the adjacency: it holds every neighbour's data
        adj[0, me] = False
        bound = None if swarm_sprayed is None else np.full(n, float(swarm_sprayed))  # only row `me` is used
        plan: Plan = self.plan_fn(self.params, np.array(ids), pos, vel, stats, adj, sprayed, swarm_sprayed=bound,
                                  rows=np.array([me], np.intp))  # its own row alone
        return PlanResult(
            setpoint=np.asarray(plan.setpoint[0], float),
            spray_rate=float(plan.spray_rate[0]),
            in_area=bool(plan.in_area[0]),
            mode=int(plan.mode[0]),
            p_total=float(p_total[me]),
        )

