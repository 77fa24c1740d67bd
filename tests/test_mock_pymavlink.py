"""MockAutopilot against a real pymavlink peer (udpin on a free port), both flavours."""

from __future__ import annotations

import os
import socket
import threading
import time

os.environ["MAVLINK20"] = "1"
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mav  # noqa: E402

from sim_bridge import FLAVOURS, MockAutopilot, MockGroup  # noqa: E402
from sim_bridge.flavours import px4_custom_mode  # noqa: E402
from sprayswarm import linkmodel as lm  # noqa: E402
from sprayswarm import vehicle as vmodel  # noqa: E402
from sprayswarm.geo import GeoFrame  # noqa: E402
from tests.helpers import free_udp_port, wait_until  # noqa: E402

pytestmark = pytest.mark.timeout(60)
np.seterr(all="raise", under="ignore")

GEO = GeoFrame(47.397742, 8.545594, 488.0)
START = (10.0, 20.0)
PARAMS = vmodel.VehicleParams(max_speed_mps=2.0, max_accel_mps2=10.0, time_constant_s=0.1, pump_max_rate=10.0)
MASK_POS = 3576


class Client:
    """A pymavlink ground station on udpin:127.0.0.1:PORT."""

    def __init__(self, port: int, target: int = 1, sysid: int = 255, key: bytes | None = None):
        self.c = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=sysid, source_component=190)
        if key is not None:
            self.c.setup_signing(key, sign_outgoing=True)
        self.target = target
        self.texts: list[str] = []

    def recv(self, types, timeout=2.0, cond=lambda m: True):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = self.c.recv_match(blocking=True, timeout=0.05)
            if m is None:
                continue
            if m.get_type() == "STATUSTEXT":
                self.texts.append(m.text)
            if m.get_type() in types and cond(m):
                return m
        return None

    def count(self, mtype: str, seconds: float) -> int:
        n, end = 0, time.monotonic() + seconds
        while time.monotonic() < end:
            m = self.c.recv_match(blocking=True, timeout=0.05)
            if m is not None and m.get_type() == mtype:
                n += 1
        return n

    def cmd(self, command: int, *params: float, timeout: float = 2.0):
        p = list(params) + [0.0] * (7 - len(params))
        self.c.mav.command_long_send(self.target, 1, command, 0, *p)
        return self.recv(["COMMAND_ACK"], timeout, lambda m: m.command == command)

    def wait(self, pred, timeout: float, types=("HEARTBEAT", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED")):
        return self.recv(list(types), timeout, pred)

    def set_param(self, name: str, value: float, ptype=mav.MAV_PARAM_TYPE_REAL32):
        self.c.mav.param_set_send(self.target, 1, name.encode(), value, ptype)
        return self.recv(["PARAM_VALUE"], 2.0, lambda m: m.param_id == name)

    def heartbeat(self):
        self.c.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def close(self):
        self.c.close()


class Streamer:
    """Streams a position setpoint at 20 Hz from a thread (like MAVSDK's offboard)."""

    def __init__(self, client: Client, send):
        self.client, self.send, self.stop_ev = client, send, threading.Event()
        self.t = threading.Thread(target=self._run, daemon=True)
        self.t.start()

    def _run(self):
        while not self.stop_ev.is_set():
            self.send(self.client.c.mav)
            self.stop_ev.wait(0.05)

    def stop(self):
        self.stop_ev.set()
        self.t.join(2)


@pytest.fixture
def rig():
    made = []

    def make(flavour: str, gcs: bool = True, **kw):
        """``gcs``: the client says it is a GCS with a heartbeat, as a ground station does (PX4
        sends STATUSTEXT only then)."""
        port = free_udp_port()
        kw.setdefault("params", PARAMS)
        kw.setdefault("climb_rate_mps", 10.0)
        # ready to arm from boot, unless a test is about the start-up (the flavours' own delay
        # is tested in test_*_start_up_*)
        kw.setdefault("prearm_delay_s", 0.0)
        key = kw.pop("client_key", None)
        m = MockAutopilot(vehicle_id=1, flavour=flavour, port=port, start_xy=START, geo=GEO, **kw).start()
        c = Client(port, key=key)
        made.append((m, c))
        assert c.recv(["HEARTBEAT"], 3.0) is not None
        if gcs:
            c.heartbeat()
        return m, c

    yield make
    for m, c in made:
        c.close()
        m.stop()


def local_sender(xy, alt, mock, stamp=lambda: 0):
    """Streams xy[0] as a local NED setpoint from ``mock``'s EKF origin, on its flavour's map."""
    def send(mv):
        n, e = lm.encode_setpoint_local(GEO, mock.flavour.name, np.asarray(xy[0]), mock.origin_e7)
        mv.set_position_target_local_ned_send(stamp(), 1, 1, mav.MAV_FRAME_LOCAL_NED, MASK_POS, float(n), float(e), -alt, 0, 0, 0, 0, 0, 0, 0, 0)
    return send


def px4_airborne(m, c, alt=5.0):
    """Stream setpoints at the start, OFFBOARD, arm, take off (AMSL), back in OFFBOARD."""
    target = [np.array(START)]
    s = Streamer(c, local_sender(target, alt, m))
    time.sleep(0.3)
    assert c.cmd(176, 1, 6).result == mav.MAV_RESULT_ACCEPTED
    assert c.cmd(400, 1).result == mav.MAV_RESULT_ACCEPTED
    assert c.cmd(22, 0, 0, 0, float("nan"), float("nan"), float("nan"), GEO.alt0_m + alt).result == mav.MAV_RESULT_ACCEPTED
    hb = c.wait(lambda x: x.get_type() == "HEARTBEAT" and x.custom_mode == px4_custom_mode(4, 3), 5.0, ["HEARTBEAT"])
    assert hb is not None, "PX4 goes to AUTO.LOITER after takeoff"
    assert c.cmd(176, 1, 6).result == mav.MAV_RESULT_ACCEPTED
    return s, target


# ----------------------------------------------------------------------------
@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_heartbeat_identity_and_modes(rig, flavour):
    m, c = rig(flavour, prearm_delay_s=0.2)
    fl = FLAVOURS[flavour]
    hb = c.recv(["HEARTBEAT"], 3.0)
    assert hb.get_srcSystem() == 1 and hb.type == mav.MAV_TYPE_QUADROTOR
    assert hb.autopilot == {"px4": mav.MAV_AUTOPILOT_PX4, "ardupilot": mav.MAV_AUTOPILOT_ARDUPILOTMEGA}[flavour]
    assert hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    time.sleep(0.3)
    # set a hold mode by its real number and see it in the heartbeat
    if flavour == "px4":
        ack = c.cmd(176, 1, 4, 3)  # AUTO.LOITER: main 4, sub 3
        want = (4 << 16) | (3 << 24)
    else:
        ack = c.cmd(176, 1, 5)  # LOITER = 5
        want = 5
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    hb = c.wait(lambda x: x.custom_mode == want, 3.0, ["HEARTBEAT"])
    assert hb is not None and fl.mode_name(hb.custom_mode) == "LOITER"
    assert c.cmd(400, 1).result == mav.MAV_RESULT_ACCEPTED
    hb = c.wait(lambda x: x.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED, 3.0, ["HEARTBEAT"])
    assert hb is not None and hb.system_status == mav.MAV_STATE_ACTIVE


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_every_command_long_is_acked(rig, flavour):
    m, c = rig(flavour)
    expected_unsupported = {31000, 246}
    expected_unsupported |= {183, 216} if flavour == "px4" else {187}
    for cmd in [31000, 246, 183, 187, 216, 511, 512, 176, 400, 22, 21, 20]:
        ack = c.cmd(cmd, 0, 0)
        assert ack is not None, f"no COMMAND_ACK for {cmd}"
        if cmd in expected_unsupported:
            assert ack.result == mav.MAV_RESULT_UNSUPPORTED, cmd
    # COMMAND_INT too
    c.c.mav.command_int_send(1, 1, 0, 31001, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    assert c.recv(["COMMAND_ACK"], 2.0, lambda a: a.command == 31001).result == mav.MAV_RESULT_UNSUPPORTED
    ack = c.cmd(512, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    av = c.recv(["AUTOPILOT_VERSION"], 2.0)
    assert av.capabilities & mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2


def test_set_message_interval_changes_rate(rig):
    m, c = rig("px4")
    gid = mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
    assert c.cmd(511, gid, 50_000).result == mav.MAV_RESULT_ACCEPTED
    n20 = c.count("GLOBAL_POSITION_INT", 1.0)
    assert c.cmd(511, gid, 500_000).result == mav.MAV_RESULT_ACCEPTED
    c.count("GLOBAL_POSITION_INT", 0.3)
    n2 = c.count("GLOBAL_POSITION_INT", 2.0)
    assert c.cmd(511, gid, -1).result == mav.MAV_RESULT_ACCEPTED
    c.count("GLOBAL_POSITION_INT", 0.2)
    n0 = c.count("GLOBAL_POSITION_INT", 1.0)
    assert 15 <= n20 <= 25 and 3 <= n2 <= 5 and n0 == 0, (n20, n2, n0)
    assert c.cmd(511, 99999 % 256 + 60000, 1000).result == mav.MAV_RESULT_UNSUPPORTED


def test_px4_offboard_flight_and_offboard_loss(rig):
    m, c = rig("px4")
    # no setpoint stream yet: OFFBOARD is refused like PX4
    ack = c.cmd(176, 1, 6)
    assert ack.result == mav.MAV_RESULT_TEMPORARILY_REJECTED  # Commander's answer to a denied mode
    s, target = px4_airborne(m, c, alt=5.0)
    gp = c.wait(lambda x: x.get_type() == "GLOBAL_POSITION_INT", 2.0, ["GLOBAL_POSITION_INT"])
    assert abs(gp.relative_alt - 5000) <= 1 and gp.alt == 493000
    # local NED target 3 m east
    goal = np.array([START[0] + 3.0, START[1]])
    target[0] = goal
    t0 = time.monotonic()
    speeds = []

    def reached(x):
        if x.get_type() == "GLOBAL_POSITION_INT":
            speeds.append(np.hypot(x.vx, x.vy) / 100.0)
            return False
        p = lm.decode_setpoint_local(GEO, m.flavour.name, x.x, x.y, m.origin_e7)
        return np.hypot(*(p - goal)) < 0.01

    assert c.wait(reached, 6.0, ["GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"]) is not None
    dt = time.monotonic() - t0
    assert dt >= 3.0 / PARAMS.max_speed_mps * 0.9, dt
    assert max(speeds) <= PARAMS.max_speed_mps + 0.011 and max(speeds) > 1.5
    # GLOBAL_INT target, relative altitude frame, climb to 8 m
    s.stop()
    goal2 = np.array([START[0] + 1.0, START[1] - 2.0])
    lat, lon = lm.encode_setpoint_global(GEO, goal2)

    def send_global(mv):
        mv.set_position_target_global_int_send(0, 1, 1, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, MASK_POS, lat, lon, 8.0, 0, 0, 0, 0, 0, 0, 0, 0)

    s = Streamer(c, send_global)
    q = GEO.quantize_xy_global(goal2)
    ok = c.wait(
        lambda x: np.hypot(*(lm.decode_setpoint_local(GEO, m.flavour.name, x.x, x.y, m.origin_e7) - q)) < 1e-3 and abs(x.z + 8.0) < 1e-3,
        6.0, ["LOCAL_POSITION_NED"],
    )
    assert ok is not None
    np.testing.assert_allclose(m.state.pos[0], q, atol=1e-3)
    # proof of life: stop the stream -> leaves OFFBOARD after COM_OF_LOSS_T (1 s)
    s.stop()
    t_stop = time.monotonic()
    hb = c.wait(lambda x: x.custom_mode != px4_custom_mode(6), 3.0, ["HEARTBEAT"])
    lost = time.monotonic() - t_stop
    assert hb is not None and FLAVOURS["px4"].mode_name(hb.custom_mode) == "LOITER"
    assert 0.9 <= lost <= 2.2, lost  # 1 s timeout + up to 1 s heartbeat period
    assert m.mode == "LOITER"
    assert any("no offboard" in t for t in c.texts)


def test_px4_takes_off_in_offboard_on_a_setpoint_above_ardupilot_waits_for_takeoff(rig):
    """Armed on the ground in OFFBOARD, a PX4 climbs to the altitude of its position setpoint
    and stays in OFFBOARD. ArduCopter armed in GUIDED does not move without NAV_TAKEOFF."""
    m, c = rig("px4")
    s = Streamer(c, local_sender([np.array(START)], 4.0, m))
    try:
        time.sleep(0.3)
        assert c.cmd(176, 1, 6).result == mav.MAV_RESULT_ACCEPTED
        assert c.cmd(400, 1).result == mav.MAV_RESULT_ACCEPTED
        assert wait_until(lambda: abs(m.alt_m - 4.0) < 1e-6 and m.airborne(), 5.0), m.alt_m
        assert m.mode == "OFFBOARD"
    finally:
        s.stop()
    a, ca = rig("ardupilot", prearm_delay_s=0.0)
    assert ca.cmd(176, 1, 4).result == mav.MAV_RESULT_ACCEPTED  # GUIDED
    assert ca.cmd(400, 1).result == mav.MAV_RESULT_ACCEPTED
    s = Streamer(ca, local_sender([np.array(START)], 4.0, a))
    try:
        time.sleep(1.0)
        assert a.alt_m == 0.0 and a.on_ground()
    finally:
        s.stop()


def ask(c: Client, **interval_s: float) -> None:
    """SET_MESSAGE_INTERVAL for each message (as a client must: ArduPilot streams nothing unasked)."""
    for name, dt in interval_s.items():
        msg_id = getattr(mav, f"MAVLINK_MSG_ID_{name}")
        assert c.cmd(511, msg_id, dt * 1e6).result == mav.MAV_RESULT_ACCEPTED, name


def test_ardupilot_streams_nothing_until_asked(rig):
    """Measured on ArduCopter SITL: a new link gets HEARTBEAT (and STATUSTEXT, and answers) only."""
    m, c = rig("ardupilot", prearm_delay_s=0.0)
    seen: set[str] = set()
    end = time.monotonic() + 1.5
    while time.monotonic() < end:
        msg = c.c.recv_match(blocking=True, timeout=0.05)
        if msg is not None:
            seen.add(msg.get_type())
    assert seen <= {"HEARTBEAT", "STATUSTEXT"}, seen
    ask(c, GPS_RAW_INT=0.2, SERVO_OUTPUT_RAW=0.2)
    assert c.recv(["GPS_RAW_INT"], 1.0, lambda g: g.fix_type >= 3) is not None
    assert c.recv(["SERVO_OUTPUT_RAW"], 1.0) is not None
    assert c.cmd(511, mav.MAVLINK_MSG_ID_GPS_RAW_INT, -1).result == mav.MAV_RESULT_ACCEPTED  # off again
    time.sleep(0.3)
    assert c.count("GPS_RAW_INT", 0.8) == 0


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_a_global_target_with_its_altitude_masked_is_ignored(rig, flavour):
    """PX4 (mavlink_receiver: the position only if none of x, y, z is masked) and ArduCopter
    alike drop a SET_POSITION_TARGET_GLOBAL_INT whose z is masked; with z it is taken."""
    m, c = rig(flavour)
    lat, lon = lm.encode_setpoint_global(GEO, np.array(START) + 1.0)
    before = m.counters["setpoint_ignored"]
    c.c.mav.set_position_target_global_int_send(0, 1, 1, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, MASK_POS | 0b100,
                                                lat, lon, 8.0, 0, 0, 0, 0, 0, 0, 0, 0)
    assert wait_until(lambda: m.counters["setpoint_ignored"] == before + 1, 2.0)
    assert m.last_setpoint is None
    c.c.mav.set_position_target_global_int_send(0, 1, 1, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, MASK_POS,
                                                lat, lon, 8.0, 0, 0, 0, 0, 0, 0, 0, 0)
    assert wait_until(lambda: m.last_setpoint is not None, 2.0)
    assert m.counters["setpoint_ignored"] == before + 1


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_a_local_target_that_names_no_place_is_dropped_and_counted(rig, flavour):
    """NaN or infinite x/y, or a point beyond the globe's far side on the flavour's map, is
    counted and dropped, and the mock keeps going: the next good one is taken."""
    m, c = rig(flavour)
    for x, y in ((float("nan"), 0.0), (0.0, float("inf")), (3e7, 0.0)):
        c.c.mav.set_position_target_local_ned_send(0, 1, 1, mav.MAV_FRAME_LOCAL_NED, MASK_POS, x, y, -4.0,
                                                   0, 0, 0, 0, 0, 0, 0, 0)
    assert wait_until(lambda: m.counters["setpoint_bad_value"] == 3, 2.0), m.counters
    assert m.counters["handler_error"] == 0
    assert m.last_setpoint is None
    n, e = lm.encode_setpoint_local(GEO, flavour, np.array(START) + 1.0, m.origin_e7)
    c.c.mav.set_position_target_local_ned_send(0, 1, 1, mav.MAV_FRAME_LOCAL_NED, MASK_POS, n, e, -4.0,
                                               0, 0, 0, 0, 0, 0, 0, 0)
    assert wait_until(lambda: m.last_setpoint is not None, 2.0)
    np.testing.assert_allclose(m.last_setpoint[0], np.array(START) + 1.0, atol=1e-5)


def test_px4_sends_statustext_only_to_a_link_that_has_heard_a_gcs_heartbeat(rig):
    """Measured on PX4 SIH (and in its STATUSTEXT code, `is_gcs_connected`): an onboard
    controller's heartbeat gets no STATUSTEXT, so an arm refused comes without its reason; a
    GCS heartbeat on the link, and the texts come."""
    from sim_bridge.faults import Faults

    m, c = rig("px4", gcs=False, faults=Faults(arm_refusal="Arming denied: Resolve system health failures first"))
    c.c.mav.heartbeat_send(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    assert c.cmd(400, 1).result != mav.MAV_RESULT_ACCEPTED
    c.count("STATUSTEXT", 0.5)
    assert c.recv(["STATUSTEXT"], 0.5) is None and not c.texts
    c.heartbeat()
    assert c.cmd(400, 1).result != mav.MAV_RESULT_ACCEPTED
    c.recv(["STATUSTEXT"], 1.0)  # (the text may come before the ack: every one read is kept)
    assert any("Arming denied" in t for t in c.texts), c.texts


def test_px4_never_sends_gps_global_origin(rig):
    """Measured on PX4 SIH: GPS_GLOBAL_ORIGIN only when the origin changes; not unasked, not on a
    stream PX4 accepted. HOME_POSITION, GPS_RAW_INT and SERVO_OUTPUT_RAW stream unasked."""
    m, c = rig("px4")
    assert c.recv(["HOME_POSITION"], 3.0) is not None
    assert c.recv(["GPS_RAW_INT"], 3.0) is not None
    assert c.recv(["SERVO_OUTPUT_RAW"], 3.0) is not None
    ask(c, GPS_GLOBAL_ORIGIN=0.1)
    c.cmd(512, mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
    assert c.count("GPS_GLOBAL_ORIGIN", 1.0) == 0


def test_px4_takeoff_with_finite_lat_lon_never_leaves_the_ground(rig):
    """NAV_TAKEOFF with param5/6 = 0: PX4 takes them as latitude 0, longitude 0. It accepts,
    enters AUTO.TAKEOFF, never climbs, and disarms after COM_DISARM_PRFLT."""
    m, c = rig("px4")
    m.set_param("COM_DISARM_PRFLT", 1.0)
    assert c.cmd(400, 1).result == mav.MAV_RESULT_ACCEPTED
    assert c.cmd(22, 0, 0, 0, float("nan"), 0.0, 0.0, GEO.alt0_m + 5.0).result == mav.MAV_RESULT_ACCEPTED
    assert wait_until(lambda: m.mode == "TAKEOFF", 1.0)
    assert c.recv(["STATUSTEXT"], 3.0, lambda t: "preflight disarming" in t.text) is not None
    assert not m.armed and m.alt_m == 0.0


def _first(c, mtype, pred, timeout):
    return c.recv([mtype], timeout, pred)


def test_ardupilot_start_up_comes_in_stages(rig):
    """As the ArduCopter SITL (its tlog): GLOBAL_POSITION_INT of all zeros and no fix, then a
    3D fix (at FIX_AT of the delay), then the EKF origin with home (ORIGIN_AT), and only at the
    end the EKF uses GPS: LOCAL_POSITION_NED, GUIDED and arming. Each bound is read from the
    messages' own boot stamps, so a loaded machine cannot move it."""
    from sim_bridge.flavours import ArduPilot

    m, c = rig("ardupilot", prearm_delay_s=100.0)
    # the delay, set from the mock's clock now (the first heartbeat takes up to a second): its
    # fix at least 0.4 s ahead, whatever the start took
    delay = m.prearm_delay_s = max(3.0, (m.uptime_s() + 0.4) / ArduPilot.FIX_AT)
    fix_ms = 1000 * ArduPilot.FIX_AT * delay
    ask(c, GLOBAL_POSITION_INT=0.05, GPS_RAW_INT=0.05, LOCAL_POSITION_NED=0.05, HOME_POSITION=0.1,
        GPS_GLOBAL_ORIGIN=0.1)
    reports = []  # every GLOBAL_POSITION_INT until the first with a place
    placed = _first(c, "GLOBAL_POSITION_INT", lambda g: reports.append(g) or g.lat != 0, 3.0)
    assert placed is not None and (placed.lat, placed.lon) == GEO.to_global_int(START)[:2]
    assert placed.time_boot_ms >= fix_ms and len(reports) >= 2
    assert all((g.lat, g.lon, g.alt, g.relative_alt) == (0, 0, 0, 0) and g.time_boot_ms < fix_ms for g in reports[:-1])
    fix = _first(c, "GPS_RAW_INT", lambda g: g.fix_type >= 3, 3.0)
    assert fix.time_usec >= 1e3 * fix_ms
    home = _first(c, "HOME_POSITION", lambda h: True, 3.0)
    assert home.time_usec >= 1e6 * ArduPilot.ORIGIN_AT * delay
    assert any("origin set" in t for t in c.texts) or c.recv(["STATUSTEXT"], 1.0, lambda t: "origin set" in t.text)
    # origin and home, but no position estimate yet: GUIDED and arming refused (FAILED)
    if m.uptime_s() < delay - 0.3:
        assert c.count("LOCAL_POSITION_NED", 0.1) == 0
        assert c.cmd(176, 1, 4).result == mav.MAV_RESULT_FAILED
        assert c.cmd(400, 1).result == mav.MAV_RESULT_FAILED
        assert "Mode change to GUIDED failed: requires position" in c.texts
        assert "PreArm: Need Position Estimate" in c.texts or c.recv(
            ["STATUSTEXT"], 1.0, lambda t: t.text == "PreArm: Need Position Estimate") is not None
    local = _first(c, "LOCAL_POSITION_NED", lambda x: True, delay + 1.0)
    assert local.time_boot_ms >= 1000 * delay
    assert any("is using GPS" in t for t in c.texts) or c.recv(["STATUSTEXT"], 1.0, lambda t: "is using GPS" in t.text)
    assert c.cmd(176, 1, 4).result == mav.MAV_RESULT_ACCEPTED
    assert c.cmd(400, 1).result == mav.MAV_RESULT_ACCEPTED


def test_px4_refuses_to_arm_until_its_heading_is_stable(rig):
    """A fresh PX4 (SIH): "Preflight Fail: heading estimate not stable", and Commander answers a
    denied arm, as a denied mode, with TEMPORARILY_REJECTED; the arm is accepted once the
    estimate settles (the mock's prearm_delay_s of its own clock)."""
    m, c = rig("px4", prearm_delay_s=1.5)
    ask(c, LOCAL_POSITION_NED=0.05)
    s = Streamer(c, local_sender([np.array(START)], 5.0, m))
    try:
        time.sleep(0.3)
        assert c.cmd(176, 1, 6).result == mav.MAV_RESULT_ACCEPTED
        refused = c.cmd(400, 1)
        assert refused.result == mav.MAV_RESULT_TEMPORARILY_REJECTED and m.uptime_s() < 1.5
        assert any("heading estimate not stable" in t for t in c.texts) or c.recv(
            ["STATUSTEXT"], 1.0, lambda t: "heading estimate not stable" in t.text)
        assert not m.armed
        while m.uptime_s() < 1.5:
            time.sleep(0.05)
        assert c.cmd(400, 1).result == mav.MAV_RESULT_ACCEPTED and m.armed
    finally:
        s.stop()


def test_ardupilot_prearm_guided_takeoff_servo_sprayer(rig):
    m, c = rig("ardupilot", prearm_delay_s=2.0)
    ask(c, LOCAL_POSITION_NED=0.1, GLOBAL_POSITION_INT=0.1, GPS_GLOBAL_ORIGIN=0.5, SERVO_OUTPUT_RAW=0.2)
    # before the EKF origin: no LOCAL_POSITION_NED, arming refused with a PreArm reason
    assert c.count("LOCAL_POSITION_NED", 0.3) == 0
    ack = c.cmd(400, 1)
    assert ack.result == mav.MAV_RESULT_FAILED
    assert c.cmd(176, 1, 4).result == mav.MAV_RESULT_FAILED  # GUIDED needs a position estimate
    assert m.uptime_s() < 2.0
    assert any(t.startswith("PreArm") for t in c.texts) or c.recv(["STATUSTEXT"], 1.0, lambda t: t.text.startswith("PreArm"))
    origin = c.recv(["GPS_GLOBAL_ORIGIN"], 3.0)
    assert origin is not None
    assert (origin.latitude, origin.longitude) == GEO.to_global_int(START)[:2]
    # the EKF uses GPS a while after its origin is set (test_ardupilot_start_up_comes_in_stages)
    assert c.recv(["STATUSTEXT"], 3.0, lambda t: "is using GPS" in t.text) is not None
    assert c.count("LOCAL_POSITION_NED", 0.5) >= 3
    # RTL is not an armable mode
    assert c.cmd(176, 1, 6).result == mav.MAV_RESULT_ACCEPTED
    assert c.cmd(400, 1).result == mav.MAV_RESULT_FAILED
    assert any("Mode not armable" in t for t in c.texts) or c.recv(["STATUSTEXT"], 1.0, lambda t: "Mode not armable" in t.text)
    assert c.cmd(176, 1, 4).result == mav.MAV_RESULT_ACCEPTED
    assert c.cmd(22, 0, 0, 0, 0, 0, 0, 4.0).result == mav.MAV_RESULT_FAILED  # not armed yet
    assert c.cmd(400, 1).result == mav.MAV_RESULT_ACCEPTED
    assert c.cmd(22, 0, 0, 0, 0, 0, 0, 4.0).result == mav.MAV_RESULT_ACCEPTED  # relative altitude
    gp = c.wait(lambda x: x.get_type() == "GLOBAL_POSITION_INT" and x.relative_alt == 4000, 3.0, ["GLOBAL_POSITION_INT"])
    assert gp is not None and gp.alt == 492000
    assert m.mode == "GUIDED"
    # DO_SET_SERVO: refused on a motor output, accepted on the spray output (SERVO9_FUNCTION = 0)
    assert c.cmd(183, 1, 1500).result == mav.MAV_RESULT_DENIED
    assert any("already in use" in t for t in c.texts) or c.recv(["STATUSTEXT"], 1.0, lambda t: "already in use" in t.text)
    assert c.cmd(183, 9, 1500).result == mav.MAV_RESULT_ACCEPTED
    raw = c.recv(["SERVO_OUTPUT_RAW"], 2.0, lambda r: r.servo9_raw == 1500)
    assert raw is not None and raw.servo1_raw == 1500
    time.sleep(0.2)
    assert m.spray_rate_actual == pytest.approx(5.0)  # 1500 µs of 1000..2000 = half of the pump's 10/s
    assert c.cmd(183, 9, 1000).result == mav.MAV_RESULT_ACCEPTED
    # Sprayer library on output 9: SPRAY_ENABLE, SERVO9_FUNCTION=22
    assert c.set_param("SERVO9_FUNCTION", 22, mav.MAV_PARAM_TYPE_INT16).param_value == 22
    assert c.set_param("SPRAY_ENABLE", 1, mav.MAV_PARAM_TYPE_INT8).param_value == 1
    assert c.cmd(183, 9, 1500).result == mav.MAV_RESULT_DENIED  # now in use by the sprayer
    assert c.cmd(216, 1).result == mav.MAV_RESULT_ACCEPTED
    time.sleep(0.5)
    assert m.servo_pwm[8] == 1000 and m.spray_rate_actual == 0.0  # hovering: below SPRAY_SPEED_MIN
    # fly at the 2 m/s limit: pump % = 200 cm/s × 10 % per m/s = 20 %
    goal = np.array([START[0] + 30.0, START[1]])
    n, e = lm.encode_setpoint_local(GEO, m.flavour.name, goal, m.origin_e7)
    c.c.mav.set_position_target_local_ned_send(0, 1, 1, mav.MAV_FRAME_LOCAL_NED, MASK_POS, float(n), float(e), -4.0, 0, 0, 0, 0, 0, 0, 0, 0)
    raw = c.recv(["SERVO_OUTPUT_RAW"], 3.0, lambda r: r.servo9_raw == 1200)
    assert raw is not None
    assert m.spray_rate_actual == pytest.approx(2.0)
    # z masked: ArduCopter ignores the whole target
    c.c.mav.set_position_target_local_ned_send(0, 1, 1, mav.MAV_FRAME_LOCAL_NED, MASK_POS | 0b100, 0.0, 0.0, -4.0, 0, 0, 0, 0, 0, 0, 0, 0)
    time.sleep(0.2)
    np.testing.assert_allclose(m.target_xy, lm.decode_setpoint_local(GEO, m.flavour.name, n, e, m.origin_e7))
    # hover with SPRAY_SPEED_MIN=0 and SPRAY_PUMP_MIN=5 %: sprays 5 %
    c.set_param("SPRAY_SPEED_MIN", 0, mav.MAV_PARAM_TYPE_INT16)
    c.set_param("SPRAY_PUMP_MIN", 5, mav.MAV_PARAM_TYPE_INT8)
    here = m.state.pos[0].copy()
    n, e = lm.encode_setpoint_local(GEO, m.flavour.name, here, m.origin_e7)
    c.c.mav.set_position_target_local_ned_send(0, 1, 1, mav.MAV_FRAME_LOCAL_NED, MASK_POS, float(n), float(e), -4.0, 0, 0, 0, 0, 0, 0, 0, 0)
    time.sleep(1.0)
    assert np.hypot(*m.state.vel[0]) < 1e-3
    assert m.servo_pwm[8] == 1050 and m.spray_rate_actual == pytest.approx(0.5)
    assert c.cmd(216, 0).result == mav.MAV_RESULT_ACCEPTED
    time.sleep(0.1)
    assert m.servo_pwm[8] == 1000


def test_ardupilot_gcs_failsafe_rtl_and_land(rig):
    m, c = rig("ardupilot", prearm_delay_s=0.2)
    time.sleep(0.3)
    c.set_param("FS_GCS_ENABLE", 1, mav.MAV_PARAM_TYPE_INT8)
    c.set_param("FS_GCS_TIMEOUT", 1.0)
    assert c.cmd(176, 1, 4).result == mav.MAV_RESULT_ACCEPTED
    assert c.cmd(400, 1).result == mav.MAV_RESULT_ACCEPTED
    assert c.cmd(22, 0, 0, 0, 0, 0, 0, 3.0).result == mav.MAV_RESULT_ACCEPTED
    goal = np.array([START[0] + 2.0, START[1]])
    n, e = lm.encode_setpoint_local(GEO, m.flavour.name, goal, m.origin_e7)
    end = time.monotonic() + 2.0
    while time.monotonic() < end:  # heartbeats as the GCS (sysid 255) keep it in GUIDED
        c.heartbeat()
        c.c.mav.set_position_target_local_ned_send(0, 1, 1, mav.MAV_FRAME_LOCAL_NED, MASK_POS, float(n), float(e), -3.0, 0, 0, 0, 0, 0, 0, 0, 0)
        c.recv(["X"], 0.2)
    assert m.mode == "GUIDED" and np.hypot(*(m.state.pos[0] - goal)) < 0.05
    t_stop = time.monotonic()
    hb = c.wait(lambda x: x.custom_mode == 6, 3.0, ["HEARTBEAT"])
    assert hb is not None and 0.9 <= time.monotonic() - t_stop <= 2.3
    assert any("GCS Failsafe" in t for t in c.texts) or c.recv(["STATUSTEXT"], 0.5, lambda t: "GCS Failsafe" in t.text)
    # RTL flies home, lands and disarms
    hb = c.wait(lambda x: not x.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED, 6.0, ["HEARTBEAT"])
    assert hb is not None and m.on_ground()
    np.testing.assert_allclose(m.state.pos[0], m.origin_xy, atol=0.06)


def test_lockstep_stepping_is_exact(rig):
    truths = []
    m, c = rig("px4", clock="lockstep", truth_callback=truths.append)
    s, target = px4_airborne(m, c, alt=5.0)
    s.stop()
    np.testing.assert_array_equal(m.state.pos[0], START)  # horizontal state frozen before the start
    period = 0.1
    for msg_id in (mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT):
        ack = c.cmd(mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 5e6)  # 0.2 Hz: as good as none
        assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED
    c.recv(["X"], 0.3)  # what was on the way
    m.begin_lockstep(period)
    # the position on mission time comes at once, not with the next periodic report
    first = c.recv(["LOCAL_POSITION_NED"], 1.0, lambda x: x.time_boot_ms == 0)
    assert first is not None
    rng = np.random.default_rng(3)
    ref = vmodel.VehicleState.at_rest(np.array([START]), np.inf)
    c.c.mav.set_position_target_local_ned_send(999, 1, 1, mav.MAV_FRAME_LOCAL_NED, MASK_POS, 0.0, 0.0, -5.0, 0, 0, 0, 0, 0, 0, 0, 0)
    time.sleep(0.1)
    assert m.tick == 0 and not truths  # a wrong stamp only updates the target
    for k in range(30):
        sp = np.array(START) + rng.uniform(-1.0, 1.0, 2)
        rate = float(rng.uniform(0, 12))
        a = lm.spray_to_actuator(rate, PARAMS.pump_max_rate)
        c.cmd(187, float(a), float("nan"), float("nan"), float("nan"), float("nan"), float("nan"), 0)
        n, e = lm.encode_setpoint_local(GEO, m.flavour.name, sp, m.origin_e7)
        stamp = round(k * period * 1000)
        c.c.mav.set_position_target_local_ned_send(stamp, 1, 1, mav.MAV_FRAME_LOCAL_NED, MASK_POS, float(n), float(e), -5.0, 0, 0, 0, 0, 0, 0, 0, 0)
        lp = c.recv(["LOCAL_POSITION_NED"], 2.0, lambda x: x.time_boot_ms == round((k + 1) * period * 1000))
        assert lp is not None, k
        ref, actual = vmodel.step(
            ref, lm.roundtrip_setpoint(GEO, sp, m.origin_e7, "local_ned", m.flavour.name), np.array([lm.roundtrip_spray(rate, "px4", None, 10.0)]), period, PARAMS
        )
        tr = truths[-1]
        assert tr.tick == k + 1 and tr.t_s == pytest.approx((k + 1) * period)
        assert (tr.east_m, tr.north_m) == tuple(ref.pos[0]) and (tr.vel_e, tr.vel_n) == tuple(ref.vel[0])
        assert tr.spray_rate == actual[0] and tr.sprayed_total == ref.sprayed[0]
        np.testing.assert_array_equal(lm.decode_setpoint_local(GEO, m.flavour.name, lp.x, lp.y, m.origin_e7), lm.observe(GEO, ref.pos[0], ref.vel[0], m.origin_e7, "local_ned", m.flavour.name)[0])
    assert len(truths) == 30


def test_lockstep_streams_run_on_mission_time_and_back_on_wall_time_when_the_steps_stop(rig, monkeypatch):
    """A lockstep swarm slower than real time: a stream is due once its interval has passed
    in mission time as well as wall time, so a tick that takes 0.5 s of wall time gets the
    same reports as one that takes 0.1 s. The heartbeat stays on wall time, and every stream
    goes back to wall time once the steps stop (the mission's end, the landing)."""
    import sim_bridge.mock.telemetry as streams

    monkeypatch.setattr(streams, "LOCKSTEP_STREAMS_IDLE_S", 1.0)
    m, c = rig("px4", clock="lockstep")
    s, target = px4_airborne(m, c, alt=5.0)
    s.stop()
    ack = c.cmd(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_SYS_STATUS, 1e5)  # 10 Hz
    assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED
    assert c.count("SYS_STATUS", 1.0) >= 7  # before the start: wall time
    m.begin_lockstep(0.1)
    seen = {"SYS_STATUS": 0, "HEARTBEAT": 0}
    t0 = time.monotonic()
    for k in range(6):  # one step every 0.5 s of wall time: 0.6 s of mission time in 3 s
        c.c.mav.set_position_target_local_ned_send(round(k * 100), 1, 1, mav.MAV_FRAME_LOCAL_NED, MASK_POS,
                                                   0.0, 0.0, -5.0, 0, 0, 0, 0, 0, 0, 0, 0)
        end = t0 + 0.5 * (k + 1)
        while time.monotonic() < end:
            x = c.c.recv_match(blocking=True, timeout=0.05)
            if x is not None and x.get_type() in seen:
                seen[x.get_type()] += 1
    assert m.tick == 6
    assert 4 <= seen["SYS_STATUS"] <= 8, seen  # about 10 Hz of mission time, not 30 reports
    assert seen["HEARTBEAT"] >= 2, seen  # 1 Hz of wall time
    time.sleep(1.2)  # no step for longer than the idle time: wall time again
    assert c.count("SYS_STATUS", 1.0) >= 7


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_garbage_and_bad_crc_are_counted(rig, flavour):
    m, c = rig(flavour)
    dest = m.local_address
    frame = bytearray(c.c.mav.command_long_encode(1, 1, 31000, 0, 0, 0, 0, 0, 0, 0, 0).pack(c.c.mav))
    bad = bytearray(frame)
    bad[-1] ^= 0xFF  # corrupt the CRC
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(bytes([0x01, 0x02, 0x03, 0x55] * 10), dest)
        s.sendto(bytes(bad), dest)
        s.sendto(bytes(frame[:10]), dest)  # truncated
        s.sendto(c.c.mav.mission_ack_encode(1, 1, 0).pack(c.c.mav), dest)  # valid but unhandled type
    time.sleep(0.3)
    assert m.counters["bad_frame"] == 3
    assert m.counters["unknown_type"] == 1
    assert c.cmd(176, 1, 4, 3 if flavour == "px4" else 0) is not None  # still answering


def test_signing(rig):
    key = bytes(range(32))
    m, c = rig("px4", signing_key=key, client_key=key)
    hb = c.recv(["HEARTBEAT"], 2.0)
    assert hb is not None and hb.get_signed()
    assert c.cmd(31000).result == mav.MAV_RESULT_UNSUPPORTED  # signed: accepted and answered
    before = m.counters["signing_rejected"]
    # unsigned peer
    plain = mavutil.mavlink_connection(f"udpout:{m.local_address[0]}:{m.local_address[1]}", source_system=254)
    wrong = mavutil.mavlink_connection(f"udpout:{m.local_address[0]}:{m.local_address[1]}", source_system=253)
    wrong.setup_signing(bytes(32), sign_outgoing=True)
    try:
        for peer in (plain, wrong):
            peer.mav.command_long_send(1, 1, 31002, 0, 0, 0, 0, 0, 0, 0, 0)
        time.sleep(0.3)
        assert m.counters["signing_rejected"] == before + 2
        assert m.counters["cmd_31002"] == 0
        assert m.counters["cmd_31000"] == 1
    finally:
        plain.close()
        wrong.close()


def test_mock_group_runs_each_mock_as_alone():
    """MockGroup (what sim_bridge uses): several mocks on one receive and one timer thread,
    each still its own vehicle: own sysid, own stream, own ACKs, own physics."""
    ports = [free_udp_port(), free_udp_port()]
    mocks = [MockAutopilot(vehicle_id=i + 1, flavour=fl, port=p, start_xy=START, geo=GEO, params=PARAMS, sysid=10 + i)
             for i, (fl, p) in enumerate(zip(("px4", "ardupilot"), ports))]
    clients = [Client(p, target=10 + i) for i, p in enumerate(ports)]
    group = MockGroup(mocks, 50.0).start()
    try:
        names = [t.name for t in threading.enumerate()]
        assert names.count("mocks-rx") == 1 and names.count("mocks-tick") == 1
        assert not [n for n in names if n.startswith(("mock1-", "mock2-"))]  # not two threads per mock
        for i, (c, fl) in enumerate(zip(clients, ("px4", "ardupilot"))):
            hb = c.recv(["HEARTBEAT"], 3.0, lambda m: m.get_srcSystem() == 10 + i)
            assert hb is not None and hb.autopilot == FLAVOURS[fl].autopilot
            ack = c.cmd(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_VFR_HUD, 1e5)
            assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED
            assert c.count("VFR_HUD", 1.0) >= 5  # 10 Hz requested, streamed by the shared timer
    finally:
        group.stop()
        for c in clients:
            c.close()
    assert all(m._sock is None for m in mocks)


@pytest.mark.parametrize("flavour, param, text", [("ardupilot", "DISARM_DELAY", "Disarming motors"),
                                                  ("px4", "COM_DISARM_PRFLT", "Disarmed by auto preflight disarming")])
def test_a_vehicle_armed_that_does_not_take_off_disarms_itself(rig, flavour, param, text):
    """As the real firmware (ArduCopter 4.7 armed in GUIDED, PX4 SIH in AUTO.LOITER, both with
    no take-off: disarmed 10 s of their time later, with these texts, 2026-12-25): armed on the
    ground for the parameter's seconds, the mock disarms; one that takes off at once does not."""
    m, c = rig(flavour, prearm_delay_s=0.0)
    m.set_param(param, 1.0)
    mode = (1, 4) if flavour == "ardupilot" else (1, 4, 3)  # GUIDED; PX4: AUTO.LOITER (main 4, sub 3)
    assert c.cmd(176, *mode).result == mav.MAV_RESULT_ACCEPTED
    assert c.cmd(400, 1).result == mav.MAV_RESULT_ACCEPTED
    t0 = time.monotonic()
    assert c.recv(["STATUSTEXT"], 4.0, lambda t: text in t.text) is not None, c.texts
    assert not m.armed and 0.5 <= time.monotonic() - t0 <= 3.0  # (1 s after the arm, less its ACK's way back)
    # armed and taking off at once: still armed, in the air, after the delay
    assert c.cmd(400, 1).result == mav.MAV_RESULT_ACCEPTED
    alt7 = 5.0 if flavour == "ardupilot" else GEO.alt0_m + 5.0  # ArduPilot: relative; PX4: AMSL
    nan = float("nan")
    assert c.cmd(22, 0, 0, 0, nan, nan, nan, alt7).result == mav.MAV_RESULT_ACCEPTED
    time.sleep(1.5)
    assert m.armed and not m.on_ground(), (m.armed, m.landed_state)
