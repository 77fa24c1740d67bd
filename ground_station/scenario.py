"""Build the pure-core objects of a mission from its validated config.

Both the one-process ``sim`` and the distributed ground station (plume server)
and agents call these builders, so every process sees the same grid, sources,
sensor mesh, controller parameters and vehicle model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from onboard.control import ControlParams, TopologyEntry
from sprayswarm.config import Mission
from sprayswarm.geo import GeoFrame
from sprayswarm.linkmodel import vehicle_origin_xy
from sprayswarm.vehicle import VehicleParams

from .plume import ConstantSource, ExpSource, Grid, PulseSource, SensorMesh, grid_positions

__all__ = [
    "build_sources",
    "build_grid",
    "sensor_positions",
    "build_sensor_mesh",
    "control_params",
    "vehicle_params",
    "geo_frame",
    "vehicle_origins",
    "start_positions",
    "tank_capacities",
    "sensor_area_m2",
]


def build_grid(m: Mission) -> Grid:
    return Grid(m.domain.width_m, m.domain.height_m, m.plume.grid_nx, m.plume.grid_ny)


def build_sources(m: Mission) -> list:
    out = []
    for s in m.plume.sources:
        where = {"path": [tuple(p) for p in s.path]} if s.path else {"xy": (s.east_m, s.north_m)}
        if s.profile == "exp":
            out.append(ExpSource(amplitude=s.amplitude, decay_per_s=s.decay_per_s, **where))
        elif s.profile == "constant":
            out.append(ConstantSource(rate_per_s=s.amplitude, **where))
        else:
            out.append(PulseSource(rate_per_s=s.amplitude, duration_s=s.duration_s, start_s=s.start_s, **where))
    return out


def sensor_positions(m: Mission) -> np.ndarray:
    if m.sensors.positions:
        return np.asarray(m.sensors.positions, dtype=float).reshape(-1, 2)
    return grid_positions(m.domain.width_m, m.domain.height_m, m.sensors.nx, m.sensors.ny)


def sensor_area_m2(m: Mission) -> float:
    """Area each sensor stands for: the domain area shared equally among sensors."""
    return m.domain.width_m * m.domain.height_m / len(sensor_positions(m))


def build_sensor_mesh(m: Mission, rng: np.random.Generator) -> SensorMesh:
    pos = sensor_positions(m)
    failed = np.zeros(len(pos), dtype=bool)
    failed[list(m.sensors.failed)] = True
    if m.sensors.failed_fraction > 0:
        n_fail = int(round(m.sensors.failed_fraction * len(pos)))
        failed[rng.choice(len(pos), size=n_fail, replace=False)] = True
    return SensorMesh(pos, noise_std=m.sensors.noise_std, failed=failed)


def ledger_per_tick(m: Mission) -> float:
    """The most one UAV can add to its spray in a tick, for the spray ledger's bound
    (:func:`onboard.control.ledger.per_tick_bound`): the saturated rate or the pump, and at
    most a 1/n share of the swarm budget."""
    from onboard.control.ledger import per_tick_bound

    return per_tick_bound(m.spray.max_rate, m.vehicle_model.pump_max_rate, m.control.period_s, m.spray.k_s,
                          len(m.vehicles))


def control_params(m: Mission) -> ControlParams:
    c, s = m.control, m.spray
    order = tuple(m.vehicle_ids)
    explicit = tuple(
        TopologyEntry(inside=frozenset(t.inside), L1=np.asarray(t.L1, float), L2=np.asarray(t.L2, float))
        for t in c.explicit
    ) if c.topology == "explicit" else ()
    return ControlParams(
        algorithm=c.algorithm,
        dynamics=c.dynamics,
        dt_s=c.period_s,
        k_p=c.k_p,
        k_d=c.k_d,
        k_c=c.k_c,
        k_a=c.k_a,
        r_s=c.r_s,
        comm_range_m=c.comm_range_m,
        max_speed_mps=c.max_speed_mps,
        max_accel_mps2=c.max_accel_mps2,
        domain=(m.domain.width_m, m.domain.height_m),
        geofence_margin_m=c.geofence_margin_m,
        k_pr=s.k_pr,
        max_spray_rate=s.max_rate,
        budget_mode=s.budget,
        k_s=s.k_s,
        n_swarm=len(m.vehicles),
        explicit_topology=explicit,
        vehicle_order=order,
    )


def vehicle_params(m: Mission) -> VehicleParams:
    return VehicleParams.from_mission(m)


def geo_frame(m: Mission) -> GeoFrame:
    return GeoFrame(m.geo.origin_lat_deg, m.geo.origin_lon_deg, m.geo.origin_alt_m)


def tick_count(m: Mission) -> int:
    """Control ticks in the mission: ``floor(duration_s / period_s)`` (sim and run agree)."""
    return int(np.floor(m.run.duration_s / m.control.period_s + 1e-9))


def start_positions(m: Mission) -> np.ndarray:
    return np.array([[v.start_east_m, v.start_north_m] for v in m.vehicles], dtype=float)


def vehicle_origins(m: Mission) -> np.ndarray:
    """Each vehicle's local-NED origin in the mission frame (its quantized home)."""
    geo = geo_frame(m)
    return np.array([vehicle_origin_xy(geo, p) for p in start_positions(m)], dtype=float).reshape(-1, 2)


def tank_capacities(m: Mission) -> np.ndarray:
    return np.array([v.tank_capacity for v in m.vehicles], dtype=float)


@dataclass(frozen=True)
class SourceTrack:
    """Positions of the sources over time, for distance-to-source figures."""

    sources: tuple

    def nearest_distance(self, t: float, xy: np.ndarray) -> np.ndarray:
        if not self.sources:
            return np.full(len(xy), np.nan)
        pts = np.array([s.position(t) for s in self.sources], dtype=float)
        d = np.linalg.norm(xy[:, None, :] - pts[None, :, :], axis=-1)
        return d.min(axis=1)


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
    from sprayswarm import keys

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
        from sprayswarm import keys

        return keys.zone(*self.index(xy))

    def within(self, xy, radius_m: float) -> set[str]:
        """The chunks of every zone that has a point within ``radius_m`` of ``xy``."""
        from sprayswarm import keys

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
    if m.control.comm_range_m >= diag or control_params(m).explicit_topology:
        return None
    side = m.control.comm_range_m / 2.0
    nx = int(min(max(np.ceil(m.domain.width_m / side), 1), MAX_ZONES_PER_SIDE))
    ny = int(min(max(np.ceil(m.domain.height_m / side), 1), MAX_ZONES_PER_SIDE))
    return ZoneGrid(nx, ny, m.domain.width_m, m.domain.height_m)
