"""What the MAVLink wire does to values: pure encode/decode/round-trip functions.

The onboard agent encodes with these, the mock autopilot decodes with them and
the in-process ``sim`` applies the round trips, so all three see bit-identical
numbers. float32 fields are modelled with ``numpy.float32`` casts and the
1e-7° / mm fields with :class:`sprayswarm.geo.GeoFrame` rounding.

Frames:
- ``"local_ned"``: SET_POSITION_TARGET_LOCAL_NED / LOCAL_POSITION_NED, float32
  metres north/east of the vehicle's EKF origin, on the autopilot's own map
  (:mod:`sprayswarm.localframe`: PX4's and ArduPilot's differ from the mission's). The
  origin is the ``(lat_e7, lon_e7)`` of GPS_GLOBAL_ORIGIN; a mock's is its start position's
  (:func:`vehicle_origin_e7`), and both sides use the same ints.
- ``"global_int"``: SET_POSITION_TARGET_GLOBAL_INT / GLOBAL_POSITION_INT, int32 1e-7°.

Spray: ArduPilot drives a plain servo output with DO_SET_SERVO (PWM µs), PX4 a
"Peripheral via Actuator Set n" output with DO_SET_ACTUATOR (float in [−1, 1],
−1 = off, +1 = pump max rate). COMMAND_LONG params are float32.
"""

from __future__ import annotations

import functools
import struct
from typing import Callable

import numpy as np

from sprayswarm import localframe
from sprayswarm.geo import GeoFrame

__all__ = [
    "FRAMES",
    "LinkModelError",
    "vehicle_origin_xy",
    "vehicle_origin_e7",
    "encode_setpoint_local",
    "setpoint_alt_amsl",
    "setpoint_down_m",
    "decode_setpoint_local",
    "encode_setpoint_global",
    "decode_setpoint_global",
    "roundtrip_setpoint",
    "encode_velocity",
    "decode_velocity",
    "observe",
    "spray_to_pwm",
    "pwm_to_spray",
    "spray_to_actuator",
    "actuator_to_spray",
    "SPRAY_CODECS",
    "roundtrip_spray",
    "f32",
]

FRAMES = ("local_ned", "global_int")
_E7 = 1e7


class LinkModelError(ValueError):
    """Bad argument to a link-model function (unknown frame/flavour, bad range)."""


def f32(x):
    """Value(s) after a float32 field: float32 cast, returned as float64."""
    return np.asarray(x, dtype=np.float32).astype(np.float64)


def _check_frame(frame: str) -> None:
    if frame not in FRAMES:
        raise LinkModelError(f"setpoint_frame: expected one of {FRAMES}, got {frame!r}")


def vehicle_origin_xy(geo: GeoFrame, start_xy) -> np.ndarray:
    """Vehicle's home in mission xy: its quantized start point."""
    return geo.quantize_xy_global(start_xy)


def vehicle_origin_e7(geo: GeoFrame, start_xy) -> tuple[int, int]:
    """A mock vehicle's EKF origin, ``(lat_e7, lon_e7)`` as GPS_GLOBAL_ORIGIN carries it: its
    start point's."""
    lat, lon, _ = geo.to_global_int((float(start_xy[0]), float(start_xy[1])))
    return int(lat), int(lon)


# Position setpoints ----------------------------------------------------------
def _ne_from_origin(geo: GeoFrame, lf, east_m: float, north_m: float, lat0: float, lon0: float) -> tuple[float, float]:
    """Mission metres (Python floats) -> the unrounded north/east from the origin ``lat0/lon0``°."""
    lat, lon = geo.to_latlon(east_m, north_m)
    return lf.to_ne(lat0, lon0, lat, lon)


def _xy_from_origin(geo: GeoFrame, lf, north: float, east: float, lat0: float, lon0: float) -> tuple[float, float]:
    """float32 north/east (Python floats) from the origin -> mission ``(east_m, north_m)``."""
    lat, lon = lf.to_latlon(lat0, lon0, north, east)
    return geo.from_latlon(lat, lon)


def _origin_deg(origin_e7) -> tuple[float, float]:
    return float(int(origin_e7[0])) / _E7, float(int(origin_e7[1])) / _E7


def encode_setpoint_local(geo: GeoFrame, flavour: str, xy, origin_e7) -> tuple[float, float]:
    """One mission position -> ``(north, east)`` float32 values (as Python floats) from the EKF
    origin ``origin_e7`` = ``(lat_e7, lon_e7)``, on the map of the autopilot ``flavour``."""
    north, east = _ne_from_origin(geo, localframe.for_flavour(flavour), float(xy[0]), float(xy[1]),
                                  *_origin_deg(origin_e7))
    return float(np.float32(north)), float(np.float32(east))


def decode_setpoint_local(geo: GeoFrame, flavour: str, north_m, east_m, origin_e7) -> np.ndarray:
    """float32 ``(north, east)`` from the EKF origin ``origin_e7`` -> mission xy, shape (2,).
    ``ValueError`` if they name no place (:meth:`sprayswarm.localframe.AzimuthalEquidistant.to_latlon`)."""
    return np.array(_xy_from_origin(geo, localframe.for_flavour(flavour), float(np.float32(north_m)),
                                    float(np.float32(east_m)), *_origin_deg(origin_e7)))


def _local_rows(geo: GeoFrame, xy, origins_e7, flavours) -> np.ndarray:
    """:func:`decode_setpoint_local` of :func:`encode_setpoint_local`, for one position (2,) or
    each row of (n, 2): the agents' and the mocks' scalar calls, row by row, so the same bits
    (the float32 rounding, exact in IEEE arithmetic, is done for all rows at once)."""
    if flavours is None:
        raise LinkModelError("local_ned: expected each vehicle's autopilot flavour (its map), got none")
    a = np.asarray(xy, dtype=float)
    single = a.ndim == 1
    rows = a.reshape(-1, 2).tolist()
    n = len(rows)
    fls = [flavours] * n if isinstance(flavours, str) else list(flavours)
    origins = [origins_e7] * n if np.ndim(origins_e7) == 1 else list(origins_e7)
    frames = [localframe.for_flavour(f) for f in fls]
    degs = [_origin_deg(o) for o in origins]
    ne = np.array([_ne_from_origin(geo, lf, e, nn, *d) for (e, nn), lf, d in zip(rows, frames, degs)], dtype=float)
    ne32 = ne.reshape(-1, 2).astype(np.float32).astype(float).tolist()
    out = np.array([_xy_from_origin(geo, lf, nn, e, *d) for (nn, e), lf, d in zip(ne32, frames, degs)], dtype=float)
    return out[0] if single else out.reshape(-1, 2)


def encode_setpoint_global(geo: GeoFrame, xy):
    """Mission xy -> ``(lat_e7, lon_e7)`` ints."""
    lat, lon, _ = geo.to_global_int(xy)
    return lat, lon


def setpoint_alt_amsl(ref_amsl_m: float, alt_m: float) -> float:
    """A global setpoint's altitude: ``alt_m`` above the reference ``ref_amsl_m`` (AMSL: the
    take-off point or the mission origin, ``geo.alt_reference``), as the AMSL metres of
    MAV_FRAME_GLOBAL_INT (float32 on the wire). Not MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: that
    is above home, which PX4 moves in flight, and PX4 converts it to its local z as
    ``home − alt − ref`` where it should be ``ref − home − alt`` (mavlink_receiver.cpp). The
    two agree only while home and the EKF origin are at the same altitude; PX4 SIH held 2.6 m
    short of a 10 m take-off."""
    return float(np.float32(float(ref_amsl_m) + float(alt_m)))


def setpoint_down_m(ref_amsl_m: float, alt_m: float, origin_alt_mm: int) -> float:
    """A local NED setpoint's z: ``alt_m`` above the reference ``ref_amsl_m`` (AMSL, as
    :func:`setpoint_alt_amsl`), down from the EKF origin at ``origin_alt_mm`` (GPS_GLOBAL_ORIGIN's
    AMSL millimetres)."""
    return -(float(ref_amsl_m) + float(alt_m) - origin_alt_mm / 1000.0)


def decode_setpoint_global(geo: GeoFrame, lat_e7, lon_e7) -> np.ndarray:
    """``(lat_e7, lon_e7)`` -> mission xy."""
    return geo.from_global_int(lat_e7, lon_e7)


def roundtrip_setpoint(geo: GeoFrame, xy, origins_e7, frame: str, flavours=None) -> np.ndarray:
    """The setpoint the vehicle decodes when the agent sends ``xy`` in ``frame``. For
    ``"local_ned"``: each vehicle's EKF origin ``(lat_e7, lon_e7)`` (one, or one a row) and
    autopilot flavour (one, or one a row)."""
    _check_frame(frame)
    if frame == "local_ned":
        return _local_rows(geo, xy, origins_e7, flavours)
    lat, lon = encode_setpoint_global(geo, xy)
    return decode_setpoint_global(geo, lat, lon)


# Telemetry ---------------------------------------------------------------------
def encode_velocity(vel_xy) -> tuple[np.ndarray, np.ndarray]:
    """Mission velocity (east, north m/s) -> LOCAL_POSITION_NED ``(vx, vy)`` float32 (north, east)."""
    v = np.asarray(vel_xy, dtype=float)
    return v[..., 1].astype(np.float32), v[..., 0].astype(np.float32)


def decode_velocity(vx_north, vy_east) -> np.ndarray:
    """LOCAL_POSITION_NED ``(vx, vy)`` -> mission velocity (east, north), float64."""
    return np.stack([f32(vy_east), f32(vx_north)], axis=-1)


def observe(geo: GeoFrame, pos_xy, vel_xy, origins_e7, frame: str, flavours=None) -> tuple[np.ndarray, np.ndarray]:
    """``(pos seen, vel seen)`` by the agent from the vehicle's telemetry.

    Position: GLOBAL_POSITION_INT ints for ``"global_int"``, LOCAL_POSITION_NED float32 from
    the EKF origin on the autopilot's map for ``"local_ned"`` (``origins_e7`` and ``flavours``
    as :func:`roundtrip_setpoint`). Velocity: LOCAL_POSITION_NED float32. Works on (2,) or
    (n,2) arrays.
    """
    _check_frame(frame)
    if frame == "local_ned":
        pos = _local_rows(geo, pos_xy, origins_e7, flavours)
    else:
        pos = geo.quantize_xy_global(pos_xy)
    vx, vy = encode_velocity(vel_xy)
    return pos, decode_velocity(vx, vy)


# Spray -------------------------------------------------------------------------
def _check_pump(pump_max_rate: float) -> None:
    if not (np.isfinite(pump_max_rate) and pump_max_rate > 0):
        raise LinkModelError(
            f"vehicle_model.pump_max_rate: expected a finite positive rate to map onto the wire, got {pump_max_rate!r}"
        )


def _check_pwm(pwm_min: int, pwm_max: int) -> None:
    if not pwm_max > pwm_min:
        raise LinkModelError(f"spray.pwm_max_us: expected > pwm_min_us ({pwm_min}), got {pwm_max}")


def spray_to_pwm(rate, pump_max_rate: float, pwm_min: int, pwm_max: int):
    """Spray rate (units/s, clipped to ``[0, pump_max_rate]``) -> PWM µs int in ``[pwm_min, pwm_max]``,
    rounded down so that ``pwm_to_spray(spray_to_pwm(r)) <= r``."""
    if np.ndim(rate) == 0 and isinstance(rate, (float, int)) and isinstance(pump_max_rate, (float, int)) \
            and isinstance(pwm_min, int) and isinstance(pwm_max, int):  # one rate: kept, as spray_to_actuator's
        return _scalar_to_pwm(float(rate), float(pump_max_rate), pwm_min, pwm_max)
    return _to_pwm(rate, pump_max_rate, pwm_min, pwm_max)


@functools.lru_cache(maxsize=256)
def _scalar_to_pwm(rate: float, pump_max_rate: float, pwm_min: int, pwm_max: int) -> int:
    return _to_pwm(rate, pump_max_rate, pwm_min, pwm_max)


def _to_pwm(rate, pump_max_rate: float, pwm_min: int, pwm_max: int):
    _check_pump(pump_max_rate)
    _check_pwm(pwm_min, pwm_max)
    r = np.clip(np.asarray(rate, dtype=float), 0.0, pump_max_rate)
    # round down: the rate delivered never exceeds the rate asked for (budgets stay exact)
    pwm = np.floor(pwm_min + r / pump_max_rate * (pwm_max - pwm_min)).astype(np.int64)
    pwm = np.clip(pwm, pwm_min, pwm_max)
    return int(pwm) if pwm.ndim == 0 else pwm


def pwm_to_spray(pwm, pump_max_rate: float, pwm_min: int, pwm_max: int):
    """PWM µs -> spray rate (units/s) in ``[0, pump_max_rate]`` (below pwm_min = off)."""
    _check_pump(pump_max_rate)
    _check_pwm(pwm_min, pwm_max)
    p = np.asarray(pwm, dtype=float)
    r = np.clip((p - pwm_min) / (pwm_max - pwm_min), 0.0, 1.0) * pump_max_rate
    return float(r) if r.ndim == 0 else r


def spray_to_actuator(rate, pump_max_rate: float):
    """Spray rate -> DO_SET_ACTUATOR value, float32 in ``[-1, 1]`` (−1 off, +1 max)."""
    if np.ndim(rate) == 0 and isinstance(rate, (float, int)) and isinstance(pump_max_rate, (float, int)):
        # one rate: an agent converts the same one three times a tick (its command, the pump
        # check, the rate the vehicle applies), and the mock once more; the same bits, kept
        return _scalar_to_actuator(float(rate), float(pump_max_rate))
    return _to_actuator(rate, pump_max_rate)


@functools.lru_cache(maxsize=256)
def _scalar_to_actuator(rate: float, pump_max_rate: float) -> np.float32:
    return _to_actuator(rate, pump_max_rate)


def _to_actuator(rate, pump_max_rate: float):
    _check_pump(pump_max_rate)
    r = np.clip(np.asarray(rate, dtype=float), 0.0, pump_max_rate)
    a = np.clip(2.0 * r / pump_max_rate - 1.0, -1.0, 1.0).astype(np.float32)
    # float32 rounds to nearest; step down where that rounded up, so the rate delivered
    # never exceeds the rate asked for (budgets stay exact)
    over = (a.astype(float) + 1.0) * 0.5 * pump_max_rate > r
    a = np.where(over, np.nextafter(a, np.float32(-1.0)), a).astype(np.float32)
    return np.float32(a) if a.ndim == 0 else a


def actuator_to_spray(value, pump_max_rate: float):
    """DO_SET_ACTUATOR value (float32; NaN = leave unchanged is the caller's business) -> rate."""
    _check_pump(pump_max_rate)
    a = np.clip(f32(value), -1.0, 1.0)
    r = (a + 1.0) * 0.5 * pump_max_rate
    return float(r) if r.ndim == 0 else r


def _rt_pwm(rate, spray_cfg, pump_max_rate):
    pwm = spray_to_pwm(rate, pump_max_rate, spray_cfg.pwm_min_us, spray_cfg.pwm_max_us)
    return pwm_to_spray(f32(pwm), pump_max_rate, spray_cfg.pwm_min_us, spray_cfg.pwm_max_us)


def _rt_actuator(rate, spray_cfg, pump_max_rate):
    return actuator_to_spray(spray_to_actuator(rate, pump_max_rate), pump_max_rate)


SPRAY_CODECS: dict[str, Callable] = {"ardupilot": _rt_pwm, "px4": _rt_actuator}
"""Spray round trip per autopilot flavour: ``fn(rate, spray_cfg, pump_max_rate) -> rate``."""


def roundtrip_spray(rate, flavour: str, spray_cfg, pump_max_rate: float):
    """Spray rate the vehicle applies when the agent commands ``rate`` (units/s).

    ``spray_cfg`` is the mission ``spray`` section (pwm_min_us, pwm_max_us).
    An infinite pump rate cannot be put on the wire and raises :class:`LinkModelError`.
    """
    try:
        fn = SPRAY_CODECS[flavour]
    except KeyError:
        raise LinkModelError(f"flavour: expected one of {sorted(SPRAY_CODECS)}, got {flavour!r}") from None
    return fn(rate, spray_cfg, pump_max_rate)


MAV_PARAM_TYPE_REAL32 = 9


def param_to_wire(value: float, param_type: int, bytewise: bool) -> float:
    """The float PARAM_VALUE / PARAM_SET carries for ``value`` of MAV_PARAM_TYPE ``param_type``:
    an integer's bytes in it (``bytewise``, PX4) or the integer cast to a float (ArduPilot)."""
    if bytewise and param_type != MAV_PARAM_TYPE_REAL32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def param_from_wire(raw: float, param_type: int, bytewise: bool) -> float:
    """The number in a PARAM_VALUE / PARAM_SET float (the inverse of :func:`param_to_wire`)."""
    if bytewise and param_type != MAV_PARAM_TYPE_REAL32:
        return float(struct.unpack("<i", struct.pack("<f", raw))[0])
    return float(raw)
