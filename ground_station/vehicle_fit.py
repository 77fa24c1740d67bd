"""Fit ``vehicle_model`` to how a real (or SITL) vehicle answers position setpoints.

``sim`` moves each UAV with :func:`sprayswarm.vehicle.step`: a first-order response to the
setpoint with time constant ``response_time_s``, clipped to ``max_speed_mps`` and
``max_accel_mps2``. A real copter is not first order, but those three numbers can be chosen so
that ``step`` predicts its path. The evidence is the agent's own tlog of a flight: every setpoint
it sent (``SET_POSITION_TARGET_GLOBAL_INT``) and every position the vehicle reported
(``GLOBAL_POSITION_INT``). :func:`replay` drives ``step`` with the same setpoints at the same
times; :func:`fit` picks the parameters that make the replay closest to the reports
(``scipy.optimize.least_squares``, bounded). ``python -m ground_station fit-vehicle RUN_DIR``
prints the fit and the mission lines to paste.
"""

from __future__ import annotations

import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

os.environ.setdefault("MAVLINK20", "1")

from sprayswarm import linkmodel, localframe  # noqa: E402
from sprayswarm import vehicle as vmodel  # noqa: E402
from sprayswarm.config import load_mission  # noqa: E402
from sprayswarm.geo import GeoFrame  # noqa: E402

__all__ = ["Track", "read_track", "replay", "fit", "FitResult", "trajectory_gap"]


@dataclass(frozen=True)
class Track:
    """One vehicle's flight, on the vehicle's clock (``time_boot_ms`` / 1000, seconds)."""

    t_s: np.ndarray  # (m,) position report times
    pos: np.ndarray  # (m, 2) reported east_m, north_m
    sp_t_s: np.ndarray  # (k,) setpoint times, mapped onto the vehicle clock
    sp_xy: np.ndarray  # (k, 2) setpoints, mission frame


def read_track(tlog: Path, sysid: int, geo: GeoFrame, min_alt_m: float, flavour: str) -> Track:
    """The airborne part of a flight from an agent tlog: reports above ``min_alt_m`` over the
    mission origin (AMSL less ``geo.alt0_m``; not ``relative_alt``: PX4 moves its home) and the
    setpoints sent meanwhile (global, or local NED from the EKF origin the tlog shows, on the map
    of the autopilot ``flavour``: :mod:`sprayswarm.localframe`). Setpoint times (the tlog's wall clock) are put on the vehicle's
    clock by the straight line through the reports' (wall, time_boot_ms) pairs, whose slope is
    the SITL speed-up."""
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(tlog), robust_parsing=True)
    rep, sps = [], []
    origin = None  # the EKF origin (lat_e7, lon_e7), for local NED setpoints
    while (m := conn.recv_match()) is not None:
        kind, ours = m.get_type(), m.get_srcSystem() == sysid
        if kind == "GLOBAL_POSITION_INT" and ours:
            rep.append((m._timestamp, m.time_boot_ms / 1000.0, m.lat, m.lon, m.alt / 1000.0 - geo.alt0_m))
        elif kind == "GPS_GLOBAL_ORIGIN" and ours:
            origin = (m.latitude, m.longitude)
        elif kind == "HOME_POSITION" and ours and origin is None:
            origin = localframe.origin_e7_of(localframe.for_flavour(flavour), m.latitude, m.longitude, m.x, m.y)
        elif kind == "SET_POSITION_TARGET_GLOBAL_INT" and not ours:
            sps.append((m._timestamp, *geo.from_global_int(m.lat_int, m.lon_int)))
        elif kind == "SET_POSITION_TARGET_LOCAL_NED" and not ours and origin is not None:
            sps.append((m._timestamp, *linkmodel.decode_setpoint_local(geo, flavour, m.x, m.y, origin)))
    if len(rep) < 10 or not sps:
        raise ValueError(f"{tlog}: expected position reports and setpoints, got {len(rep)} and {len(sps)}")
    r = np.array(rep, dtype=float)
    back = np.flatnonzero(np.diff(r[:, 1]) < -1.0)  # (a repeated or jittered report is not a restart)
    if back.size:  # a reboot, or a lockstep mock's clock restarted with the mission: no single time axis
        i = back[0]
        raise ValueError(f"{tlog}: the vehicle's time_boot_ms goes back from {r[i, 1] * 1e3:.0f} to "
                         f"{r[i + 1, 1] * 1e3:.0f} ms; expected one flight on one clock")
    keep = np.diff(r[:, 1], prepend=-np.inf) > 0  # one report per vehicle instant
    r = r[keep]
    slope, icpt = np.polyfit(r[:, 0] - r[0, 0], r[:, 1], 1)
    up = r[:, 4] >= min_alt_m
    if up.sum() < 10:
        raise ValueError(f"{tlog}: fewer than 10 reports above {min_alt_m:g} m")
    lo, hi = np.flatnonzero(up)[[0, -1]]
    r = r[lo:hi + 1]
    s = np.array(sps, dtype=float)
    sp_t = icpt + slope * (s[:, 0] - rep[0][0])
    inside = (sp_t >= r[0, 1]) & (sp_t <= r[-1, 1])
    before = np.flatnonzero(sp_t < r[0, 1])
    idx = np.concatenate([before[-1:], np.flatnonzero(inside)])  # the setpoint in force at the start too
    return Track(t_s=r[:, 1] - r[0, 1], pos=geo.from_global_int(r[:, 2].astype(np.int64), r[:, 3].astype(np.int64)),
                 sp_t_s=np.maximum(sp_t[idx] - r[0, 1], 0.0),
                 sp_xy=s[idx, 1:3])


def replay(track: Track, params: vmodel.VehicleParams, dt_s: float = 0.05) -> np.ndarray:
    """``step`` driven by the track's setpoints from its first reported position (at rest, as a
    copter hovering at its take-off point is); the positions at the report times, (m, 2)."""
    if track.sp_xy.shape[0] == 0:
        raise ValueError("replay: the track has no setpoints")
    n = int(math.ceil(track.t_s[-1] / dt_s)) + 1
    grid = np.arange(n) * dt_s
    which = np.clip(np.searchsorted(track.sp_t_s, grid, side="right") - 1, 0, None)
    state = vmodel.VehicleState.at_rest(track.pos[0])
    out = np.empty((n, 2))
    for i in range(n):
        out[i] = state.pos[0]
        state, _ = vmodel.step(state, track.sp_xy[which[i]], np.zeros(1), dt_s, params)
    return np.column_stack([np.interp(track.t_s, grid, out[:, k]) for k in range(2)])


@dataclass(frozen=True)
class FitResult:
    max_speed_mps: float
    max_accel_mps2: float
    response_time_s: float
    rms_before_m: float
    rms_after_m: float

    def toml(self) -> str:
        return (f"[vehicle_model]\nmax_speed_mps = {self.max_speed_mps:.3g}\n"
                f"max_accel_mps2 = {self.max_accel_mps2:.3g}\nresponse_time_s = {self.response_time_s:.3g}\n")


def _rms(tracks, params) -> float:
    err = np.concatenate([np.hypot(*(replay(t, params) - t.pos).T) for t in tracks])
    return float(np.sqrt(np.mean(err ** 2)))


def fit(tracks: list[Track], start: vmodel.VehicleParams) -> FitResult:
    """Bounded least squares over (max speed, max acceleration, response time), from ``start``."""
    from scipy.optimize import least_squares

    def residuals(x):
        p = vmodel.VehicleParams(max_speed_mps=x[0], max_accel_mps2=x[1], time_constant_s=x[2])
        return np.concatenate([(replay(t, p) - t.pos).ravel() for t in tracks])

    x0 = np.array([start.max_speed_mps, start.max_accel_mps2, start.time_constant_s])
    lo, hi = np.array([0.1, 0.1, 0.05]), np.array([30.0, 30.0, 10.0])
    sol = least_squares(residuals, np.clip(x0, lo, hi), bounds=(lo, hi), diff_step=1e-2, x_scale=x0.clip(0.1))
    best = vmodel.VehicleParams(max_speed_mps=sol.x[0], max_accel_mps2=sol.x[1], time_constant_s=sol.x[2])
    return FitResult(float(sol.x[0]), float(sol.x[1]), float(sol.x[2]), _rms(tracks, start), _rms(tracks, best))


def trajectory_gap(run_a: Path, run_b: Path) -> dict:
    """Two runs of one mission (say ``sim`` and a SITL ``run``): the RMS distance between the
    UAVs' paths over the common time, P_final of each and the spray totals of each."""
    from .outputs import load_run

    a, b = load_run(Path(run_a)), load_run(Path(run_b))
    t = a.t[(a.t >= max(a.t[0], b.t[0])) & (a.t <= min(a.t[-1], b.t[-1]))]

    def at(r, arr):
        return np.column_stack([np.interp(t, r.t, arr[:, j]) for j in range(arr.shape[1])])

    d = np.hypot(at(a, a.east_m) - at(b, b.east_m), at(a, a.north_m) - at(b, b.north_m))
    return {"rms_m": float(np.sqrt(np.mean(d ** 2))), "P_final": (a.summary["P_final"], b.summary["P_final"]),
            "spray_sum": (a.summary["spray_sum"], b.summary["spray_sum"])}


def cmd_fit_vehicle(a) -> int:
    run = Path(a.run_dir)
    m = load_mission(run / "mission.toml")  # a bad file: ConfigError, one line from the CLI
    if not (run / "tlogs").is_dir():
        print(f"error: {run}: no tlogs/ (a `sim` directory?); fit-vehicle reads the agents' tlogs of a `run`",
              file=sys.stderr)
        return 2
    if m.run.clock == "lockstep":  # it crashed on one (a negative track length)
        print(f"error: {run}: a lockstep run: its mocks' clocks restart with the mission and its ticks keep no "
              "wall-clock pace, so its tracks cannot be timed; fit a real-time run (run.clock = 'realtime'), "
              "SITL or a real flight", file=sys.stderr)
        return 2
    geo = GeoFrame.from_mission(m.geo)
    tracks = []
    for v in m.vehicles:
        tlog = run / "tlogs" / f"uav{v.id}.tlog"
        try:
            tracks.append(read_track(tlog, v.sysid, geo, 0.9 * m.geo.flight_alt_m, v.flavour))
        except (OSError, ValueError) as e:
            print(f"skipping vehicle {v.id}: {e}", file=sys.stderr)
    if not tracks:
        print(f"error: {run}: no vehicle track to fit", file=sys.stderr)
        return 2
    res = fit(tracks, vmodel.VehicleParams.from_mission(m))
    print(f"RMS of the replay against the reports: {res.rms_before_m:.3f} m with the mission's vehicle_model, "
          f"{res.rms_after_m:.3f} m fitted ({len(tracks)} vehicles)")
    print(res.toml(), end="")
    return 0


def add_parser(sub) -> None:
    p = sub.add_parser("fit-vehicle", help="fit vehicle_model to the vehicles' response in a run's tlogs")
    p.add_argument("run_dir", help="a `run` directory of real or SITL vehicles (mission.toml, tlogs/)")
    p.set_defaults(func=cmd_fit_vehicle)

