"""pymavlink backend against the real mock autopilot (sim_bridge.MockAutopilot) over UDP."""

import contextlib
import math
import re
import os
import socket
import threading
import time

os.environ.setdefault("MAVLINK20", "1")

import numpy as np
import pytest
from pymavlink import mavutil

from onboard.autopilot import AutopilotError, AutopilotTimeout, CommandFailed, open_autopilot
from onboard.autopilot.base import request_telemetry
from onboard.autopilot.flavours import AUTOPILOTS
from sim_bridge import MockAutopilot
from sim_bridge.faults import Faults
from sprayswarm import linkmodel
from sprayswarm.config import load_mission_text
from sprayswarm.geo import GeoFrame
from tests.helpers import free_udp_port, wait_until  # noqa: E402

pytestmark = pytest.mark.timeout(60)

ALT = 4.0


def mission_for(port, flavour="px4", frame="global_int", sysid=None, key_file=None, extra=""):
    sys_line = f"system_id = {sysid}" if sysid else ""
    key_line = f'signing_key_file = "{key_file}"' if key_file else ""
    return load_mission_text(
        f"""
[domain]
width_m = 2.0
height_m = 2.0
[run]
setpoint_frame = "{frame}"
[[vehicles]]
id = 2
start_east_m = 0.3
start_north_m = 0.4
flavour = "{flavour}"
mavlink_port = {port}
{sys_line}
{key_line}
{extra}
"""
    )


@pytest.fixture
def rig(request):
    """make(flavour, frame, **mock_kw) -> (mission, mock, link); everything is closed afterwards."""
    made = []

    def make(flavour="px4", frame="global_int", link_kw=None, mission_kw=None, **mock_kw):
        mock_kw.setdefault("clock", "realtime")
        port = free_udp_port()
        m = mission_for(port, flavour, frame, **(mission_kw or {}))
        mock = MockAutopilot.from_mission(m, 2, **mock_kw)
        mock.start()
        made.append(mock)
        link = open_autopilot(m.vehicles[0], m, command_timeout_s=0.5, **(link_kw or {}))
        made.append(link)
        return m, mock, link

    yield make
    for obj in reversed(made):
        obj.close() if hasattr(obj, "close") else obj.stop()


def test_connect_filters_heartbeats_by_sysid_and_component():
    port = free_udp_port()
    m = mission_for(port, sysid=7)
    geo = GeoFrame.from_mission(m.geo)
    # Three senders on the same port: another system, another component of our system, us.
    other_sys = MockAutopilot(vehicle_id=1, flavour="px4", port=port, start_xy=(1.5, 1.5), geo=geo, sysid=5)
    other_comp = MockAutopilot(vehicle_id=3, flavour="px4", port=port, start_xy=(1.0, 0.2), geo=geo, sysid=7, component_id=2)
    ours = MockAutopilot.from_mission(m, 2)
    mocks = [other_sys.start(), other_comp.start()]
    link = open_autopilot(m.vehicles[0], m)
    try:
        time.sleep(0.5)
        with pytest.raises(AutopilotTimeout):  # only foreign heartbeats so far
            link.connect(0.5)
        assert link.counters.foreign > 0
        mocks.append(ours.start())
        link.connect(5.0)
        t = link.wait_telemetry_after(0, 5.0)
        want = geo.quantize_xy_global((0.3, 0.4))
        np.testing.assert_array_equal(t.position_xy_m, want)
        time.sleep(0.5)
        # Telemetry never mixes in the other senders' positions.
        np.testing.assert_array_equal(link.telemetry().position_xy_m, want)
        assert link.telemetry().mode == "POSCTL"
    finally:
        link.close()
        for mk in mocks:
            mk.stop()


@pytest.mark.parametrize("mission_flavour, real_flavour, backend", [
    ("px4", "ardupilot", "pymavlink"), ("ardupilot", "px4", "pymavlink"), ("px4", "ardupilot", "mavsdk")])
def test_an_autopilot_of_another_flavour_is_refused_at_connect(mission_flavour, real_flavour, backend):
    """A mission that says px4 for an ArduCopter (or the other way round) would fly the other
    autopilot's mode numbers: PX4's OFFBOARD request is custom mode 6, RTL on ArduCopter. The
    heartbeat names the autopilot: the link refuses it in one line (a configuration error)."""
    from onboard.autopilot.errors import WrongAutopilot

    if backend == "mavsdk":
        pytest.importorskip("mavsdk")
    port = free_udp_port()
    m = mission_for(port, mission_flavour, extra=f'backend = "{backend}"')
    mock = MockAutopilot.from_mission(mission_for(port, real_flavour), 2, clock="realtime").start()
    link = open_autopilot(m.vehicles[0], m)
    try:
        with pytest.raises(WrongAutopilot) as ei:
            link.connect(15.0)
        msg = str(ei.value)
        names = {"px4": "PX4", "ardupilot": "ArduPilot"}
        assert "\n" not in msg and isinstance(ei.value, ValueError)
        assert f"the autopilot is {names[real_flavour]}" in msg and repr(mission_flavour) in msg, msg
    finally:
        link.close()
        mock.stop()


def test_the_flavour_refuses_a_vehicle_that_is_no_multirotor():
    from onboard.autopilot.errors import WrongAutopilot

    ardu = AUTOPILOTS["ardupilot"]
    ardu.check_heartbeat(3, 2, "vehicle 1")  # an ArduCopter quad
    ardu.check_heartbeat(None, None, "vehicle 1")  # not reported: not checked
    for plane_or_rover in (1, 10, 20):  # FIXED_WING, GROUND_ROVER, VTOL_QUADROTOR: GUIDED is not 4 there
        with pytest.raises(WrongAutopilot, match="not a multirotor"):
            ardu.check_heartbeat(3, plane_or_rover, "vehicle 1")


def test_an_ack_addressed_to_another_ground_station_is_not_taken_for_ours(rig):
    """A ground station on the same autopilot link (through a MAVLink router) gets its own
    COMMAND_ACKs; one that answers its DO_SET_MODE must not answer ours."""
    from pymavlink.dialects.v20 import ardupilotmega as mav

    _, mock, link = rig()
    link.connect(5.0)
    foreign = mock.tx.command_ack_encode(mav.MAV_CMD_DO_SET_MODE, 0, 0, 0, 254, 190)
    before = link.counters.foreign
    mock.send(foreign)
    assert wait_until(lambda: link.counters.foreign > before, 5.0)
    with link._ack_cond:
        assert mav.MAV_CMD_DO_SET_MODE not in link._acks


def test_connect_timeout_is_one_clear_line():
    port = free_udp_port()
    m = mission_for(port)
    link = open_autopilot(m.vehicles[0], m)
    try:
        t0 = time.monotonic()
        with pytest.raises(AutopilotTimeout) as ei:
            link.connect(0.6)
        assert 0.5 <= time.monotonic() - t0 < 3.0
        msg = str(ei.value)
        assert "\n" not in msg
        assert msg == f"vehicle 2: no heartbeat from sysid 2 component 1 on udpin:127.0.0.1:{port} within 0.6 s"
    finally:
        link.close()


def test_port_in_use_is_one_clear_line():
    """Another process already listens on the vehicle's port: AutopilotError naming it."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        m = mission_for(port)
        with pytest.raises(AutopilotError) as ei:
            open_autopilot(m.vehicles[0], m)
    msg = str(ei.value)
    assert "\n" not in msg and f"udpin:127.0.0.1:{port}" in msg and "in use" in msg, msg


def test_px4_preflight_ends_in_offboard_at_altitude(rig):
    m, mock, link = rig("px4")
    link.connect(5)
    link.set_rates({"GLOBAL_POSITION_INT": 20, "LOCAL_POSITION_NED": 20})
    assert mock._intervals["GLOBAL_POSITION_INT"] == pytest.approx(0.05)
    t = link.wait_ready(5)
    assert t.home_set and t.origin_set and t.gps_fix >= 3
    # PX4 never sends GPS_GLOBAL_ORIGIN to a link that connects after the origin was set: the
    # origin comes from HOME_POSITION (home's lat/lon less its local x/y/z)
    assert t.origin_source == "HOME_POSITION"
    geo = GeoFrame.from_mission(m.geo)
    assert (t.origin_lat_e7, t.origin_lon_e7) == mock.origin_e7
    t = link.preflight(ALT, (0.3, 0.4))
    assert t.mode == "OFFBOARD" and t.armed
    assert mock.mode == "OFFBOARD" and mock.armed
    # the streamed setpoint sits ALT above home: the climb settles there (pre-flight returns
    # within its tolerance of the target, the mock may still be finishing the climb)
    assert wait_until(lambda: abs(mock.alt_m - ALT) <= 0.05, 2.0), mock.alt_m
    # armed in OFFBOARD, PX4 climbs to the streamed setpoint: no NAV_TAKEOFF, whose finite
    # param5/6 PX4 would read as latitude/longitude
    log = link.preflight_log
    assert log[0] == "mode OFFBOARD" and log[-2:] == ["armed", "airborne"], log
    # a fresh PX4 refuses to arm until its heading estimate is stable (TEMPORARILY_REJECTED,
    # the mock's prearm_delay_s): pre-flight tries again, and nothing else was refused
    assert all(e == "arm refused: TEMPORARILY_REJECTED" for e in log[1:-2]), log
    # Proof of life keeps PX4 in OFFBOARD after pre-flight (COM_OF_LOSS_T = 1 s).
    time.sleep(1.5)
    assert mock.mode == "OFFBOARD"
    link.stop_setpoint_stream()
    # offboard loss failsafe: the mission's COM_OBL_RC_ACT = 4 (sim_bridge/failsafe.py) lands
    assert wait_until(lambda: mock.mode == "LAND", 3.0)


def test_a_mission_loop_that_stops_renewing_the_dead_mans_switch_lets_px4_fail_safe(rig):
    """The keep-alive stream goes on while the switch is renewed; once it is not (a mission loop
    that hangs while its process lives), the stream stops and PX4's offboard-loss failsafe takes
    the vehicle (COM_OBL_RC_ACT = 4: land), where before it held its last target for ever."""
    m, mock, link = rig("px4")
    link.connect(5)
    link.wait_ready(5)
    link.preflight(ALT, (0.3, 0.4))
    for _ in range(6):  # renewed every 0.3 s for 1.8 s: proof of life goes on
        link.alive_for(0.5)
        time.sleep(0.3)
    assert mock.mode == "OFFBOARD"
    link.alive_for(0.5)  # ... and then not
    assert wait_until(lambda: mock.mode == "LAND", 4.0), mock.mode
    assert not link.keepalive_due()


def test_the_gcs_heartbeat_stops_with_the_dead_mans_switch_and_comes_back_with_it(rig):
    m, mock, link = rig("ardupilot", prearm_delay_s=0.0)
    link.connect(5)
    link.send_gcs_heartbeat(10.0)
    assert wait_until(lambda: mock.last_gcs_heartbeat is not None, 3.0)
    link.alive_for(0.2)
    time.sleep(0.6)
    last = mock.last_gcs_heartbeat
    time.sleep(0.6)
    assert mock.last_gcs_heartbeat == last  # none since the switch ran out
    link.alive_for(5.0)
    assert wait_until(lambda: mock.last_gcs_heartbeat != last, 3.0)


def test_ardupilot_preflight_retries_prearm_and_takes_off_relative(rig):
    texts = []
    m, mock, link = rig(
        "ardupilot", prearm_delay_s=0.0, link_kw={"on_status_text": lambda sev, txt: texts.append(txt)}
    )
    mock.faults.arm_refusal = "PreArm: Battery below minimum arming voltage"
    threading.Timer(1.5, lambda: setattr(mock.faults, "arm_refusal", None)).start()
    link.connect(5)
    request_telemetry(link, 20)  # as the agent does: ArduPilot streams nothing unasked
    link.wait_ready(5)
    t = link.preflight(ALT, (0.3, 0.4))
    assert t.mode == "GUIDED" and t.armed
    refusals = [e for e in link.preflight_log if e.startswith("arm refused")]
    assert refusals and all("Battery below minimum" in e for e in refusals)
    assert "PreArm: Battery below minimum arming voltage" in texts
    assert f"takeoff param7 {ALT:g}" in link.preflight_log  # relative on ArduPilot
    assert mock.target_alt == pytest.approx(ALT)
    assert wait_until(lambda: abs(mock.alt_m - ALT) <= 0.05, 2.0), mock.alt_m  # settles at the target


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_preflight_returns_only_once_the_takeoff_is_over(rig, flavour):
    """Within the altitude tolerance the autopilot may still be in its take-off (landed state
    TAKEOFF), where it drops a position target: the first setpoint of the mission would be
    lost. A slow climb (0.5 m/s) makes that window 0.6 s, longer than the landed-state stream's
    period."""
    from sim_bridge.mock import LANDED_IN_AIR

    m, mock, link = rig(flavour, prearm_delay_s=0.0, climb_rate_mps=0.5)
    link.connect(5)
    request_telemetry(link, 20)
    link.wait_ready(5)
    t = link.preflight(ALT, (0.3, 0.4), timeout_s=30)
    assert mock.landed_state == LANDED_IN_AIR and t.landed_state == "in_air", (mock.landed_state, mock.alt_m)
    link.stop_setpoint_stream()  # (the hold stream would overwrite the target)
    link.send_setpoint((0.9, 0.8), ALT)
    assert wait_until(lambda: np.allclose(mock.target_xy, (0.9, 0.8), atol=0.02), 2.0), mock.target_xy


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_preflight_ends_by_altitude_when_the_landed_state_never_comes(rig, flavour):
    """A landed-state stream that stops (here: the mock never sends EXTENDED_SYS_STATE after
    the first second, so the link keeps the ON_GROUND it saw) must not keep a flying vehicle
    in pre-flight: after LANDED_STATE_GRACE_S at the altitude it ends, and says why."""
    from onboard.autopilot.preflight_seq import PreflightSequences

    m, mock, link = rig(flavour, prearm_delay_s=0.0)
    link.connect(5)
    request_telemetry(link, 20)
    link.wait_ready(5)
    assert wait_until(lambda: link.telemetry().landed_state == "on_ground", 3.0), link.telemetry().landed_state
    mock.faults.muted = frozenset({"EXTENDED_SYS_STATE"})
    t0 = time.monotonic()
    t = link.preflight(ALT, (0.3, 0.4), timeout_s=30)
    assert t.landed_state == "on_ground" and t.alt_m >= ALT - 0.3
    assert time.monotonic() - t0 >= PreflightSequences.LANDED_STATE_GRACE_S
    assert any(e.startswith("airborne by altitude: landed state still on_ground") for e in link.preflight_log), \
        link.preflight_log


def test_ardupilot_mode_refused_until_ekf_origin(rig):
    m, mock, link = rig("ardupilot", prearm_delay_s=2.5)
    link.connect(5)
    request_telemetry(link, 20)  # as the agent does: ArduPilot streams nothing unasked
    t = link.preflight(ALT, (0.3, 0.4))
    assert t.mode == "GUIDED"
    assert any(e.startswith("mode refused") for e in link.preflight_log), link.preflight_log


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
@pytest.mark.parametrize("frame", ["global_int", "local_ned"])
def test_setpoints_fly_vehicle_to_mission_target(rig, flavour, frame):
    m, mock, link = rig(flavour, frame, prearm_delay_s=0.0)
    link.connect(5)
    request_telemetry(link, 20)  # as the agent does: ArduPilot streams nothing unasked
    link.wait_ready(5)
    link.preflight(ALT, (0.3, 0.4))
    target = (1.1, 0.9)
    link.send_setpoint(target, ALT + 1.0, 0)
    geo = GeoFrame.from_mission(m.geo)
    want = linkmodel.roundtrip_setpoint(geo, np.array(target), mock.origin_e7, frame, mock.flavour.name)
    assert wait_until(lambda: np.array_equal(mock.target_xy, want), 2.0)
    assert mock.target_alt == pytest.approx(ALT + 1.0, abs=1e-5)
    assert wait_until(lambda: np.hypot(*(np.array(link.telemetry().position_xy_m) - target)) < 0.02, 5.0)
    assert wait_until(lambda: abs(link.telemetry().alt_m - (ALT + 1.0)) < 0.05, 3.0)


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_local_setpoints_from_an_ekf_origin_far_from_home_land_where_the_mission_means(rig, flavour):
    """The EKF origin 800 m from home (PX4's is where its first fix was, or where a companion
    put it): PX4 sends no GPS_GLOBAL_ORIGIN, so the agent finds the origin from HOME_POSITION's
    lat/lon and x/y on PX4's map; ArduPilot sends it as well. Either way the setpoint and the position
    read back are the mission's, to float32 at 800 m; on the mission's own map they would be
    0.9 m (PX4) or 2 cm (ArduPilot) off."""
    m, mock, link = rig(flavour, "local_ned", prearm_delay_s=0.0, faults=Faults(ekf_origin_offset_m=(-400.0, 700.0)))
    link.connect(5)
    request_telemetry(link, 20)
    t = link.wait_ready(5)
    # (an ArduPilot's origin may come from HOME_POSITION too, when that comes first: the same
    # origin on its map, test_the_origin_from_a_point_and_its_offset_puts_the_point_there)
    assert t.origin_source == "HOME_POSITION" or flavour == "ardupilot"
    assert abs(t.origin_lat_e7 - mock.origin_e7[0]) <= 1 and abs(t.origin_lon_e7 - mock.origin_e7[1]) <= 1
    assert mock.home_ne[0] == pytest.approx(400.0, abs=0.5) and mock.home_ne[1] == pytest.approx(-700.0, abs=0.5)
    link.preflight(ALT, (0.3, 0.4))
    target = (1.1, 0.9)
    link.send_setpoint(target, ALT + 1.0, 0)
    assert wait_until(lambda: np.hypot(*(mock.target_xy - target)) < 1e-4, 2.0), mock.target_xy
    assert wait_until(lambda: np.hypot(*(mock.state.pos[0] - target)) < 0.02, 5.0)
    assert wait_until(lambda: np.hypot(*(np.array(link.telemetry().position_xy_m) - mock.state.pos[0])) < 1e-3, 2.0)


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_spray_commands_reach_mock(rig, flavour):
    # ArduPilot: the pump guard (tested on its own) puts a disarmed vehicle's pump output at
    # its off PWM at the mock's next tick, which on a loaded machine can come between the
    # command's ACK and the read below; this test is about the command path, so it is off
    off = {"extra": "autopilot_params = { SPRY_ENABLE = 0 }"} if flavour == "ardupilot" else None
    m, mock, link = rig(flavour, prearm_delay_s=0.0, mission_kw=off)
    link.connect(5)
    request_telemetry(link, 20)  # as the agent does: ArduPilot streams nothing unasked
    pump = m.vehicle_model.pump_max_rate
    for rate in (0.0, 1.234, 7.5, pump, 2 * pump):
        link.set_spray(rate)
        want = linkmodel.roundtrip_spray(rate, flavour, m.spray, pump)
        if flavour == "px4":
            got = linkmodel.actuator_to_spray(mock.actuator[m.spray.actuator_index - 1], pump)
            others = [a for k, a in enumerate(mock.actuator) if k != m.spray.actuator_index - 1]
            assert others == [-1.0] * 5  # NaN params left the other outputs unchanged
        else:
            got = linkmodel.pwm_to_spray(mock.servo_pwm[m.spray.servo_output - 1], pump, m.spray.pwm_min_us, m.spray.pwm_max_us)
        assert got == want
    assert got == pytest.approx(pump)
    link.stop_spray()
    assert mock.flavour.spray_command(mock, 0.0) == 0.0


@pytest.mark.parametrize("flavour, name, want", [("ardupilot", "SERVO9_FUNCTION", 0.0), ("ardupilot", "SYSID_MYGCS", 255.0),
                                                  ("px4", "COM_OBL_RC_ACT", 4.0)])
def test_read_params_decodes_each_autopilots_encoding(rig, flavour, name, want):
    """PARAM_REQUEST_READ → PARAM_VALUE: ArduPilot casts an integer to the float, PX4 puts its
    bytes there (COM_OBL_RC_ACT 4 reads as 5.6e-45 cast); a name the autopilot lacks is left out."""
    m, mock, link = rig(flavour, prearm_delay_s=0.0)
    link.connect(5)
    got = link.read_params([name, "NO_SUCH_PARAM"], 1.0)
    assert got == {name: want}
    mock.set_param(name, want + 1)
    assert link.read_params([name], 2.0) == {name: want + 1}


def test_ardupilot_spray_on_used_output_is_refused(rig):
    m, mock, link = rig("ardupilot", prearm_delay_s=0.0)
    link.connect(5)
    request_telemetry(link, 20)  # as the agent does: ArduPilot streams nothing unasked
    mock.set_param(f"SERVO{m.spray.servo_output}_FUNCTION", 22)
    with pytest.raises(CommandFailed) as ei:
        link.set_spray(1.0)
    assert ei.value.command == "DO_SET_SERVO" and ei.value.result == "DENIED"
    assert "\n" not in str(ei.value)


@contextlib.contextmanager
def _raw_peer(flavour: str, frame: str, command_timeout_s: float):
    """A connected link and a raw pymavlink peer that plays the autopilot (its heartbeats, at
    10 Hz, teach the link its flavour); the test answers, or does not, for it."""
    port = free_udp_port()
    m = mission_for(port, flavour, frame)
    peer = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=2, source_component=1)
    link = open_autopilot(m.vehicles[0], m, command_timeout_s=command_timeout_s)
    kind = mavutil.mavlink.MAV_AUTOPILOT_PX4 if flavour == "px4" else mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    stop = threading.Event()

    def heartbeats():
        while not stop.is_set():
            peer.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_QUADROTOR, kind, 0, 4 if flavour == "ardupilot" else 0, 4)
            stop.wait(0.1)

    hb = threading.Thread(target=heartbeats, daemon=True)
    hb.start()
    try:
        link.connect(5)
        yield peer, link
    finally:
        stop.set()
        hb.join()
        link.close()
        peer.close()


def test_a_global_position_of_all_zeros_is_no_position():
    """ArduCopter streams GLOBAL_POSITION_INT with latitude, longitude and altitude 0 until its
    first fix (seen on SITL for 10 s). The link takes none of it for a place or an altitude: its
    position and AMSL altitude stay unknown, and each report is counted. The first real report
    is taken at once."""
    with _raw_peer("ardupilot", "global_int", 0.5) as (peer, link):
        for ms in (100, 200, 300):
            peer.mav.global_position_int_send(ms, 0, 0, 0, 0, 0, 0, 0, 0)
        assert wait_until(lambda: link.counters.no_position == 3, 2.0)
        t = link.telemetry()
        assert t.position_xy_m is None and t.alt_amsl_m is None and t.position_time_boot_ms is None
        lat, lon, alt = link.geo.to_global_int((0.5, 0.6), 2.0)
        peer.mav.global_position_int_send(400, lat, lon, alt, 2000, 0, 0, 0, 0)
        assert wait_until(lambda: link.telemetry().position_time_boot_ms == 400, 2.0)
        t = link.telemetry()
        assert np.allclose(t.position_xy_m, (0.5, 0.6), atol=0.02) and t.alt_amsl_m == pytest.approx(alt / 1000)


def test_send_tick_is_one_datagram_and_a_refusal_surfaces_on_the_next_tick():
    """send_tick: the spray COMMAND_LONG and the setpoint travel in one UDP datagram (so the
    vehicle never flies a setpoint without its spray command); the ACK is not awaited, and a
    refused command raises on the next call."""
    with _raw_peer("ardupilot", "global_int", 0.5) as (peer, link):
        link.send_tick(2.5, (0.5, 0.6), ALT, time_boot_ms=300)
        data, _ = peer.port.recvfrom(4096)
        msgs = peer.mav.parse_buffer(data)
        assert [x.get_type() for x in msgs] == ["COMMAND_LONG", "SET_POSITION_TARGET_GLOBAL_INT"]
        assert msgs[0].command == mavutil.mavlink.MAV_CMD_DO_SET_SERVO and msgs[1].time_boot_ms == 300
        # the vehicle refuses it: the next tick raises, with the command and the result
        peer.mav.command_ack_send(mavutil.mavlink.MAV_CMD_DO_SET_SERVO, mavutil.mavlink.MAV_RESULT_DENIED)
        time.sleep(0.2)
        with pytest.raises(CommandFailed) as ei:
            link.send_tick(2.5, (0.5, 0.6), ALT, time_boot_ms=400)
        assert ei.value.command == "DO_SET_SERVO" and ei.value.result == "DENIED"


def test_a_late_ack_of_the_last_tick_is_not_taken_for_the_spray_stops():
    """A tick's spray command (rate 2) is answered late, after the pump-off the agent sends on a
    failsafe; the autopilot never answers the pump-off (lost on the link). A COMMAND_ACK names
    only the command: the late one was taken for the stop's, which counted as accepted while
    the pump ran on at rate 2. The stop now waits for the tick's verdict, and times out."""
    from onboard.autopilot.errors import CommandTimeout

    with _raw_peer("px4", "global_int", 0.3) as (peer, link):
        link.send_tick(2.0, (0.5, 0.6), ALT, time_boot_ms=300)
        msg = peer.recv_match(type="COMMAND_LONG", blocking=True, timeout=2)
        assert msg.command == mavutil.mavlink.MAV_CMD_DO_SET_ACTUATOR and msg.param1 > -1.0  # (-1: off)

        def late_ack():
            time.sleep(0.15)
            peer.mav.command_ack_send(mavutil.mavlink.MAV_CMD_DO_SET_ACTUATOR, mavutil.mavlink.MAV_RESULT_ACCEPTED)

        t = threading.Thread(target=late_ack)
        t.start()
        try:
            with pytest.raises(CommandTimeout):
                link.set_spray(0.0)
        finally:
            t.join()


def test_a_spray_stop_sent_without_waiting_reports_pending_lost_acked_or_refused():
    """stop_spray_nowait sends the spray-off COMMAND_LONG and returns at once (the agent's lease
    uses it); spray_ack_state then says pending, lost (no ACK within the timeout: a retry
    counted), acked, or raises for a refusal, and is none once told."""
    with _raw_peer("px4", "local_ned", 0.3) as (peer, link):
        assert link.spray_ack_state() == "none"
        t0 = time.monotonic()
        link.stop_spray_nowait()
        assert time.monotonic() - t0 < 0.1  # not the command's timeout, let alone its retries
        msg = peer.recv_match(type="COMMAND_LONG", blocking=True, timeout=2)
        assert msg.command == mavutil.mavlink.MAV_CMD_DO_SET_ACTUATOR and msg.param1 == -1.0  # off
        assert link.spray_ack_state() == "pending"
        retries = link.counters.command_retries
        time.sleep(0.45)
        assert link.spray_ack_state() == "lost" and link.counters.command_retries == retries + 1
        assert link.spray_ack_state() == "none"
        link.stop_spray_nowait()
        peer.mav.command_ack_send(mavutil.mavlink.MAV_CMD_DO_SET_ACTUATOR, mavutil.mavlink.MAV_RESULT_ACCEPTED)
        assert wait_until(lambda: link.spray_ack_state() == "acked", 2.0)
        assert link.spray_ack_state() == "none"
        link.stop_spray_nowait()
        peer.mav.command_ack_send(mavutil.mavlink.MAV_CMD_DO_SET_ACTUATOR, mavutil.mavlink.MAV_RESULT_DENIED)
        time.sleep(0.2)
        with pytest.raises(CommandFailed) as ei:
            link.spray_ack_state()
        assert ei.value.command == "DO_SET_ACTUATOR" and ei.value.result == "DENIED"
        assert link.spray_ack_state() == "none"


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_a_local_position_that_names_no_place_is_dropped_counted_and_the_last_good_one_kept(flavour):
    """A LOCAL_POSITION_NED with a NaN, infinite or beyond-the-globe x/y from the autopilot (or
    a corrupt link) is counted as a handler error and dropped; the link keeps its last good
    position, and the next good report is read."""
    with _raw_peer(flavour, "local_ned", 0.3) as (peer, link):
        geo = link.geo
        origin = geo.to_global_int(np.array([0.0, 0.0]))
        peer.mav.gps_global_origin_send(*origin, 0)
        assert wait_until(lambda: link.telemetry().origin_set, 2.0)
        good = np.array([0.3, 0.4])
        n, e = linkmodel.encode_setpoint_local(geo, flavour, good, origin[:2])
        peer.mav.local_position_ned_send(100, n, e, -4.0, 0, 0, 0)
        assert wait_until(lambda: link.telemetry().position_xy_m is not None, 2.0)
        errors = link.counters.handler_errors
        for x, y in ((float("nan"), 0.0), (0.0, float("-inf")), (-3e7, 1.0)):
            peer.mav.local_position_ned_send(200, x, y, -4.0, 0, 0, 0)
        assert wait_until(lambda: link.counters.handler_errors == errors + 3, 2.0), link.counters
        np.testing.assert_allclose(link.telemetry().position_xy_m, good, atol=1e-6)
        n, e = linkmodel.encode_setpoint_local(geo, flavour, good + 1.0, origin[:2])
        peer.mav.local_position_ned_send(300, n, e, -4.0, 0, 0, 0)
        assert wait_until(lambda: np.allclose(link.telemetry().position_xy_m, good + 1.0, atol=1e-6), 2.0)


def test_lockstep_telemetry_matches_linkmodel_observation(rig):
    truths = []
    m, mock, link = rig("px4", clock="lockstep", truth_callback=truths.append)  # pre-flight setpoints are NO_TICK_MS
    link.connect(5)
    request_telemetry(link, 20)  # as the agent does: ArduPilot streams nothing unasked
    link.wait_ready(5)
    link.preflight(ALT, (0.3, 0.4))
    mock.begin_lockstep(0.1)
    # Stamps now restart at mission t = 0; the snapshot follows the latest stamp, not the max.
    assert wait_until(lambda: link.telemetry().position_time_boot_ms == 0 and link.telemetry().velocity_time_boot_ms == 0)
    geo = GeoFrame.from_mission(m.geo)
    for k in range(5):
        link.send_setpoint((0.3 + 0.05 * (k + 1), 0.4), ALT, time_boot_ms=100 * k)
        t = link.wait_telemetry_after(100 * (k + 1), 3.0)
        tr = truths[-1]
        assert tr.tick == k + 1
        pos, vel = linkmodel.observe(geo, np.array([tr.east_m, tr.north_m]), np.array([tr.vel_e, tr.vel_n]), mock.origin_e7, "global_int")
        np.testing.assert_array_equal(t.position_xy_m, pos)
        np.testing.assert_array_equal(t.velocity_xy_mps, vel)
    with pytest.raises(AutopilotTimeout):
        link.wait_telemetry_after(10_000, 0.3)


def test_lockstep_step_survives_a_lost_setpoint_and_lost_telemetry(rig):
    """Either half of a lockstep step can be lost over UDP. The wait re-sends the stamped
    setpoint: a lost setpoint then makes the mock step, lost telemetry makes it send the
    position again, and no stamp is ever stepped on twice."""
    truths = []
    m, mock, link = rig("px4", clock="lockstep", truth_callback=truths.append)
    link.connect(5)
    request_telemetry(link, 20)  # as the agent does: ArduPilot streams nothing unasked
    link.wait_ready(5)
    link.preflight(ALT, (0.3, 0.4))
    link.stop_setpoint_stream()  # as the agent does in lockstep: only the wait re-sends
    mock.begin_lockstep(0.1)
    assert wait_until(lambda: link.telemetry().position_time_boot_ms == 0)
    link.set_rates({"LOCAL_POSITION_NED": -1, "GLOBAL_POSITION_INT": -1})  # no stream to make good a loss

    def restore_link_after(s):
        threading.Timer(s, lambda: setattr(mock.faults, "link_lost", False)).start()

    # 1. the setpoint is lost: the link is down when it is sent
    mock.faults.link_lost = True
    link.send_setpoint((0.35, 0.4), ALT, time_boot_ms=0)
    restore_link_after(0.1)
    t = link.wait_telemetry_after(100, 5.0)
    assert t.position_time_boot_ms == 100 and [tr.tick for tr in truths] == [1]
    assert link.counters.setpoint_resends >= 1
    # 2. the step happens, its telemetry is lost: the link goes down as the truth is published
    truths.clear()
    mock.truth_callback = lambda tr: (truths.append(tr), setattr(mock.faults, "link_lost", True), restore_link_after(0.1))
    link.send_setpoint((0.4, 0.4), ALT, time_boot_ms=100)
    t = link.wait_telemetry_after(200, 5.0)
    assert t.position_time_boot_ms == 200 and [tr.tick for tr in truths] == [2]
    assert mock.counters["lockstep_repeat"] >= 1 and mock.tick == 2  # re-sent, never stepped twice


def test_signing_right_key_works_wrong_key_rejected(rig, tmp_path):
    key = bytes(range(32))
    kf = tmp_path / "key.hex"
    kf.write_text(key.hex())
    m, mock, link = rig("px4", mission_kw={"key_file": str(kf)})
    link.connect(5)
    link.set_rates({"VFR_HUD": 5})
    assert mock.counters["signing_rejected"] == 0

    wrong = tmp_path / "wrong.bin"
    wrong.write_bytes(bytes(32))
    m2, mock2, link2 = rig("px4", mission_kw={"key_file": str(kf)})
    link2.close()
    m3 = mission_for(mock2.port, key_file=str(wrong))
    link3 = open_autopilot(m3.vehicles[0], m3)
    try:
        with pytest.raises(AutopilotTimeout):
            link3.connect(1.0)
        assert link3.counters.bad_signature > 0
        assert link3.counters.received == 0
    finally:
        link3.close()


def test_garbage_frames_are_counted_and_link_keeps_running(rig):
    m, mock, link = rig("px4")
    link.connect(5)
    request_telemetry(link, 20)  # as the agent does: ArduPilot streams nothing unasked
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        rng = np.random.default_rng(1)
        for k in range(50):
            junk = rng.integers(0, 256, 40, dtype=np.uint8).tobytes()
            if k % 2:
                junk = b"\xfd" + junk  # a truncated v2 frame header
            s.sendto(junk, ("127.0.0.1", mock.port))
    assert wait_until(lambda: link.counters.bad_frames >= 10, 3.0)
    t0 = link.telemetry().position_time_boot_ms
    assert wait_until(lambda: link.telemetry().position_time_boot_ms > t0, 2.0)
    link.set_rates({"VFR_HUD": 2})  # commands still round-trip
    assert link.telemetry().heartbeat_age_s < 1.5


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_gcs_heartbeat_and_tlog(rig, tmp_path, flavour):
    """The agent's heartbeat is a GCS's to both: ArduPilot's FS_GCS counts it, and PX4 sends
    STATUSTEXT only to a link that has heard a GCS heartbeat (PX4 SITL: none to an onboard
    controller's, so an arm refusal came without its reason)."""
    mav_type = mavutil.mavlink.MAV_TYPE_GCS
    tlog = tmp_path / "v2.tlog"
    m, mock, link = rig(flavour, prearm_delay_s=0.0, link_kw={"tlog_path": tlog})
    link.connect(5)
    request_telemetry(link, 20)  # as the agent does: ArduPilot streams nothing unasked
    link.send_gcs_heartbeat()
    assert wait_until(lambda: mock.last_gcs_heartbeat is not None, 3.0)
    link.set_spray(2.0)
    link.close()
    log = mavutil.mavlink_connection(str(tlog))
    seen, ours = set(), set()
    while (msg := log.recv_msg()) is not None:
        seen.add((msg.get_srcSystem(), msg.get_type()))
        if msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == 255:
            ours.add(msg.type)
    log.close()
    assert (2, "HEARTBEAT") in seen and (2, "COMMAND_ACK") in seen
    assert (255, "HEARTBEAT") in seen and (255, "COMMAND_LONG") in seen
    assert ours == {mav_type}


def test_flavour_registry_encodings():
    px4, ap = AUTOPILOTS["px4"], AUTOPILOTS["ardupilot"]
    assert px4.mode_name(1, 6 << 16) == "OFFBOARD" and px4.mode_name(1, (4 << 16) | (3 << 24)) == "AUTO.LOITER"
    assert px4.set_mode_params("OFFBOARD")[:2] == (1.0, 6.0)
    assert ap.set_mode_params("GUIDED")[:2] == (1.0, 4.0) and ap.mode_name(1, 4) == "GUIDED"
    assert px4.takeoff_param7(10.0, 488.0) == 498.0 and ap.takeoff_param7(10.0, 488.0) == 10.0
    with pytest.raises(ValueError, match="unknown mode"):
        ap.set_mode_params("OFFBOARD")
    with pytest.raises(ValueError, match="HOME_POSITION"):
        px4.takeoff_param7(10.0, None)
    assert all(math.isnan(x) for x in px4.spray_command(1.0, type("S", (), {"actuator_index": 3})(), 10.0)[1][:2])


def test_the_link_loads_only_the_mavlink2_dialect_and_leaves_the_other_importable():
    """In a fresh process (an agent's start-up) the pymavlink backend skips the MAVLink 1 ``all``
    dialect mavutil imports for PyInstaller bundles; mavutil still speaks MAVLink 2 with the
    full dialect, and the skipped module can still be imported afterwards."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from onboard.autopilot import pymavlink_backend as b\n"
        "assert 'pymavlink.dialects.v10.all' not in sys.modules, 'v10 loaded'\n"
        "assert b.mavutil.mavlink.WIRE_PROTOCOL_VERSION == '2.0'\n"
        "assert b.mavutil.mavlink.__name__ == 'pymavlink.dialects.v20.all', b.mavutil.mavlink.__name__\n"
        "import pymavlink.dialects.v10.all as v1\n"
        "assert v1.WIRE_PROTOCOL_VERSION == '1.0'\n"
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith("MAVLINK")}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode == 0, r.stderr


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_connect_asks_a_streaming_autopilot_for_its_heartbeat(flavour):
    """A PX4 streams from boot, so the link hears it before its next heartbeat and asks for one
    (REQUEST_MESSAGE): connected long before the 10 s heartbeat comes. An ArduPilot sends nothing
    but heartbeats on a new link, so the link has nowhere to ask and waits for the stream."""
    port = free_udp_port()
    m = mission_for(port, flavour)
    # (the GPS fix and the EKF origin, whose STATUSTEXT would be heard, 10 s away as well)
    mock = MockAutopilot.from_mission(m, 2, clock="realtime", prearm_delay_s=20.0)
    mock._intervals["HEARTBEAT"] = 10.0  # its first heartbeat 10 s from now, not at once
    mock._next_due["HEARTBEAT"] = mock._now() + 10.0
    mock.start()
    link = open_autopilot(m.vehicles[0], m, command_timeout_s=0.5)
    try:
        time.sleep(0.3)
        assert not math.isfinite(link.telemetry().heartbeat_age_s)
        t0 = time.monotonic()
        if flavour == "px4":
            link.connect(3.0)
            assert time.monotonic() - t0 < 1.5
            assert math.isfinite(link.telemetry().heartbeat_age_s)
        else:
            with pytest.raises(AutopilotTimeout):
                link.connect(1.0)
            assert link.counters.received == 0  # it said nothing, so it was not asked
    finally:
        link.close()
        mock.stop()


@pytest.mark.parametrize("frame", ["local_ned", "global_int"])
def test_flying_rates_slow_only_the_altitude_stream_with_local_setpoints(rig, frame):
    """Airborne in real time with local NED setpoints, GLOBAL_POSITION_INT carries only the
    altitude (position and velocity come in LOCAL_POSITION_NED): the agent asks for it at 2 Hz,
    and the autopilot streams it so while the position stays at 20 Hz. With global setpoints the
    position is in it, and nothing changes."""
    from onboard.autopilot.base import FLYING_ALTITUDE_HZ, set_flying_rates

    m, mock, link = rig("ardupilot", frame, prearm_delay_s=0.0)  # (its EKF already using GPS)
    link.connect(5)
    request_telemetry(link, 20)  # as the agent does: ArduPilot streams nothing unasked
    link.wait_ready(5)
    set_flying_rates(link)
    slow = frame == "local_ned"
    assert mock._intervals["GLOBAL_POSITION_INT"] == pytest.approx(1 / FLYING_ALTITUDE_HZ if slow else 1 / 20)
    assert mock._intervals["LOCAL_POSITION_NED"] == pytest.approx(1 / 20)
    t0 = link.telemetry()
    assert wait_until(lambda: link.telemetry().position_time_boot_ms != t0.position_time_boot_ms, 1.0)
    assert link.telemetry().alt_m is not None


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_preflight_fails_at_once_when_the_climb_stops_short(rig, flavour, monkeypatch):
    """The vehicle stops climbing at 3 m of its take-off altitude (the mock's ``ceiling_m``
    fault; PX4 SIH was seen holding short of it): pre-flight fails after CLIMB_STALL_S of the
    autopilot's clock, naming both altitudes, not at the end of its 30 s timeout."""
    from onboard.autopilot.errors import PreflightFailed
    from onboard.autopilot.preflight_seq import PreflightSequences

    monkeypatch.setattr(PreflightSequences, "CLIMB_STALL_S", 2.0)
    m, mock, link = rig(flavour, prearm_delay_s=0.0)
    mock.faults.ceiling_m = 3.0
    link.connect(5)
    request_telemetry(link, 20)
    link.wait_ready(5)
    t0 = time.monotonic()
    with pytest.raises(PreflightFailed, match=rf"the climb stopped at 3\.0 m, short of the take-off altitude {ALT:g} m"):
        link.preflight(ALT, (0.3, 0.4), timeout_s=30)
    assert 2.0 <= time.monotonic() - t0 < 10.0
    assert mock.alt_m == pytest.approx(3.0)


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_global_setpoints_fly_above_the_origin_when_home_is_off_it(rig, flavour):
    """PX4 SIH moved its home 1–2 m up in the climb, and PX4 converts a relative-altitude
    setpoint as ``home − alt − ref`` (the mock's ``home_offset_m`` fault plays both). The agent
    sends AMSL altitudes (MAV_FRAME_GLOBAL_INT) and reads its altitude from the AMSL one, so
    the vehicle climbs to the altitude above the mission origin and pre-flight ends there. With
    relative-altitude setpoints PX4 held ``offset`` short and read ``2·offset`` short: the climb
    stalled (SITL: at 7.4 m of 10)."""
    off = 1.5
    m, mock, link = rig(flavour, prearm_delay_s=0.0, faults=Faults(home_offset_m=off))
    link.connect(5)
    request_telemetry(link, 20)
    link.wait_ready(5)
    assert link.telemetry().home_alt_amsl_m == pytest.approx(m.geo.origin_alt_m + off)
    link.preflight(ALT, (0.3, 0.4), timeout_s=30)
    assert wait_until(lambda: abs(mock.alt_m - ALT) <= 0.05, 3.0), mock.alt_m
    assert wait_until(lambda: abs(link.telemetry().alt_m - ALT) <= 0.05, 2.0), link.telemetry().alt_m
    if flavour == "ardupilot":
        assert f"takeoff param7 {ALT - off:g}" in link.preflight_log  # relative to its home
    link.send_setpoint((0.5, 0.5), ALT)
    assert wait_until(lambda: mock.last_setpoint is not None and np.allclose(mock.last_setpoint[0], (0.5, 0.5), atol=0.01), 2.0)
    assert mock.last_setpoint[1] == pytest.approx(ALT, abs=1e-4) and mock.target_alt == pytest.approx(ALT, abs=1e-4)
    # what a relative-altitude setpoint would have done: PX4 short by the offset, ArduPilot right
    link.stop_setpoint_stream()
    lat, lon = linkmodel.encode_setpoint_global(GeoFrame.from_mission(m.geo), (0.5, 0.5))
    link._send(link._conn.mav.set_position_target_global_int_encode(
        0, link.sysid, link.compid, 6, 3576, int(lat), int(lon), ALT, 0, 0, 0, 0, 0, 0, 0, 0))
    want = ALT - off if flavour == "px4" else ALT + off
    assert wait_until(lambda: mock.target_alt == pytest.approx(want, abs=1e-4), 2.0), mock.target_alt


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_arm_refusal_names_the_check_the_autopilot_named_earlier(rig, flavour):
    """PX4 names a failed health check once, when it starts failing ("Low battery", a critical
    STATUSTEXT), and then refuses every arm request with "Resolve system health failures
    first" alone (seen on SIH with COM_ARM_BAT_MIN above the battery). The refusal's error
    carries the earlier warning with its age, after the refusals' own texts have pushed it out
    of their window; ArduPilot names the check at each refusal, and it is not said twice."""
    from onboard.autopilot.errors import PreflightFailed

    m, mock, link = rig(flavour, prearm_delay_s=0.0)
    link.connect(5)
    link.send_gcs_heartbeat()  # as the agent does: PX4 sends its texts only to a GCS
    request_telemetry(link, 20)
    link.wait_ready(5)
    mock.faults.health_failure = "Low battery"
    assert wait_until(lambda: any(t == "Low battery" for t, _ in link.telemetry().problem_texts), 3.0)
    with pytest.raises(PreflightFailed) as err:
        link.preflight(ALT, (0.3, 0.4), timeout_s=5.0, retry_s=0.1)  # a dozen refusals: more than its window
    text = str(err.value)
    assert "arm refused until timeout" in text, text
    if flavour == "px4":
        assert "the autopilot said: Arming denied: Resolve system health failures first" in text, text
        assert re.search(r"; earlier warnings: Low battery \(\d+ s before\)$", text), text
    else:
        assert "the autopilot said: " in text and "PreArm: Low battery" in text, text
        assert "earlier warnings" not in text, text  # "Low battery" is already in what it said
    assert not mock.armed


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_takeoff_reference_flies_above_the_ground_whatever_the_origin_altitude_says(flavour):
    """The vehicle stands 7 m higher than the mission's geo.origin_alt_m says (the mock's world
    has its ground at 495 m, the mission 488 m). With geo.alt_reference = "takeoff" (the default)
    the link takes the vehicle's own altitude on the ground as its reference: it climbs to ALT
    over its ground, reads ALT, and its setpoints carry 495 + ALT m AMSL. ArduPilot's NAV_TAKEOFF
    is relative to home, here the same point."""
    port = free_udp_port()
    m = mission_for(port, flavour)
    world = m.model_copy(update={"geo": m.geo.model_copy(update={"origin_alt_m": m.geo.origin_alt_m + 7.0})})
    mock = MockAutopilot.from_mission(world, 2, clock="realtime", prearm_delay_s=0.0)
    mock.start()
    link = open_autopilot(m.vehicles[0], m, command_timeout_s=0.5)
    try:
        link.connect(5)
        request_telemetry(link, 20)
        link.wait_ready(5)
        assert wait_until(lambda: link.telemetry().alt_amsl_m is not None, 2.0)
        ref = link.latch_alt_reference(m.geo.alt_reference)
        assert m.geo.alt_reference == "takeoff" and ref == pytest.approx(m.geo.origin_alt_m + 7.0, abs=1e-3)
        assert "altitude reference 495.00 m AMSL (the vehicle's altitude on the ground)" in link.preflight_log
        link.preflight(ALT, (0.3, 0.4), timeout_s=30)
        assert wait_until(lambda: abs(mock.alt_m - ALT) <= 0.05, 3.0), mock.alt_m
        assert wait_until(lambda: abs(link.telemetry().alt_m - ALT) <= 0.05, 2.0), link.telemetry().alt_m
        link.send_setpoint((0.5, 0.5), ALT)
        assert wait_until(lambda: mock.last_setpoint is not None and mock.last_setpoint[1] == pytest.approx(ALT, abs=1e-4), 2.0)
        if flavour == "ardupilot":
            assert f"takeoff param7 {ALT:g}" in link.preflight_log
    finally:
        link.close()
        mock.stop()


@pytest.mark.parametrize("late_s", [0.6, None])
def test_the_takeoff_reference_waits_for_the_ground_altitude_before_it_takes_home(late_s):
    """PX4 sends HOME_POSITION and its fix before its first GLOBAL_POSITION_INT (SIH: 0.4 s
    later), and its home is not the ground's altitude. Here the mock's home is 0.5 m above the
    ground it stands on (495 m) and GLOBAL_POSITION_INT is muted until ``late_s``: the link,
    disarmed on the ground, waits for it and takes the ground (495.00 m), not home (495.50 m).
    If it never comes (``None``), home after the wait, and the log says why."""
    port = free_udp_port()
    m = mission_for(port, "px4")
    world = m.model_copy(update={"geo": m.geo.model_copy(update={"origin_alt_m": m.geo.origin_alt_m + 7.0})})
    mock = MockAutopilot.from_mission(world, 2, clock="realtime", prearm_delay_s=0.0,
                                      faults=Faults(home_offset_m=0.5, muted=frozenset({"GLOBAL_POSITION_INT"})))
    mock.start()
    link = open_autopilot(m.vehicles[0], m, command_timeout_s=0.5)
    unmute = None
    try:
        link.connect(5)
        request_telemetry(link, 20)
        link.wait_ready(5)
        assert link.telemetry().alt_amsl_m is None and link.telemetry().home_alt_amsl_m == pytest.approx(495.5, abs=1e-3)
        if late_s is not None:
            unmute = threading.Timer(late_s, lambda: setattr(mock.faults, "muted", frozenset()))
            unmute.start()
        t0 = time.monotonic()
        ref = link.latch_alt_reference("takeoff", ground_wait_s=1.5)
        waited = time.monotonic() - t0
        note = link.preflight_log[-1]
        if late_s is not None:
            assert ref == pytest.approx(m.geo.origin_alt_m + 7.0, abs=1e-3), note
            assert late_s - 0.1 <= waited < 1.5, waited
            assert re.fullmatch(r"altitude reference 495\.00 m AMSL \(the vehicle's altitude on the ground, "
                                r"after \d\.\d\d s for its first GLOBAL_POSITION_INT\)", note), note
        else:
            assert ref == pytest.approx(m.geo.origin_alt_m + 7.5, abs=1e-3), note
            assert waited >= 1.5, waited
            assert note == ("altitude reference 495.50 m AMSL (home (it reported no altitude on the ground; "
                            "no GLOBAL_POSITION_INT on the ground within 1.5 s))"), note
        assert link.alt_ref_amsl_m == ref
    finally:
        if unmute is not None:
            unmute.cancel()
        link.close()
        mock.stop()


def test_a_moved_ekf_origin_rebuilds_the_streamed_local_setpoint(rig):
    """A local NED setpoint is made against the EKF origin the autopilot reported. PX4 sends
    GPS_GLOBAL_ORIGIN when that origin moves (and the first origin may have come from
    HOME_POSITION before the real one): the setpoint the stream keeps resending is then built
    again against the new origin, from the same mission position and altitude, not resent as
    it was (PX4 SIH stopped short of its take-off altitude on a setpoint made against an origin
    0.56 m off). The origin's move is a report arriving on the link; the mock, whose own origin
    stays, sees its target move by as much."""
    m, mock, link = rig("px4", "local_ned", prearm_delay_s=0.0)
    link.connect(5)
    request_telemetry(link, 20)
    link.wait_ready(5)
    link.preflight(ALT, (0.3, 0.4))  # PX4: the hold setpoint, streamed
    assert wait_until(lambda: mock.target_alt is not None and abs(mock.target_alt - ALT) < 1e-3, 2.0)
    t = link.telemetry()
    link._tracker.update("GPS_GLOBAL_ORIGIN", {"latitude": t.origin_lat_e7, "longitude": t.origin_lon_e7,
                                               "altitude": t.origin_alt_mm + 1000, "time_usec": 0})
    # down = -(reference + ALT - origin): 1 m less deep against an origin 1 m higher
    assert wait_until(lambda: abs(mock.target_alt - (ALT - 1.0)) < 1e-3, 2.0), mock.target_alt


def test_the_keepalive_stream_stays_quiet_while_the_mission_sends_its_own_setpoints(rig):
    """The stream's beat is skipped when a setpoint went out within its period: a mission
    that sends one a period (send_tick) puts one target on the wire a period, not two, and
    once it stops the stream takes over at its own rate."""
    m, mock, link = rig("px4")
    link.connect(5)
    link.wait_ready(5)
    link.preflight(ALT, (0.3, 0.4))
    link.start_setpoint_stream(20.0)
    time.sleep(0.2)
    n0, t0, ticks = mock.setpoints_received, time.monotonic(), 0
    while time.monotonic() < t0 + 1.0:  # the mission's own setpoints at 40 Hz, twice the stream
        link.send_tick(0.0, (0.3, 0.4), ALT)
        ticks += 1
        time.sleep(0.025)
    time.sleep(0.1)
    ours = mock.setpoints_received - n0
    # the ticks' own, and a beat only where a loaded machine left a gap of a stream period
    # (not the ticks' and the stream's 20 a second on top)
    assert ticks <= ours <= ticks + 8, (ticks, ours)
    n1, t1 = mock.setpoints_received, time.monotonic()
    time.sleep(1.0)  # the ticks stop: the stream's 20 Hz goes on
    beats, wall = mock.setpoints_received - n1, time.monotonic() - t1
    assert 10 <= beats <= 20 * wall + 2, (beats, wall)
    assert mock.mode == "OFFBOARD"


def test_an_agent_with_a_system_id_of_its_own_is_missed_by_ardupilot_beside_a_ground_station_at_255(rig):
    """QGC and Mission Planner send as system 255, the agent's default. With the agent at 245
    (``agent_system_id``, the mock's SYSID_MYGCS set to it by the mission) the GCS failsafe
    counts only the agent's heartbeats: once they stop, ArduPilot returns to launch, though a
    ground station at 255 still talks to the same autopilot."""
    m, mock, link = rig("ardupilot", prearm_delay_s=0.0, mission_kw={"extra": "agent_system_id = 245"})
    assert mock.param("SYSID_MYGCS") == 245
    link.connect(5)
    assert link.read_params(["SYSID_MYGCS"], 1.0) == {"SYSID_MYGCS": 245.0}
    request_telemetry(link, 20)
    link.wait_ready(5)
    link.preflight(ALT, (0.3, 0.4))
    link.send_gcs_heartbeat(1.0)
    host, port = mock.local_address
    qgc = mavutil.mavlink_connection(f"udpout:{host}:{port}", source_system=255, source_component=190)
    stop = threading.Event()

    def beat():
        while not stop.is_set():
            qgc.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            stop.wait(0.3)

    t = threading.Thread(target=beat, daemon=True)
    t.start()
    try:
        assert wait_until(lambda: mock.last_gcs_heartbeat is not None, 3.0)
        time.sleep(1.0)
        assert mock.mode == "GUIDED"
        link.alive_for(0.1)  # the agent's heartbeats stop; the ground station's go on
        assert wait_until(lambda: mock.mode == "RTL", mock.param("FS_GCS_TIMEOUT") + 3.0), mock.mode
    finally:
        stop.set()
        t.join(2)
        qgc.close()
