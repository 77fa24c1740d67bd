"""PX4 SITL with SIH (sihsim_quadx), built from PX4's source, flown by `run --arm` with both
backends: OFFBOARD take-off on the streamed setpoint, DO_SET_ACTUATOR, the pump output read back."""

from __future__ import annotations

import json
import os
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from sprayswarm import linkmodel, localframe  # noqa: E402
from sprayswarm.config import load_mission  # noqa: E402
from sprayswarm.geo import GeoFrame  # noqa: E402
from tests.sitl.flight_log import (assert_local_flight_with_slow_altitude, output_follows, outside_fence,  # noqa: E402
                                   read_flight)
from tests.sitl.harness import require_isolated, start_px4  # noqa: E402
from tests.sitl.missions import home_of, sitl_mission  # noqa: E402
from tests.sitl.test_arducopter import run_logs, run_mission  # noqa: E402

SPEEDUP = 4  # PX4_SIM_SPEED_FACTOR; rcS scales the COM_*_LOSS_T timeouts by it
PX4_OFFBOARD = 6 << 16
PX4_LAND, PX4_RTL = (4 << 16) | (6 << 24), (4 << 16) | (5 << 24)
PUMP_OUTPUT = 5
PARAMS = {  # the pump on output 5: "Peripheral via Actuator Set 1"
    "PWM_MAIN_FUNC5": 301,
}


@pytest.fixture
def px4(tmp_path):
    require_isolated()
    started = []

    def start(mission, instance=0):
        s = start_px4(tmp_path / f"px4_{instance}", instance, home_of(mission, instance), SPEEDUP, PARAMS)
        started.append(s)
        return s

    yield start
    for s in started:
        s.stop()


@pytest.mark.parametrize("backend", ["pymavlink", "mavsdk"])
def test_px4_sih_flies_offboard_sprays_and_lands(tmp_path, px4, backend):
    mission = sitl_mission(tmp_path / "mission.toml",
                           [{"flavour": "px4", "connection": "udpin:127.0.0.1:14540", "backend": backend}],
                           speedup=SPEEDUP, duration_s=30.0)
    sitl = px4(mission)
    proc, out = run_mission(tmp_path, mission, extra=("--set", f"spray.px4_pump_output={PUMP_OUTPUT}"))
    assert proc.returncode == 0, f"run failed:\n{proc.stderr[-3000:]}\n--- px4\n{sitl.log_tail(15)}\n{run_logs(out)}"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["spray_sum"] > 0, summary
    log = read_flight(out / "tlogs" / "uav1.tlog", 1)
    assert any(mode == PX4_OFFBOARD and armed for _, mode, armed in log.modes), "never armed in OFFBOARD"
    assert log.max_alt_m > 9.0, log.max_alt_m
    bad, top = outside_fence(log, load_mission(mission))
    assert bad == 0, f"{bad} setpoints outside the geofence (largest coordinate {top:.2f} m)"
    assert log.spray_commands and set(log.acks.get(187, [])) == {0}, log.acks
    ok, n = output_follows(log, PUMP_OUTPUT, lambda p: round(1500 + 500 * p[0]), lag_s=0.5, tol_us=3.0)
    seen = sorted({raw[PUMP_OUTPUT - 1] for _, raw in log.outputs})
    assert n > 10 and ok >= 0.9 * n, f"output {PUMP_OUTPUT} followed DO_SET_ACTUATOR in {ok} of {n} reports: {seen}"
    assert log.modes[-1][1] in (PX4_LAND, PX4_RTL), log.modes[-1]


def test_px4_sih_flies_local_ned_setpoints_with_the_altitude_stream_slowed(tmp_path, px4):
    """The paper configs' frame: local NED setpoints from the EKF origin PX4 reports (or home).
    Once airborne, GLOBAL_POSITION_INT, which then carries only the altitude, is asked down to
    2 Hz (``set_flying_rates``), while LOCAL_POSITION_NED keeps streaming at 20 Hz."""
    mission = sitl_mission(tmp_path / "mission.toml",
                           [{"flavour": "px4", "connection": "udpin:127.0.0.1:14540"}],
                           speedup=SPEEDUP, duration_s=30.0, frame="local_ned")
    sitl = px4(mission)
    proc, out = run_mission(tmp_path, mission, extra=("--set", f"spray.px4_pump_output={PUMP_OUTPUT}"))
    assert proc.returncode == 0, f"run failed:\n{proc.stderr[-3000:]}\n--- px4\n{sitl.log_tail(15)}\n{run_logs(out)}"
    assert json.loads((out / "summary.json").read_text())["spray_sum"] > 0
    log = read_flight(out / "tlogs" / "uav1.tlog", 1)
    assert any(mode == PX4_OFFBOARD and armed for _, mode, armed in log.modes), "never armed in OFFBOARD"
    assert log.max_alt_m > 9.0, log.max_alt_m
    assert_local_flight_with_slow_altitude(out / "tlogs" / "uav1.tlog", log, PX4_OFFBOARD, (PX4_LAND, PX4_RTL))


def log_flew(out) -> bool:
    log = read_flight(out / "tlogs" / "uav1.tlog", 1)
    return any(mode == PX4_OFFBOARD and armed for _, mode, armed in log.modes) and log.max_alt_m > 9.0


def _move_ekf_origin(conn_str: str, north_m: float, east_m: float) -> tuple[int, int, int]:
    """Put PX4's EKF origin ``north_m``/``east_m`` from where it is (SET_GPS_GLOBAL_ORIGIN, on
    the ground), as a companion computer or a ground station may. Returns the new origin's ints
    once PX4 reports it."""
    conn = mavutil.mavlink_connection(conn_str, source_system=254, source_component=190)
    try:
        end = time.monotonic() + 60.0
        origin = None
        while origin is None and time.monotonic() < end:
            conn.mav.heartbeat_send(6, 8, 0, 0, 0)  # a GCS: PX4 sends to it
            conn.mav.command_long_send(1, 1, 512, 0, 49, 0, 0, 0, 0, 0, 0)  # REQUEST_MESSAGE GPS_GLOBAL_ORIGIN
            m = conn.recv_match(type="GPS_GLOBAL_ORIGIN", blocking=True, timeout=1.0)
            if m is not None and m.latitude != 0:
                origin = m
        assert origin is not None, "PX4 SIH reported no EKF origin in 60 s"
        lat, lon = localframe.PX4.to_latlon(origin.latitude / 1e7, origin.longitude / 1e7, north_m, east_m)
        want = (round(lat * 1e7), round(lon * 1e7), origin.altitude)
        while time.monotonic() < end:
            conn.mav.set_gps_global_origin_send(1, *want, 0)
            m = conn.recv_match(type="GPS_GLOBAL_ORIGIN", blocking=True, timeout=1.0)
            if m is not None and (m.latitude, m.longitude) == want[:2]:
                return want
        raise AssertionError(f"PX4 SIH did not take the EKF origin {want}: last reported {m}")
    finally:
        conn.close()


def test_px4_sih_flies_local_ned_setpoints_on_its_own_map_an_ekf_origin_a_kilometre_away(tmp_path, px4):
    """Local NED setpoints and positions mean a place only through PX4's own map (azimuthal
    equidistant, R = 6 371 000 m, about its EKF origin). With the origin moved 990 m away, the
    mission's map (R = 6 378 137 m) would put every local position 1.1 m off; PX4's own
    GLOBAL_POSITION_INT, the reprojection of its local position, shows which map it uses: the
    one its local setpoints are flown on too."""
    mission = sitl_mission(tmp_path / "mission.toml",
                           [{"flavour": "px4", "connection": "udpin:127.0.0.1:14540"}],
                           speedup=SPEEDUP, duration_s=20.0, frame="local_ned")
    sitl = px4(mission)
    o_lat, o_lon, _ = _move_ekf_origin("udpin:127.0.0.1:14540", -700.0, -700.0)
    proc, out = run_mission(tmp_path, mission, extra=("--set", f"spray.px4_pump_output={PUMP_OUTPUT}"))
    assert proc.returncode == 0, f"run failed:\n{proc.stderr[-3000:]}\n--- px4\n{sitl.log_tail(15)}\n{run_logs(out)}"
    m = load_mission(mission)
    geo = GeoFrame.from_mission(m.geo)
    conn = mavutil.mavlink_connection(str(out / "tlogs" / "uav1.tlog"), robust_parsing=True)
    local, glob, origins, homes = {}, {}, set(), set()
    kinds = ["LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "GPS_GLOBAL_ORIGIN", "HOME_POSITION"]
    while (msg := conn.recv_match(type=kinds)) is not None:
        if msg.get_srcSystem() != 1:
            continue
        if msg.get_type() == "GPS_GLOBAL_ORIGIN":
            origins.add((msg.latitude, msg.longitude))
        elif msg.get_type() == "HOME_POSITION":  # (PX4 sends GPS_GLOBAL_ORIGIN to a new link only if it changes)
            lat, lon = localframe.PX4.origin_of(msg.latitude / 1e7, msg.longitude / 1e7, msg.x, msg.y)
            homes.add((round(lat * 1e7), round(lon * 1e7)))
        elif msg.get_type() == "LOCAL_POSITION_NED":
            local[msg.time_boot_ms] = msg
        else:
            glob[msg.time_boot_ms] = msg
    # the agent's origin, from HOME_POSITION on PX4's map, is the one set, to the 1e-7° ints
    assert origins <= {(o_lat, o_lon)} and homes, (origins, homes)
    assert all(abs(la - o_lat) <= 1 and abs(lo - o_lon) <= 1 for la, lo in homes), (homes, o_lat, o_lon)
    new, old = [], []
    o_xy = geo.from_global_int(o_lat, o_lon)
    stamps = np.array(sorted(local))
    for stamp, gp in glob.items():  # each global report beside the local one nearest in time
        near = int(stamps[np.argmin(np.abs(stamps - stamp))])
        if abs(near - stamp) > 30:
            continue
        lp, dt_s = local[near], (stamp - near) / 1000.0  # (moved on by its velocity, at most 3 cm)
        n, e = lp.x + lp.vx * dt_s, lp.y + lp.vy * dt_s
        seen = geo.from_global_int(gp.lat, gp.lon)
        new.append(np.hypot(*(linkmodel.decode_setpoint_local(geo, "px4", n, e, (o_lat, o_lon)) - seen)))
        old.append(np.hypot(*(o_xy + (e, n) - seen)))
    assert len(new) > 10, f"{len(new)} GLOBAL_POSITION_INT with a LOCAL_POSITION_NED within 30 ms"
    assert np.median(new) < 0.03 and np.max(new) < 0.06 and np.median(old) > 0.8, (np.median(new), np.max(new), np.median(old))
    assert log_flew(out), "never armed in OFFBOARD and climbed"
