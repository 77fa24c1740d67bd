"""The mission layout: what every process derives from a validated mission: the sensor layout and the key each
reading travels on, the neighbour-exchange zones, the vehicles' start positions, tanks and
local origins, the geo frame, the vehicle model and the tick count.

The ground station (``sim`` and the distributed ``run``), every onboard agent and the mock
autopilots call these, so they all see the same layout. What only the plume simulator needs
(the grid, the sources, the sensor mesh with its noise) is built in
:mod:`ground_station.scenario`; the controller's parameters are
:meth:`onboard.control.ControlParams.from_mission`, next to the controllers that take them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sprayswarm import keys
from sprayswarm.config import Mission
from sprayswarm.geo import GeoFrame
from sprayswarm.linkmodel import vehicle_origin_e7
from sprayswarm.vehicle import VehicleParams

__all__ = [
    "grid_positions",
    "sensor_positions",
    "sensor_area_m2",
    "sensor_channels",
    "channel_key",
    "ZoneGrid",
    "zone_grid",
    "MAX_ZONES_PER_SIDE",
    "geo_frame",
    "vehicle_params",
    "start_positions",
    "vehicle_origins_e7",
    "tank_capacities",
    "tick_count",
]


# ----------------------------------------------------------------------------- sensors
def grid_positions(width_m: float, height_m: float, nx: int = 29, ny: int = 29) -> np.ndarray:
    """``nx·ny`` sensor positions ``(east_m, north_m)`` evenly spaced in the open domain:
    ``x_i = (i+1)·W/(nx+1)``, ``y_j = (j+1)·H/(ny+1)``. Row ``j·nx + i`` (east fastest).
    The paper's Section 5 mesh is ``grid_positions(1, 1)``: 29 × 29 at ``x_i = i/30``."""
    for name, v in (("width_m", width_m), ("height_m", height_m)):
        if not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v) or v <= 0:
            raise ValueError(f"sensor grid {name}: expected a finite number > 0, got {v!r}")
    for name, v in (("nx", nx), ("ny", ny)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"sensor grid {name}: expected an integer >= 1, got {v!r}")
    x = (np.arange(nx) + 1) * (width_m / (nx + 1))
    y = (np.arange(ny) + 1) * (height_m / (ny + 1))
    X, Y = np.meshgrid(x, y, indexing="xy")
    return np.column_stack([X.ravel(), Y.ravel()])


def sensor_positions(m: Mission) -> np.ndarray:
    """Every sensor's ``(east_m, north_m)``, in sensor-id order: the listed positions, or the
    evenly spaced ``sensors.nx × sensors.ny`` mesh."""
    if m.sensors.positions:
        return np.asarray(m.sensors.positions, dtype=float).reshape(-1, 2)
    return grid_positions(m.domain.width_m, m.domain.height_m, m.sensors.nx, m.sensors.ny)


def sensor_area_m2(m: Mission) -> float:
    """Area each sensor stands for: the domain area shared equally among sensors."""
    return m.domain.width_m * m.domain.height_m / len(sensor_positions(m))


def sensor_channels(m: Mission) -> np.ndarray:
    """The Zenoh channel each sensor's reading travels on: its own id (``per_sensor``) or
    the tile it lies in (``tiles``: a ``tiles_x × tiles_y`` grid over the domain)."""
    pos = sensor_positions(m)
    if m.sensors.transport == "per_sensor":
        return np.arange(len(pos))
    tx = np.clip((pos[:, 0] / m.domain.width_m * m.sensors.tiles_x).astype(int), 0, m.sensors.tiles_x - 1)
    ty = np.clip((pos[:, 1] / m.domain.height_m * m.sensors.tiles_y).astype(int), 0, m.sensors.tiles_y - 1)
    return ty * m.sensors.tiles_x + tx


def channel_key(m: Mission, channel: int) -> str:
    """The key of one channel of :func:`sensor_channels`."""
    return keys.sensor(m.name, channel) if m.sensors.transport == "per_sensor" else keys.sensor_tile(m.name, channel)


# ----------------------------------------------------------------------------- zones
MAX_ZONES_PER_SIDE = 64


@dataclass(frozen=True)
class ZoneGrid:
    """A grid over the domain for the neighbour exchange: a UAV publishes its state and cell
    in the zone it is in, and subscribes to the zones within its communication range."""

    nx: int
    ny: int
    width_m: float
    height_m: float

    def index(self, xy) -> tuple[int, int]:
        x, y = float(xy[0]), float(xy[1])
        zx = min(max(int(x / self.width_m * self.nx), 0), self.nx - 1)
        zy = min(max(int(y / self.height_m * self.ny), 0), self.ny - 1)
        return zx, zy

    def chunk(self, xy) -> str:
        return keys.zone(*self.index(xy))

    def within(self, xy, radius_m: float) -> set[str]:
        """The chunks of every zone that has a point within ``radius_m`` of ``xy``."""
        x, y = float(xy[0]), float(xy[1])
        w, h = self.width_m / self.nx, self.height_m / self.ny
        out = set()
        for zy in range(self.ny):
            dy = max(zy * h - y, 0.0, y - (zy + 1) * h)
            if dy > radius_m:
                continue
            for zx in range(self.nx):
                dx = max(zx * w - x, 0.0, x - (zx + 1) * w)
                if dx * dx + dy * dy <= radius_m * radius_m:
                    out.add(keys.zone(zx, zy))
        return out


def zone_grid(m: Mission) -> ZoneGrid | None:
    """The neighbour-exchange zones: ``None`` (every UAV hears every state) when the
    communication range spans the domain or the topology is explicit; else square-ish zones
    of about half the range (at most 64 a side)."""
    diag = float(np.hypot(m.domain.width_m, m.domain.height_m))
    # an explicit topology has at least one entry (the config requires it) and couples the
    # UAVs by its matrices, not by range
    if m.control.comm_range_m >= diag or m.control.topology == "explicit":
        return None
    side = m.control.comm_range_m / 2.0
    nx = int(min(max(np.ceil(m.domain.width_m / side), 1), MAX_ZONES_PER_SIDE))
    ny = int(min(max(np.ceil(m.domain.height_m / side), 1), MAX_ZONES_PER_SIDE))
    return ZoneGrid(nx, ny, m.domain.width_m, m.domain.height_m)


# ----------------------------------------------------------------------------- vehicles
def geo_frame(m: Mission) -> GeoFrame:
    return GeoFrame.from_mission(m.geo)


def vehicle_params(m: Mission) -> VehicleParams:
    return VehicleParams.from_mission(m)


def start_positions(m: Mission) -> np.ndarray:
    return np.array([[v.start_east_m, v.start_north_m] for v in m.vehicles], dtype=float)


def vehicle_origins_e7(m: Mission) -> np.ndarray:
    """Each mock vehicle's EKF origin ``(lat_e7, lon_e7)``, shape (n, 2) int64: its start point's."""
    geo = geo_frame(m)
    return np.array([vehicle_origin_e7(geo, (v.start_east_m, v.start_north_m)) for v in m.vehicles],
                    dtype=np.int64).reshape(-1, 2)


def tank_capacities(m: Mission) -> np.ndarray:
    return np.array([v.tank_capacity for v in m.vehicles], dtype=float)


def tick_count(m: Mission) -> int:
    """Control ticks in the mission: ``floor(duration_s / period_s)`` (sim and run agree)."""
    return int(np.floor(m.run.duration_s / m.control.period_s + 1e-9))
