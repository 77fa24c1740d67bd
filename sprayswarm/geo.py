"""The mission geo frame: mission metres <-> WGS84 degrees <-> MAVLink ints.

The mission frame has ``x`` = east metres and ``y`` = north metres from the
domain's south-west corner, which sits at the geo origin ``(lat0, lon0, alt0)``.
The mapping is a deterministic local tangent plane (equirectangular about the
origin, sphere radius :data:`EARTH_RADIUS_M`), exact enough over a mission
domain and, above all, identical in every process.

MAVLink carries latitude/longitude as ``int32`` in 1e-7 degrees and altitude as
``int32`` millimetres, so :meth:`GeoFrame.to_global_int` rounds to those ints.
One unit of 1e-7° is ≈1.11 cm of north (and ``cos(lat0)`` times that of east).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["EARTH_RADIUS_M", "GeoFrame", "GeoError"]

EARTH_RADIUS_M = 6378137.0
"""Sphere radius of the tangent-plane mapping (WGS84 equatorial radius), metres."""

_E7 = 1e7


class GeoError(ValueError):
    """A geo origin or coordinate is invalid."""


def _is_pair(xy) -> bool:
    """One (east, north) position: a 2-sequence of plain numbers or a (2,) float array."""
    if isinstance(xy, np.ndarray):
        return xy.shape == (2,) and xy.dtype.kind in "fi"
    return isinstance(xy, (tuple, list)) and len(xy) == 2 and all(isinstance(v, (int, float)) for v in xy)


def _xy(xy: np.ndarray | tuple[float, float]) -> tuple[np.ndarray, bool]:
    a = np.asarray(xy, dtype=float)
    if a.ndim == 1:
        if a.shape != (2,):
            raise GeoError(f"xy: expected shape (2,) or (n, 2), got {a.shape}")
        return a.reshape(1, 2), True
    if a.ndim != 2 or a.shape[1] != 2:
        raise GeoError(f"xy: expected shape (2,) or (n, 2), got {a.shape}")
    return a, False


@dataclass(frozen=True)
class GeoFrame:
    """Local tangent frame about the mission origin (the domain's SW corner).

    ``lat0_deg``/``lon0_deg`` in WGS84 degrees, ``alt0_m`` AMSL metres.
    """

    lat0_deg: float
    lon0_deg: float
    alt0_m: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lat0_deg) and -89.0 <= self.lat0_deg <= 89.0):
            raise GeoError(f"lat0_deg: expected a latitude in [-89, 89] degrees, got {self.lat0_deg!r}")
        if not (math.isfinite(self.lon0_deg) and -180.0 <= self.lon0_deg <= 180.0):
            raise GeoError(f"lon0_deg: expected a longitude in [-180, 180] degrees, got {self.lon0_deg!r}")
        if not math.isfinite(self.alt0_m):
            raise GeoError(f"alt0_m: expected a finite AMSL altitude in metres, got {self.alt0_m!r}")

    @classmethod
    def from_mission(cls, geo) -> "GeoFrame":
        """Build from a ``sprayswarm.config.Geo`` section."""
        return cls(geo.origin_lat_deg, geo.origin_lon_deg, geo.origin_alt_m)

    # Scale factors ---------------------------------------------------------
    @property
    def m_per_deg_lat(self) -> float:
        """Metres of north per degree of latitude."""
        return math.radians(1.0) * EARTH_RADIUS_M

    @property
    def m_per_deg_lon(self) -> float:
        """Metres of east per degree of longitude at the origin latitude."""
        return math.radians(1.0) * EARTH_RADIUS_M * math.cos(math.radians(self.lat0_deg))

    # Float degrees ---------------------------------------------------------
    def to_latlon(self, east_m, north_m):
        """Mission metres -> ``(lat_deg, lon_deg)`` (scalars or arrays, float64)."""
        if type(east_m) is float and type(north_m) is float:  # one position: the same operations on
            # Python floats, the same bits, a tenth of the time (the mock's every step)
            return self.lat0_deg + north_m / self.m_per_deg_lat, self.lon0_deg + east_m / self.m_per_deg_lon
        lat = self.lat0_deg + np.asarray(north_m, dtype=float) / self.m_per_deg_lat
        lon = self.lon0_deg + np.asarray(east_m, dtype=float) / self.m_per_deg_lon
        if lat.ndim == 0:
            return float(lat), float(lon)
        return lat, lon

    def from_latlon(self, lat_deg, lon_deg):
        """``(lat_deg, lon_deg)`` -> ``(east_m, north_m)`` (scalars or arrays)."""
        if type(lat_deg) is float and type(lon_deg) is float:  # one report (the agent's every one)
            return (lon_deg - self.lon0_deg) * self.m_per_deg_lon, (lat_deg - self.lat0_deg) * self.m_per_deg_lat
        north = (np.asarray(lat_deg, dtype=float) - self.lat0_deg) * self.m_per_deg_lat
        east = (np.asarray(lon_deg, dtype=float) - self.lon0_deg) * self.m_per_deg_lon
        if north.ndim == 0:
            return float(east), float(north)
        return east, north

    # MAVLink ints ------------------------------------------------------------
    def to_global_int(self, xy, alt_m=0.0):
        """Mission ``xy`` ((2,) or (n,2) east/north m) and ``alt_m`` (height above the
        origin, m) -> ``(lat_e7, lon_e7, alt_mm)`` rounded to the MAVLink ints.

        ``alt_mm`` is AMSL (``alt0_m + alt_m``) in millimetres. Scalars for a (2,)
        input, ``int64`` arrays for (n,2).
        """
        if _is_pair(xy) and isinstance(alt_m, (int, float)):
            # one position: Python floats (round() rounds half to even, as np.rint does)
            e, n, alt = float(xy[0]), float(xy[1]), float(alt_m)
            if math.isfinite(e) and math.isfinite(n) and math.isfinite(alt):
                lat, lon = self.to_latlon(e, n)
                return round(lat * _E7), round(lon * _E7), round((self.alt0_m + alt) * 1000.0)
        a, single = _xy(xy)
        lat, lon = self.to_latlon(a[:, 0], a[:, 1])
        lat_e7 = np.rint(np.asarray(lat) * _E7).astype(np.int64)
        lon_e7 = np.rint(np.asarray(lon) * _E7).astype(np.int64)
        alt_mm = np.rint((self.alt0_m + np.broadcast_to(np.asarray(alt_m, dtype=float), lat_e7.shape)) * 1000.0)
        alt_mm = alt_mm.astype(np.int64)
        if single:
            return int(lat_e7[0]), int(lon_e7[0]), int(alt_mm[0])
        return lat_e7, lon_e7, alt_mm

    def from_global_int(self, lat_e7, lon_e7) -> np.ndarray:
        """``(lat_e7, lon_e7)`` MAVLink ints -> mission xy, shape (2,) or (n,2)."""
        if isinstance(lat_e7, (int, np.integer)) and isinstance(lon_e7, (int, np.integer)):  # one report
            return np.array(self.from_latlon(float(int(lat_e7)) / _E7, float(int(lon_e7)) / _E7))
        lat = np.asarray(lat_e7, dtype=np.int64).astype(float) / _E7
        lon = np.asarray(lon_e7, dtype=np.int64).astype(float) / _E7
        east, north = self.from_latlon(lat, lon)
        out = np.stack([np.asarray(east, dtype=float), np.asarray(north, dtype=float)], axis=-1)
        return out

    def alt_from_mm(self, alt_mm) -> float:
        """AMSL millimetres -> height above the origin, metres."""
        return float(alt_mm) / 1000.0 - self.alt0_m

    def quantize_xy_global(self, xy) -> np.ndarray:
        """What survives a trip through the 1e-7° ints: ``from_global_int(to_global_int(xy))``."""
        a, single = _xy(xy)
        lat_e7, lon_e7, _ = self.to_global_int(a)
        out = self.from_global_int(lat_e7, lon_e7)
        return out[0] if single else out
