"""Build the plume simulator's objects of a mission from its validated config: the grid,
the sources, the sensor mesh (with its noise and failures) and the sources' track.

Only the ground station (the one-process ``sim`` and the distributed run's plume server)
runs the plume. What every process derives from a mission (the sensor layout, the zones,
the vehicles, the geo frame) is :mod:`sprayswarm.layout`; the controller's parameters are
:meth:`onboard.control.ControlParams.from_mission`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sprayswarm.config import Mission
from sprayswarm.layout import sensor_positions

from .plume import ConstantSource, ExpSource, Grid, PulseSource, SensorMesh

__all__ = ["build_grid", "build_sources", "build_sensor_mesh", "SourceTrack"]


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


def build_sensor_mesh(m: Mission, rng: np.random.Generator) -> SensorMesh:
    pos = sensor_positions(m)
    failed = np.zeros(len(pos), dtype=bool)
    failed[list(m.sensors.failed)] = True
    if m.sensors.failed_fraction > 0:
        n_fail = int(round(m.sensors.failed_fraction * len(pos)))
        failed[rng.choice(len(pos), size=n_fail, replace=False)] = True
    return SensorMesh(pos, noise_std=m.sensors.noise_std, failed=failed, detection_limit=m.sensors.detection_limit,
                      roundoff_floor=m.sensors.roundoff_floor)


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
