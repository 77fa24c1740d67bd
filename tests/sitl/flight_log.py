"""Read what an agent's tlog shows a vehicle did: modes, arming, altitude, spray commands and the
pump output, from the real frames both ways (pymavlink's tlog reader)."""

from __future__ import annotations

import bisect
import os
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from tests.sitl.missions import ORIGIN  # noqa: E402


@dataclass
class FlightLog:
    modes: list[tuple[float, int, bool]] = field(default_factory=list)
    """(t, custom_mode, armed) of every vehicle HEARTBEAT."""
    max_alt_m: float = float("-inf")
    """The highest GLOBAL_POSITION_INT altitude above the mission origin (AMSL less
    ``ORIGIN``'s): its ``relative_alt`` is above home, which PX4 SIH moves in the climb."""
    setpoints: int = 0
    setpoint_ll_e7: list[tuple[int, int]] = field(default_factory=list)
    """(lat_int, lon_int) of every SET_POSITION_TARGET_GLOBAL_INT the agent sent."""
    spray_commands: list[tuple[float, int, tuple]] = field(default_factory=list)
    """(t, command, params) sent by the agent (DO_SET_SERVO 183 / DO_SET_ACTUATOR 187)."""
    acks: dict[int, list[int]] = field(default_factory=dict)
    """command -> results of its COMMAND_ACKs."""
    outputs: list[tuple[float, tuple[int, ...]]] = field(default_factory=list)
    """(t, servo1..16 raw) of every SERVO_OUTPUT_RAW."""
    texts: list[str] = field(default_factory=list)


def read_flight(tlog: Path, vehicle_sysid: int) -> FlightLog:
    log = FlightLog()
    conn = mavutil.mavlink_connection(str(tlog), robust_parsing=True)
    while True:
        m = conn.recv_match()
        if m is None:
            break
        t, src, kind = getattr(m, "_timestamp", 0.0), m.get_srcSystem(), m.get_type()
        if src == vehicle_sysid and m.get_srcComponent() == 1:
            if kind == "HEARTBEAT" and m.type != mavutil.mavlink.MAV_TYPE_GCS:
                log.modes.append((t, m.custom_mode, bool(m.base_mode & 128)))
            elif kind == "GLOBAL_POSITION_INT":
                log.max_alt_m = max(log.max_alt_m, m.alt / 1000.0 - ORIGIN[2])
            elif kind == "COMMAND_ACK":
                log.acks.setdefault(m.command, []).append(m.result)
            elif kind == "SERVO_OUTPUT_RAW" and m.port == 0:
                log.outputs.append((t, tuple(getattr(m, f"servo{k}_raw", 0) for k in range(1, 17))))
            elif kind == "STATUSTEXT":
                log.texts.append(m.text)
        elif src != vehicle_sysid:
            if kind.startswith("SET_POSITION_TARGET"):
                log.setpoints += 1
                if kind == "SET_POSITION_TARGET_GLOBAL_INT":
                    log.setpoint_ll_e7.append((m.lat_int, m.lon_int))
            elif kind == "COMMAND_LONG" and m.command in (183, 187):
                log.spray_commands.append((t, m.command, (m.param1, m.param2, m.param3, m.param4, m.param5,
                                                          m.param6, m.param7)))
    return log


def output_follows(log: FlightLog, output: int, expected_us, lag_s: float, tol_us: float = 2.0) -> tuple[int, int]:
    """(reports that show a command the agent sent, reports checked). A report at ``t`` may show
    the command in force at ``t - lag_s`` or any sent since (the output lags by up to ``lag_s``).
    Reports before the first command has settled, and while disarmed, do not count."""
    cmds = [(t, expected_us(p)) for t, _, p in log.spray_commands]
    if not cmds:
        return 0, 0
    times = [t for t, _ in cmds]
    hb_t = [t for t, _, _ in log.modes]
    ok = n = 0
    for t, raw in log.outputs:
        first = bisect.bisect_right(times, t - lag_s) - 1
        k = bisect.bisect_right(hb_t, t) - 1
        if first < 0 or k < 0 or not log.modes[k][2]:
            continue  # not yet commanded, or disarmed (the output then shows its disarmed value)
        last = bisect.bisect_right(times, t) - 1
        n += 1
        ok += any(abs(raw[output - 1] - cmds[j][1]) <= tol_us for j in range(first, last + 1))
    return ok, n


def outside_fence(log: FlightLog, mission) -> tuple[int, float]:
    """(setpoints outside the mission's geofence, the largest coordinate sent, m). The fence is
    the domain less ``control.geofence_margin_m``; 1 cm of slack for the 1e-7° ints."""
    from sprayswarm.geo import GeoFrame

    geo = GeoFrame.from_mission(mission.geo)
    xy = geo.from_global_int([a for a, _ in log.setpoint_ll_e7], [b for _, b in log.setpoint_ll_e7])
    mg = mission.control.geofence_margin_m
    hi = (mission.domain.width_m - mg, mission.domain.height_m - mg)
    bad = (xy[:, 0] < mg - 0.01) | (xy[:, 1] < mg - 0.01) | (xy[:, 0] > hi[0] + 0.01) | (xy[:, 1] > hi[1] + 0.01)
    return int(bad.sum()), float(xy.max())


def assert_local_flight_with_slow_altitude(tlog: Path, log: FlightLog, guided_mode: int, end_modes) -> None:
    """A flight on local NED setpoints (many sent) whose GLOBAL_POSITION_INT, once airborne,
    came at most a fifth as often as LOCAL_POSITION_NED: counted from 3 s after the first armed
    heartbeat in ``guided_mode`` until the first of ``end_modes`` after it."""
    t_up = min(t for t, mode, armed in log.modes if mode == guided_mode and armed) + 3.0
    t_down = min([t for t, mode, _ in log.modes if mode in end_modes and t > t_up], default=float("inf"))
    conn = mavutil.mavlink_connection(str(tlog), robust_parsing=True)
    n = {"GLOBAL_POSITION_INT": 0, "LOCAL_POSITION_NED": 0, "SET_POSITION_TARGET_LOCAL_NED": 0}
    while (m := conn.recv_match(type=list(n))) is not None:
        if t_up < m._timestamp < t_down:
            n[m.get_type()] += 1
    assert n["SET_POSITION_TARGET_LOCAL_NED"] > 20, n
    assert n["LOCAL_POSITION_NED"] > 20 and n["GLOBAL_POSITION_INT"] <= 0.2 * n["LOCAL_POSITION_NED"], n
