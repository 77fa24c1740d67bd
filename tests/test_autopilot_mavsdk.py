"""MAVSDK 4.x backend (PX4 only) against the real mock autopilot over UDP."""

import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

pytest.importorskip("mavsdk")

from pymavlink import mavutil  # noqa: E402

from onboard.autopilot import AutopilotError, AutopilotTimeout, UnsupportedAutopilot, open_autopilot  # noqa: E402
from onboard.autopilot.tlog_tap import split_frames  # noqa: E402
from sim_bridge import MockAutopilot  # noqa: E402
from sim_bridge.faults import Faults  # noqa: E402
from sprayswarm import linkmodel  # noqa: E402
from sprayswarm.config import load_mission_text  # noqa: E402
from sprayswarm.geo import GeoFrame  # noqa: E402
from tests.helpers import ack_frames, free_udp_port, wait_until  # noqa: E402

pytestmark = pytest.mark.timeout(60)
ALT = 4.0


def mission_for(port, flavour="px4", frame="global_int", extra="", backend="mavsdk"):
    return load_mission_text(
        f"""
[domain]
width_m = 2.0
height_m = 2.0
[run]
setpoint_frame = "{frame}"
clock = "realtime"
[[vehicles]]
id = 3
start_east_m = 0.3
start_north_m = 0.4
flavour = "{flavour}"
backend = "{backend}"
mavlink_port = {port}
{extra}
"""
    )


@pytest.fixture
def rig():
    made = []

    def make(frame="global_int", link_kw=None, **mock_kw):
        port = free_udp_port()
        m = mission_for(port, frame=frame)
        mock = MockAutopilot.from_mission(m, 3, **mock_kw).start()
        made.append(mock.stop)
        link = open_autopilot(m.vehicles[0], m, **(link_kw or {}))
        made.append(link.close)
        link.connect(10)
        return m, mock, link

    yield make
    for fn in reversed(made):
        fn()


def test_connect_picks_configured_sysid_among_others():
    port = free_udp_port()
    m = mission_for(port)
    geo = GeoFrame.from_mission(m.geo)
    other = MockAutopilot(vehicle_id=9, flavour="px4", port=port, start_xy=(1.5, 1.5), geo=geo, sysid=9).start()
    ours = MockAutopilot.from_mission(m, 3).start()
    link = open_autopilot(m.vehicles[0], m)
    try:
        link.connect(10)
        t = link.wait_telemetry_after(0, 5)
        np.testing.assert_array_equal(t.position_xy_m, geo.quantize_xy_global((0.3, 0.4)))
        time.sleep(0.5)  # the other system keeps streaming; its positions never leak in
        np.testing.assert_array_equal(link.telemetry().position_xy_m, geo.quantize_xy_global((0.3, 0.4)))
    finally:
        link.close()
        ours.stop()
        other.stop()


def test_connect_timeout_clear_message():
    port = free_udp_port()
    m = mission_for(port)
    link = open_autopilot(m.vehicles[0], m)
    try:
        with pytest.raises(AutopilotTimeout) as ei:
            link.connect(0.8)
        assert str(ei.value) == f"vehicle 3: no heartbeat from sysid 3 component 1 on udpin:127.0.0.1:{port} within 0.8 s"
    finally:
        link.close()


def test_refuses_ardupilot(tmp_path):
    m = mission_for(free_udp_port(), flavour="ardupilot")
    with pytest.raises(UnsupportedAutopilot, match="PX4 only.*ardupilot"):
        open_autopilot(m.vehicles[0], m)


def test_signed_link_through_the_tap_flies_a_signing_mock_and_a_wrong_key_is_refused(tmp_path):
    """The mock accepts only frames signed with the mission key and signs its own. MAVSDK
    cannot sign, so the tap signs for it and checks the mock's signatures: the vehicle flies
    an offboard setpoint. With another key the tap drops every frame of the mock (counted),
    and the mock drops the tap's: the link never comes up."""
    good, bad = tmp_path / "good.key", tmp_path / "bad.key"
    good.write_bytes(bytes(range(32)))
    bad.write_bytes(bytes(range(1, 33)))
    port = free_udp_port()
    m = mission_for(port, extra=f'signing_key_file = "{good}"')
    mock = MockAutopilot.from_mission(m, 3).start()
    try:
        link = open_autopilot(m.vehicles[0], m, tlog_path=str(tmp_path / "signed.tlog"))
        try:
            link.connect(10)
            link.wait_ready(5)
            link.preflight(ALT, (0.3, 0.4))
            link.send_setpoint((0.9, 0.7), ALT)
            assert wait_until(lambda: np.hypot(*(np.array(link.telemetry().position_xy_m) - (0.9, 0.7))) < 0.02, 5.0)
            assert mock.counters["bad_signature"] == 0 and link._tap.rejected == 0
        finally:
            link.close()
        mlog = mavutil.mavlink_connection(str(tmp_path / "signed.tlog"))
        frames = []
        while (msg := mlog.recv_msg()) is not None:
            frames.append(msg)
        buf = [bytes(f.get_msgbuf()) for f in frames]  # what crossed the wire, both ways: signed
        assert len(buf) > 20 and all(b[0] == 0xFD and b[2] & 0x01 for b in buf)
        assert {f.get_srcSystem() for f in frames} == {3, 255}
    finally:
        mock.stop()
    port = free_udp_port()  # a mock of its own: no port handed back and forth under xdist
    mock = MockAutopilot.from_mission(mission_for(port, extra=f'signing_key_file = "{good}"'), 3).start()
    try:
        wrong = mission_for(port, extra=f'signing_key_file = "{bad}"')
        link = open_autopilot(wrong.vehicles[0], wrong)
        try:
            with pytest.raises(AutopilotTimeout):
                link.connect(3)
            assert link._tap.rejected > 0
        finally:
            link.close()
    finally:
        mock.stop()


def test_px4_preflight_and_setpoints_both_frames(rig):
    """Both frames fly the altitude above the mission origin, with PX4's home 1.5 m off it (as
    PX4 SIH moved its home in the climb): the global frame's setpoints carry AMSL altitudes."""
    for frame in ("global_int", "local_ned"):
        m, mock, link = rig(frame, faults=Faults(home_offset_m=1.5))
        link.set_rates({"GLOBAL_POSITION_INT": 20})
        assert mock._intervals["GLOBAL_POSITION_INT"] == pytest.approx(0.05)
        link.wait_ready(5)
        assert wait_until(lambda: link.telemetry().alt_amsl_m is not None, 2.0)
        # above its take-off point, the mock's ground at the origin (its home 1.5 m off it)
        assert link.latch_alt_reference("takeoff") == pytest.approx(m.geo.origin_alt_m, abs=1e-3)
        t = link.preflight(ALT, (0.3, 0.4))
        assert t.mode == "OFFBOARD" and t.armed and mock.mode == "OFFBOARD"
        assert wait_until(lambda: abs(mock.alt_m - ALT) <= 0.05, 2.0), mock.alt_m  # settles at the target
        assert wait_until(lambda: abs(link.telemetry().alt_m - ALT) <= 0.05, 2.0), link.telemetry().alt_m
        target = (1.2, 1.0)
        link.send_setpoint(target, ALT)
        geo = GeoFrame.from_mission(m.geo)
        want = linkmodel.roundtrip_setpoint(geo, np.array(target), mock.origin_e7, frame, mock.flavour.name)
        assert wait_until(lambda: np.array_equal(mock.target_xy, want), 2.0)
        assert wait_until(lambda: np.hypot(*(np.array(link.telemetry().position_xy_m) - target)) < 0.02, 5.0)
        time.sleep(1.3)
        assert mock.mode == "OFFBOARD"  # the stream keeps proof of life


def test_px4_local_setpoints_from_an_ekf_origin_far_from_home(rig):
    """MAVSDK's link too: the EKF origin 800 m from home, found from HOME_POSITION on PX4's map
    (PX4 sends no GPS_GLOBAL_ORIGIN); the setpoint lands on the mission's point and the position
    reads back as the mock's, where the mission's map would miss by 0.88 m."""
    m, mock, link = rig("local_ned", faults=Faults(ekf_origin_offset_m=(-400.0, 700.0)))
    t = link.wait_ready(5)
    assert t.origin_source == "HOME_POSITION"
    assert abs(t.origin_lat_e7 - mock.origin_e7[0]) <= 1 and abs(t.origin_lon_e7 - mock.origin_e7[1]) <= 1
    link.preflight(ALT, (0.3, 0.4))
    target = (1.2, 1.0)
    link.send_setpoint(target, ALT)
    assert wait_until(lambda: np.hypot(*(mock.target_xy - target)) < 1e-4, 2.0), mock.target_xy
    assert wait_until(lambda: np.hypot(*(mock.state.pos[0] - target)) < 0.02, 5.0)
    assert wait_until(lambda: np.hypot(*(np.array(link.telemetry().position_xy_m) - mock.state.pos[0])) < 1e-3, 2.0)


def test_tlog_through_a_udp_tap_is_read_by_mavlogdump(rig, tmp_path):
    """MAVSDK writes no tlog: a tap in front of it records every frame both ways, and the
    mission still flies through it."""
    tlog = tmp_path / "uav3.tlog"
    m, mock, link = rig(link_kw={"tlog_path": str(tlog)})
    link.wait_ready(5)
    link.preflight(ALT, (0.3, 0.4))
    link.set_spray(2.0)
    link.send_setpoint((0.8, 0.6), ALT)
    assert wait_until(lambda: np.hypot(*(np.array(link.telemetry().position_xy_m) - (0.8, 0.6))) < 0.02, 5.0)
    link.close()
    mavlogdump = Path(sys.executable).parent / "mavlogdump.py"
    d = subprocess.run([sys.executable, str(mavlogdump), "--types",
                        "HEARTBEAT,GLOBAL_POSITION_INT,COMMAND_LONG,COMMAND_ACK,SET_POSITION_TARGET_GLOBAL_INT",
                        str(tlog)], capture_output=True, text=True, timeout=60)
    assert d.returncode == 0, d.stderr
    for name in ("HEARTBEAT", "GLOBAL_POSITION_INT", "COMMAND_ACK", "SET_POSITION_TARGET_GLOBAL_INT"):
        assert name in d.stdout, name
    assert "MAV_CMD_DO_SET_ACTUATOR" in d.stdout or "command : 187" in d.stdout
    # every record is one whole frame: pymavlink reads the file to the end without bad data
    mlog = mavutil.mavlink_connection(str(tlog))
    n = 0
    while (msg := mlog.recv_msg()) is not None:
        assert msg.get_type() != "BAD_DATA"
        n += 1
    assert n > 20


def test_tap_port_in_use_is_one_clear_line(tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        m = mission_for(taken.getsockname()[1])
        with pytest.raises(AutopilotError, match="cannot open MAVLink connection.*in use") as ei:
            open_autopilot(m.vehicles[0], m, tlog_path=str(tmp_path / "x.tlog"))
    assert "\n" not in str(ei.value)


def test_tlog_needs_a_connection_a_tap_can_sit_on(tmp_path):
    """UDP, TCP and serial take a tap (tests/test_tlog_tap_streams.py); a broadcast or other
    connection string does not, and the error says what does."""
    m = mission_for(free_udp_port(), extra='connection = "udpbcast:255.255.255.255:14550"')
    with pytest.raises(UnsupportedAutopilot, match="writes a tlog through a tap on udpin:/udpout:/tcp:/tcpin"):
        open_autopilot(m.vehicles[0], m, tlog_path=str(tmp_path / "x.tlog"))


@given(st.lists(st.tuples(st.integers(0, 255), st.booleans()), min_size=1, max_size=8),
       st.binary(max_size=5))
def test_split_frames_returns_each_frame_of_a_datagram(frames, junk):
    """Concatenated MAVLink 2 frames (some signed) come back one by one; junk between them is
    skipped. A V2 start byte inside the junk is avoided: it would begin a (bogus) frame."""
    out = ack_frames(frames)
    junk = bytes(b for b in junk if b not in (0xFD, 0xFE))
    assert list(split_frames(junk + b"".join(out))) == out
    assert list(split_frames(b"".join(out)[:-1])) == out[:-1]  # a truncated last frame is dropped


def test_lockstep_wait_resends_a_lost_setpoint(rig):
    """As with pymavlink: the lockstep wait sends the stamped setpoint again, so a setpoint
    lost on the way makes the mock step late, never not at all, and never twice."""
    m, mock, link = rig(clock="lockstep")
    link.wait_ready(5)
    link.preflight(ALT, (0.3, 0.4))
    link.stop_setpoint_stream()
    mock.begin_lockstep(0.1)
    assert wait_until(lambda: link.telemetry().position_time_boot_ms == 0)
    link.set_rates({"LOCAL_POSITION_NED": -1, "GLOBAL_POSITION_INT": -1})  # no stream to make good a loss
    mock.faults.link_lost = True
    link.send_setpoint((0.35, 0.4), ALT, time_boot_ms=0)
    threading.Timer(0.1, lambda: setattr(mock.faults, "link_lost", False)).start()
    t = link.wait_telemetry_after(100, 5.0)
    assert t.position_time_boot_ms == 100 and mock.tick == 1
    assert link.counters.setpoint_resends >= 1


def test_spray_via_set_actuator(rig):
    m, mock, link = rig()
    pump = m.vehicle_model.pump_max_rate
    for rate in (0.0, 3.21, pump):
        link.set_spray(rate)
        got = linkmodel.actuator_to_spray(mock.actuator[m.spray.actuator_index - 1], pump)
        assert got == linkmodel.roundtrip_spray(rate, "px4", m.spray, pump)
    assert [a for k, a in enumerate(mock.actuator) if k != m.spray.actuator_index - 1] == [-1.0] * 5


def test_read_params_decodes_px4s_bytewise_integers_through_mavlink_direct(rig):
    """PARAM_REQUEST_READ → PARAM_VALUE through MavlinkDirect: PX4 puts an integer's bytes in
    the float (COM_OBL_RC_ACT 4 is 5.6e-45 as a float, PWM_MAIN_FUNC5 301 is 4.2e-43), and
    libmav's JSON keeps them exact; a name the autopilot lacks is left out; a changed value is
    read afresh."""
    m, mock, link = rig()
    got = link.read_params(["COM_OBL_RC_ACT", "PWM_MAIN_FUNC5", "NO_SUCH_PARAM"], 1.0)
    assert got == {"COM_OBL_RC_ACT": 4.0, "PWM_MAIN_FUNC5": 301.0}
    mock.set_param("PWM_MAIN_FUNC5", 0)
    assert link.read_params(["PWM_MAIN_FUNC5"], 2.0) == {"PWM_MAIN_FUNC5": 0.0}
