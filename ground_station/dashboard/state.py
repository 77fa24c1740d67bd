"""The dashboard model: a pure fold of wire messages into what the page shows.

:class:`DashboardState` holds no sockets, threads or clocks. Every method that
depends on time takes ``now_s`` (seconds on whatever monotonic base the shell
uses: wall ``time.monotonic()`` live, mission seconds in replay), so tests drive
it with a fake clock. The shell (``server.py``) guards it with a lock.

Derived views, computed in :meth:`DashboardState.snapshot`:

- the concentration heatmap, linearly interpolated from the sensor readings
  ρ(x_s, t) on a coarse grid (Delaunay barycentric weights, nearest outside the hull;
  :func:`ground_station.dashboard.heat.heat_weights`);
- the Voronoi cells V_i, via :func:`onboard.control.partition` on the same grid and on
  the sensors;
- the estimated total pollutant Σ_s ρ(x_s)·A_s (live) or the run's ``P_total`` (replay);
- the alerts: failsafe, link lost, geofence, tank empty.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from onboard.control import partition
from sprayswarm import keys, wire
from sprayswarm.config import Mission

from .heat import heat_weights

__all__ = [
    "LINK_TIMEOUT_S",
    "Alert",
    "UavView",
    "DashboardState",
    "heat_weights",
    "jsonable",
    "P_LABEL_SENSORS",
    "P_LABEL_RUN",
]

log = logging.getLogger(__name__)

LINK_TIMEOUT_S = 2.0
"""A UAV silent for longer than this (seconds) raises a ``link_lost`` alert."""

P_LABEL_SENSORS = "estimated from sensors (Σ ρ·A_s)"
P_LABEL_RUN = "P_total (run time series)"

EXPECTED: dict[str, type[wire.WireMessage]] = {
    "sensor": wire.SensorReading,
    "sensor_tile": wire.SensorBatch,
    "clock": wire.ClockTick,
    "uav_state": wire.UavState,
    "uav_cell": wire.UavCell,
    "uav_status": wire.UavStatus,
    "uav_truth": wire.VehicleTruth,
    "ready": wire.Ready,
    "events": wire.Event,
    "uav_event": wire.Event,
    "command": wire.Command,
    "config": wire.MissionConfig,
}
"""Key kind (from :func:`sprayswarm.keys.parse`) -> the only message type accepted on it."""


@dataclass(frozen=True)
class Alert:
    """One active alert. ``kind`` is ``failsafe``, ``link_lost``, ``vehicle_lost``, ``geofence`` or
    ``tank_empty``."""

    kind: str
    severity: str
    vehicle_id: int | None
    text: str

    def as_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "severity": self.severity, "vehicle_id": self.vehicle_id, "text": self.text}


@dataclass
class UavView:
    """Everything the dashboard knows about one UAV. NaN / None = not heard yet."""

    vehicle_id: int
    east_m: float = math.nan
    north_m: float = math.nan
    alt_m: float = math.nan
    vel_east_mps: float = math.nan
    vel_north_mps: float = math.nan
    mode: str | None = None
    armed: bool | None = None
    battery_pct: float = math.nan
    spray_rate: float = math.nan
    tank_left: float = math.nan
    sprayed_total: float = math.nan
    in_area: bool | None = None
    p_total: float = math.nan
    controller_mode: int | None = None
    failsafe: str = ""
    setpoint: tuple[float, float] | None = None
    autopilot_link_age_s: float = math.nan
    stage: str | None = None
    t_s: float = math.nan
    last_heard_s: float | None = None  # on the shell's now_s base
    alive: bool | None = None  # liveliness token: None unknown, True PUT, False DELETE
    event_failsafe: tuple[float, str] | None = None  # (t_s, text) from an Event
    lost: str = ""  # the ground station's vehicle_lost event text, until vehicle_rejoined
    trail: deque = field(default_factory=lambda: deque(maxlen=300))

    def link_age_s(self, now_s: float) -> float:
        return math.inf if self.last_heard_s is None else max(0.0, now_s - self.last_heard_s)


def jsonable(o: Any) -> Any:
    """Plain JSON values: NaN -> None, ±inf -> the strings ``"inf"``/``"-inf"``, numpy -> python."""
    if isinstance(o, (float, np.floating)):
        f = float(o)
        if math.isnan(f):
            return None
        if math.isinf(f):
            return "inf" if f > 0 else "-inf"
        return f
    if isinstance(o, (bool, np.bool_)):
        return bool(o)
    if isinstance(o, (int, np.integer)):
        return int(o)
    if isinstance(o, dict):
        return {str(k): jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple, deque)):
        return [jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return jsonable(o.tolist())
    return o


class DashboardState:
    """Folds sprayswarm wire messages into the dashboard model of one mission.

    ``mission`` gives the domain Ω (``width_m × height_m``), the geo origin, the vehicles
    and the sensor mesh (positions x_s and area A_s). ``heat_n`` is the side of the
    heatmap/cell grid; ``trail_len`` the number of positions kept per UAV.
    """

    def __init__(
        self,
        mission: Mission,
        *,
        link_timeout_s: float = LINK_TIMEOUT_S,
        trail_len: int = 300,
        history_len: int = 5000,
        heat_n: int = 64,
        event_alert_s: float = 10.0,
        source: str = "live",
    ) -> None:
        from sprayswarm.layout import sensor_area_m2, sensor_positions

        if not (isinstance(link_timeout_s, (int, float)) and link_timeout_s > 0):
            raise ValueError(f"link_timeout_s: expected a number > 0 (seconds), got {link_timeout_s!r}")
        if isinstance(heat_n, bool) or not isinstance(heat_n, int) or not 4 <= heat_n <= 512:
            raise ValueError(f"heat_n: expected an int in 4..512, got {heat_n!r}")
        self.mission = mission
        self.source = source
        self.link_timeout_s = float(link_timeout_s)
        self.event_alert_s = float(event_alert_s)
        self.trail_len = int(trail_len)
        self.width_m = float(mission.domain.width_m)
        self.height_m = float(mission.domain.height_m)
        self.geofence_margin_m = float(mission.control.geofence_margin_m)
        self.sensor_xy = sensor_positions(mission)
        self.sensor_area_m2 = float(sensor_area_m2(mission))
        n_s = len(self.sensor_xy)
        self.sensor_values = np.full(n_s, np.nan)
        self.sensor_tick = np.full(n_s, -1, dtype=np.int64)
        self.drops = wire.DropCounter()
        self.uavs: dict[int, UavView] = {}
        for v in mission.vehicles:
            self._uav(v.id)
        self.t_s = 0.0
        self.tick: int | None = None
        self.clock_phase: str | None = None
        self.p_label = P_LABEL_SENSORS
        self.p_t: deque = deque(maxlen=history_len)
        self.p_v: deque = deque(maxlen=history_len)
        self._tick_acc: dict[int, list[float]] = {}  # tick -> [Σ value·A, count, t_s]
        self._last_p_tick = -1
        self.events: deque = deque(maxlen=50)
        self._global_failsafe: list[tuple[float, str]] = []  # (now_s, text)
        self.heat_label = "ρ interpolated from sensor readings"
        self.static_field: np.ndarray | None = None
        self.messages = 0
        # coarse grid for the heatmap and the Voronoi cells: row = north, col = east
        self.heat_nx = self.heat_ny = heat_n
        gx = (np.arange(heat_n) + 0.5) * self.width_m / heat_n
        gy = (np.arange(heat_n) + 0.5) * self.height_m / heat_n
        X, Y = np.meshgrid(gx, gy)
        self.heat_xy = np.column_stack([X.ravel(), Y.ravel()])
        self._heat_idx, self._heat_w = heat_weights(self.sensor_xy, self.heat_xy)

    # ------------------------------------------------------------------ folding
    def _uav(self, vid: int) -> UavView:
        u = self.uavs.get(vid)
        if u is None:
            u = UavView(vid, trail=deque(maxlen=self.trail_len))
            self.uavs[vid] = u
        return u

    def _heard(self, vid: int, now_s: float, t_s: float) -> UavView:
        u = self._uav(vid)
        u.last_heard_s = now_s
        u.t_s = t_s
        return u

    def apply_sample(self, key: object, payload: object, now_s: float) -> wire.Message | None:
        """Decode one Zenoh sample of key ``key`` and fold it in; garbage is dropped and
        counted in :attr:`drops` (by wire error kind, or ``UnknownKey``). Returns the message."""
        try:
            info = keys.parse(key, self.mission.name)
        except ValueError as err:
            n = self.drops.add("UnknownKey")
            log.log(logging.WARNING if n == 1 else logging.DEBUG, "dropped sample: %s", err)
            return None
        expected = EXPECTED.get(info.kind)
        if expected is None:
            return None
        if hasattr(payload, "to_bytes"):
            payload = payload.to_bytes()
        msg = wire.decode_or_count(payload, self.drops, log, expected=expected, key=key)
        if msg is None:
            return None
        ids = getattr(msg, "vehicle_id", None), getattr(msg, "sensor_id", None)
        if info.kind.startswith("uav_") or info.kind == "ready":
            if ids[0] != info.id:
                self.drops.add("IdMismatch")
                log.debug("dropped %s on %s: vehicle_id %s", type(msg).__name__, key, ids[0])
                return None
        elif info.kind == "sensor" and ids[1] != info.id:
            self.drops.add("IdMismatch")
            return None
        elif info.kind == "sensor_tile" and msg.tile != info.id:
            self.drops.add("IdMismatch")
            return None
        self.apply_message(msg, now_s)
        return msg

    def apply_message(self, msg: wire.WireMessage, now_s: float) -> None:
        """Fold one decoded message in (``now_s`` stamps link ages)."""
        self.messages += 1
        t = getattr(msg, "t_s", None)
        if t is not None and math.isfinite(t):
            self.t_s = max(self.t_s, float(t))
        if isinstance(msg, wire.SensorReading):
            self._on_reading(msg.sensor_id, msg.value, msg.tick, msg.t_s)
        elif isinstance(msg, wire.SensorBatch):  # a tile's readings (sensors.transport = "tiles")
            for sid, value in zip(msg.sensor_ids, msg.values):
                self._on_reading(sid, value, msg.tick, msg.t_s)
        elif isinstance(msg, wire.ClockTick):
            self.tick, self.clock_phase = msg.tick, msg.phase
            if msg.phase == "sense":
                self._finalize_p(msg.tick)
            elif msg.phase in ("start", "end"):
                self.events.append({"t_s": msg.t_s, "source": "clock", "severity": "info",
                                    "kind": f"mission_{msg.phase}", "text": f"mission {msg.phase}",
                                    "vehicle_id": None})
        elif isinstance(msg, (wire.UavState, wire.VehicleTruth)):
            u = self._heard(msg.vehicle_id, now_s, msg.t_s)
            u.east_m, u.north_m, u.alt_m = msg.east_m, msg.north_m, msg.alt_m
            u.vel_east_mps, u.vel_north_mps = msg.vel_east_mps, msg.vel_north_mps
            if not u.trail or u.trail[-1] != (msg.east_m, msg.north_m):
                u.trail.append((msg.east_m, msg.north_m))
            if isinstance(msg, wire.VehicleTruth):
                u.tank_left, u.sprayed_total = msg.tank_left, msg.sprayed_total
                if not isinstance(u.mode, str):
                    u.spray_rate = msg.spray_rate
        elif isinstance(msg, wire.UavCell):
            u = self._heard(msg.vehicle_id, now_s, msg.t_s)
            u.p_total, u.in_area, u.sprayed_total = msg.p_total, msg.in_area, msg.sprayed_total
        elif isinstance(msg, wire.UavStatus):
            u = self._heard(msg.vehicle_id, now_s, msg.t_s)
            u.mode, u.armed, u.battery_pct = msg.mode, msg.armed, msg.battery_pct
            u.spray_rate, u.tank_left = msg.spray_rate, msg.tank_left
            u.setpoint = (msg.setpoint_east_m, msg.setpoint_north_m)
            u.controller_mode, u.autopilot_link_age_s = msg.controller_mode, msg.link_age_s
            u.failsafe = msg.failsafe
            if not msg.failsafe and u.event_failsafe is not None and msg.t_s > u.event_failsafe[0]:
                u.event_failsafe = None
        elif isinstance(msg, wire.Ready):
            self._heard(msg.vehicle_id, now_s, msg.t_s).stage = msg.stage
        elif isinstance(msg, wire.Event):
            self.events.append({"t_s": msg.t_s, "source": msg.source, "severity": msg.severity,
                                "kind": msg.kind, "text": msg.text, "vehicle_id": msg.vehicle_id})
            if msg.kind in ("vehicle_lost", "vehicle_rejoined") and msg.vehicle_id is not None:
                self._uav(msg.vehicle_id).lost = msg.text if msg.kind == "vehicle_lost" else ""
            if "failsafe" in msg.kind.lower():
                if msg.vehicle_id is not None:
                    self._uav(msg.vehicle_id).event_failsafe = (msg.t_s, msg.text or msg.kind)
                else:
                    self._global_failsafe.append((now_s, msg.text or msg.kind))
        elif isinstance(msg, wire.Command):
            self.events.append({"t_s": msg.t_s, "source": "command", "severity": "warning",
                                "kind": f"command_{msg.kind}", "text": msg.reason, "vehicle_id": None})

    def _on_reading(self, sid: int, value: float, tick: int, t_s: float) -> None:
        if sid >= len(self.sensor_values):
            self.drops.add("UnknownSensor")
            return
        self.sensor_values[sid] = value
        self.sensor_tick[sid] = tick
        acc = self._tick_acc.setdefault(tick, [0.0, 0, t_s])
        acc[0] += value * self.sensor_area_m2
        acc[1] += 1
        # a reading of a newer tick closes the older ones (sensor nodes without a clock)
        for k in sorted(self._tick_acc):
            if k < tick:
                self._finalize_p(k)

    def _finalize_p(self, tick: int) -> None:
        acc = self._tick_acc.pop(tick, None)
        for k in [k for k in self._tick_acc if k < tick]:
            del self._tick_acc[k]
        if acc is None or tick <= self._last_p_tick or self.p_label != P_LABEL_SENSORS:
            return
        self._last_p_tick = tick
        self.p_t.append(float(acc[2]))
        self.p_v.append(float(acc[0]))

    def set_alive(self, vehicle_id: int, alive: bool, now_s: float) -> None:
        """Liveliness of ``…/uav/<id>/alive``: PUT (True) or DELETE (False)."""
        u = self._uav(vehicle_id)
        u.alive = bool(alive)
        if alive:
            u.last_heard_s = now_s

    def apply_liveliness(self, key: object, alive: bool, now_s: float) -> None:
        """Liveliness sample on ``key``; keys outside the layout are counted as ``UnknownKey``."""
        try:
            info = keys.parse(key, self.mission.name)
        except ValueError:
            self.drops.add("UnknownKey")
            return
        if info.kind == "uav_alive":
            self.set_alive(int(info.id), alive, now_s)

    def add_p_sample(self, t_s: float, p: float, label: str = P_LABEL_RUN) -> None:
        """Append a total-pollutant sample from elsewhere (replay: ``P_total`` of the run)."""
        self.p_label = label
        self.p_t.append(float(t_s))
        self.p_v.append(float(p))

    def set_static_field(self, rho: np.ndarray, label: str) -> None:
        """A concentration field on the PDE grid, shown when no sensor has reported (replay)."""
        from ground_station.plume import Grid
        from ground_station.plume.sensors import Sampler

        rho = np.asarray(rho, float)
        grid = Grid(self.width_m, self.height_m, rho.shape[1], rho.shape[0])
        self.static_field = Sampler(grid, self.heat_xy)(rho)
        self.heat_label = label

    # ------------------------------------------------------------------ derived views
    def positions(self) -> tuple[list[int], np.ndarray]:
        """Ids and ``(n, 2)`` positions of the UAVs whose position is known."""
        ids = [vid for vid, u in sorted(self.uavs.items()) if math.isfinite(u.east_m)]
        xy = np.array([[self.uavs[v].east_m, self.uavs[v].north_m] for v in ids], float).reshape(-1, 2)
        return ids, xy

    def sensor_cells(self) -> np.ndarray:
        """Vehicle id of the Voronoi cell V_i holding each sensor (``(S,)``; -1 when no UAV known)."""
        ids, xy = self.positions()
        if not ids:
            return np.full(len(self.sensor_xy), -1)
        return np.asarray(ids)[partition(self.sensor_xy, xy)]

    def heatmap(self) -> np.ndarray | None:
        """``(heat_ny·heat_nx,)`` concentrations (row = north), or None when nothing is known."""
        v = self.sensor_values
        ok = np.isfinite(v)
        if not ok.any():
            return None if self.static_field is None else self.static_field
        if not ok.all():  # missing sensors take their nearest reporting neighbour's value
            good = np.flatnonzero(ok)
            bad = np.flatnonzero(~ok)
            from scipy.spatial import cKDTree

            v = v.copy()
            v[bad] = v[good[cKDTree(self.sensor_xy[good]).query(self.sensor_xy[bad])[1]]]
        return (v[self._heat_idx] * self._heat_w).sum(1)

    def alerts(self, now_s: float) -> list[Alert]:
        """The active alerts at ``now_s``."""
        out: list[Alert] = []
        W, H, margin = self.width_m, self.height_m, self.geofence_margin_m
        for vid, u in sorted(self.uavs.items()):
            fs = u.failsafe or (u.event_failsafe[1] if u.event_failsafe else "")
            if fs:
                out.append(Alert("failsafe", "critical", vid, f"UAV {vid}: failsafe {fs}"))
            if u.lost:
                out.append(Alert("vehicle_lost", "critical", vid, f"UAV {vid}: {u.lost}"))
            age = u.link_age_s(now_s)
            if u.alive is False:
                out.append(Alert("link_lost", "critical", vid, f"UAV {vid}: link lost (liveliness token gone)"))
            elif u.last_heard_s is not None and age > self.link_timeout_s:
                out.append(Alert("link_lost", "critical", vid, f"UAV {vid}: link lost, silent for {age:.1f} s"))
            if math.isfinite(u.east_m):
                d = min(u.east_m, W - u.east_m, u.north_m, H - u.north_m)
                if d < 0:
                    out.append(Alert("geofence", "critical", vid,
                                     f"UAV {vid}: outside the domain at ({u.east_m:.2f}, {u.north_m:.2f}) m"))
                elif d < margin:
                    out.append(Alert("geofence", "warning", vid,
                                     f"UAV {vid}: {d:.2f} m from the edge (margin {margin:g} m)"))
            if u.tank_left == 0.0:
                out.append(Alert("tank_empty", "warning", vid, f"UAV {vid}: tank empty"))
        for t0, text in self._global_failsafe:
            if now_s - t0 <= self.event_alert_s:
                out.append(Alert("failsafe", "critical", None, f"failsafe: {text}"))
        return out

    def mission_info(self) -> dict[str, Any]:
        """Static mission description for ``GET /api/mission``."""
        m = self.mission
        return jsonable({
            "name": m.name,
            "description": m.description,
            "source": self.source,
            "domain": {"width_m": self.width_m, "height_m": self.height_m},
            "origin": {"lat_deg": m.geo.origin_lat_deg, "lon_deg": m.geo.origin_lon_deg,
                       "alt_m": m.geo.origin_alt_m, "flight_alt_m": m.geo.flight_alt_m},
            "geofence_margin_m": self.geofence_margin_m,
            "link_timeout_s": self.link_timeout_s,
            "vehicles": [{"id": v.id, "flavour": v.flavour, "start_east_m": v.start_east_m,
                          "start_north_m": v.start_north_m, "tank_capacity": v.tank_capacity}
                         for v in m.vehicles],
            "sensors": {"positions": self.sensor_xy.tolist(), "area_m2": self.sensor_area_m2},
            "sources": [[s.east_m, s.north_m] for s in m.plume.sources],
            "heat": {"nx": self.heat_nx, "ny": self.heat_ny},
            "k_a": m.control.k_a,
            "r_s": m.control.r_s,
            "algorithm": m.control.algorithm,
        })

    def snapshot(self, now_s: float) -> dict[str, Any]:
        """The current view for ``GET /api/state`` (JSON-ready)."""
        ids, xy = self.positions()
        heat = self.heatmap()
        cells = None
        if ids:
            cells = np.asarray(ids)[partition(self.heat_xy, xy)].tolist()
        uavs = []
        for vid, u in sorted(self.uavs.items()):
            uavs.append({
                "id": vid, "east_m": u.east_m, "north_m": u.north_m, "alt_m": u.alt_m,
                "vel_east_mps": u.vel_east_mps, "vel_north_mps": u.vel_north_mps,
                "mode": u.mode, "armed": u.armed, "battery_pct": u.battery_pct,
                "spray_rate": u.spray_rate, "tank_left": u.tank_left, "sprayed_total": u.sprayed_total,
                "in_area": u.in_area, "p_total": u.p_total, "controller_mode": u.controller_mode,
                "failsafe": u.failsafe, "setpoint": u.setpoint, "stage": u.stage, "t_s": u.t_s,
                "link_age_s": u.link_age_s(now_s), "alive": u.alive, "trail": list(u.trail),
            })
        finite = self.sensor_values[np.isfinite(self.sensor_values)]
        return jsonable({
            "t_s": self.t_s,
            "tick": self.tick,
            "phase": self.clock_phase,
            "source": self.source,
            "messages": self.messages,
            "uavs": uavs,
            "sensors": {"values": self.sensor_values, "reporting": int(finite.size),
                        "max": float(finite.max()) if finite.size else None},
            "heatmap": None if heat is None else {"nx": self.heat_nx, "ny": self.heat_ny, "values": heat,
                                                  "max": float(np.max(heat)), "label": self.heat_label},
            "cells": None if cells is None else {"nx": self.heat_nx, "ny": self.heat_ny, "ids": cells},
            "p_history": {"label": self.p_label, "t_s": list(self.p_t), "p": list(self.p_v)},
            "alerts": [a.as_dict() for a in self.alerts(now_s)],
            "events": list(self.events)[-10:],
            "drops": self.drops.as_dict(),
            "drops_total": self.drops.total,
        })
