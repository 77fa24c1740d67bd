"""An autopilot's local NED frame: the map it uses between its EKF origin's ``(north_m, east_m)``
and latitude/longitude.

A ``SET_POSITION_TARGET_LOCAL_NED`` or a ``LOCAL_POSITION_NED`` means a place only through the
map the autopilot's estimator projects GPS with. The two autopilots use different ones:

- PX4 (``MapProjection``): an azimuthal equidistant projection about the EKF origin, on a sphere
  of radius 6 371 000 m. The distance from the origin and the bearing to a point are kept.
- ArduPilot (``Location::get_distance_NE``, which EKF3 projects its GPS with): an equirectangular
  map from the EKF origin, 6 378 100 m, with the longitude scaled by the cosine of the latitude
  halfway between the origin and the point.

The mission's own frame (:class:`sprayswarm.geo.GeoFrame`, 6 378 137 m about the mission's
origin) differs from PX4's by about 1.1 mm per metre from the EKF origin: 11 cm at 100 m, and
more where the EKF origin is far from the vehicle. So a local setpoint is made as the
autopilot will read it: mission metres to latitude/longitude (:class:`GeoFrame`), then the
autopilot's map (:func:`for_flavour`) to its own north/east.

Every function is plain floating point on Python floats (``math``, not numpy, whose vector
sine may differ in the last bit), so the agent, the mock autopilot and ``sim`` get the same
bits from the same calls.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["AzimuthalEquidistant", "Equirectangular", "LocalFrame", "PX4", "ARDUPILOT", "for_flavour", "origin_e7_of"]


def _wrap_rad(a: float) -> float:
    """An angle in radians, in [-π, π]."""
    return math.remainder(a, math.tau)


def _wrap_lon(lon_deg: float) -> float:
    return math.remainder(lon_deg, 360.0)


@dataclass(frozen=True)
class AzimuthalEquidistant:
    """PX4's map: distance and bearing from the origin kept, on a sphere of ``radius_m``."""

    radius_m: float

    def to_ne(self, lat0_deg: float, lon0_deg: float, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        """``(north_m, east_m)`` of ``(lat_deg, lon_deg)`` from the origin ``(lat0_deg, lon0_deg)``."""
        p0, p = math.radians(lat0_deg), math.radians(lat_deg)
        dl = _wrap_rad(math.radians(lon_deg - lon0_deg))
        sp0, cp0, sp, cp = math.sin(p0), math.cos(p0), math.sin(p), math.cos(p)
        # sin(c)·(cos, sin) of the bearing, c the angular distance
        n, e = cp0 * sp - sp0 * cp * math.cos(dl), cp * math.sin(dl)
        # c, the angular distance, from the haversine (accurate however small c is)
        h = math.sin((p - p0) / 2.0) ** 2 + cp0 * cp * math.sin(dl / 2.0) ** 2
        c = 2.0 * math.asin(math.sqrt(min(1.0, h)))
        s = math.hypot(n, e)
        k = c / s if s > 0.0 else 1.0
        return k * n * self.radius_m, k * e * self.radius_m

    def to_latlon(self, lat0_deg: float, lon0_deg: float, north_m: float, east_m: float) -> tuple[float, float]:
        """``(lat_deg, lon_deg)`` of the point ``(north_m, east_m)`` from the origin.
        ``ValueError`` if it names no place: not finite, or beyond the antipode (π·R)."""
        x, y = north_m / self.radius_m, east_m / self.radius_m
        c = math.hypot(x, y)
        if not c <= math.pi:
            raise ValueError(f"local north/east {north_m!r}/{east_m!r} m: expected a finite offset within "
                             f"{math.pi * self.radius_m:.0f} m of the EKF origin")
        if c == 0.0:
            return lat0_deg, lon0_deg
        p0 = math.radians(lat0_deg)
        sp0, cp0, sc, cc = math.sin(p0), math.cos(p0), math.sin(c), math.cos(c)
        lat = math.asin(max(-1.0, min(1.0, cc * sp0 + x * sc * cp0 / c)))
        dl = math.atan2(y * sc, c * cp0 * cc - x * sp0 * sc)
        return math.degrees(lat), _wrap_lon(lon0_deg + math.degrees(dl))

    def origin_of(self, lat_deg: float, lon_deg: float, north_m: float, east_m: float) -> tuple[float, float]:
        """The origin from which ``(lat_deg, lon_deg)`` is ``(north_m, east_m)``: the EKF origin
        from home's position and its local x/y. The reverse offset from the point is the first
        guess (it misses by the meridians' convergence, about 11 cm a kilometre east at 35°);
        each step moves the origin by what it still misses, which shrinks it about 10⁴ times."""
        lat0, lon0 = self.to_latlon(lat_deg, lon_deg, -north_m, -east_m)
        for _ in range(4):
            n, e = self.to_ne(lat0, lon0, lat_deg, lon_deg)
            lat0, lon0 = self.to_latlon(lat0, lon0, n - north_m, e - east_m)
        return lat0, lon0


def _check_on_map(lat_deg: float, north_m: float, east_m: float) -> None:
    """The equirectangular map's bounds: ``ValueError`` unless the offset is finite and the
    latitude it reaches is short of a pole."""
    if not (abs(lat_deg) < 90.0 and math.isfinite(east_m)):
        raise ValueError(f"local north/east {north_m!r}/{east_m!r} m: expected a finite offset that stays "
                         f"within ±90° of latitude")


@dataclass(frozen=True)
class Equirectangular:
    """ArduPilot's map: latitude and longitude differences scaled to metres, the longitude by the
    cosine of the latitude halfway between the origin and the point."""

    radius_m: float

    @property
    def _m_per_deg(self) -> float:
        return math.radians(1.0) * self.radius_m

    def to_ne(self, lat0_deg: float, lon0_deg: float, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        m = self._m_per_deg
        east = _wrap_lon(lon_deg - lon0_deg) * m * math.cos(math.radians((lat0_deg + lat_deg) / 2.0))
        return (lat_deg - lat0_deg) * m, east

    def to_latlon(self, lat0_deg: float, lon0_deg: float, north_m: float, east_m: float) -> tuple[float, float]:
        """As :meth:`AzimuthalEquidistant.to_latlon`: ``ValueError`` if the point is not finite
        or off the map (a latitude beyond ±90°)."""
        m = self._m_per_deg
        lat = lat0_deg + north_m / m
        _check_on_map(lat, north_m, east_m)
        return lat, _wrap_lon(lon0_deg + east_m / (m * math.cos(math.radians((lat0_deg + lat) / 2.0))))

    def origin_of(self, lat_deg: float, lon_deg: float, north_m: float, east_m: float) -> tuple[float, float]:
        m = self._m_per_deg
        lat0 = lat_deg - north_m / m
        _check_on_map(lat0, north_m, east_m)
        return lat0, _wrap_lon(lon_deg - east_m / (m * math.cos(math.radians((lat0 + lat_deg) / 2.0))))


LocalFrame = AzimuthalEquidistant | Equirectangular

PX4 = AzimuthalEquidistant(6_371_000.0)
"""PX4's ``MapProjection`` (``CONSTANTS_RADIUS_OF_EARTH``)."""
ARDUPILOT = Equirectangular(6_378_100.0)
"""ArduPilot's ``Location`` (``RADIUS_OF_EARTH``)."""

_BY_FLAVOUR = {"px4": PX4, "ardupilot": ARDUPILOT}


def for_flavour(flavour: str) -> LocalFrame:
    """The local frame of an autopilot flavour (``vehicles[].flavour``)."""
    try:
        return _BY_FLAVOUR[flavour]
    except KeyError:
        raise ValueError(f"flavour: expected one of {sorted(_BY_FLAVOUR)}, got {flavour!r}") from None


def origin_e7_of(frame: LocalFrame, lat_e7: int, lon_e7: int, north_m: float, east_m: float) -> tuple[int, int]:
    """The EKF origin, rounded to MAVLink's 1e-7° ints, from which the point ``(lat_e7,
    lon_e7)`` lies ``north_m``/``east_m`` on ``frame``'s map: the origin from HOME_POSITION's
    lat/lon and its local x/y."""
    lat, lon = frame.origin_of(lat_e7 / 1e7, lon_e7 / 1e7, north_m, east_m)
    return int(round(lat * 1e7)), int(round(lon * 1e7))
