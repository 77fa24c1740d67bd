"""MAVSDK 4.x backend (PX4 only) against the real mock autopilot over UDP."""

import os
import time

os.environ.setdefault("MAVLINK20", "1")

import numpy as np
import pytest

pytest.importorskip("mavsdk")

from onboard.autopilot import AutopilotTimeout, UnsupportedAutopilot, open_autopilot  # noqa: E402
from sim_bridge import MockAutopilot  # noqa: E402
from sprayswarm import linkmodel  # noqa: E402
from sprayswarm.config import load_mission_text  # noqa: E402
from sprayswarm.geo import GeoFrame  # noqa: E402
from tests.helpers import free_udp_port, wait_until  # noqa: E402

pytestmark = pytest.mark.timeout(60)
ALT = 4.0


def mission_for(port, flavour="px4", frame="global_int", extra=""):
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
backend = "mavsdk"
mavlink_port = {port}
{extra}
"""
    )


@pytest.fixture
def rig():
    made = []

    def make(frame="global_int", **mock_kw):
        port = free_udp_port()
        m = mission_for(port, frame=frame)
        mock = MockAutopilot.from_mission(m, 3, **mock_kw).start()
        made.append(mock.stop)
        link = open_autopilot(m.vehicles[0], m)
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


def test_refuses_ardupilot_and_signing(tmp_path):
    m = mission_for(free_udp_port(), flavour="ardupilot")
    with pytest.raises(UnsupportedAutopilot, match="PX4 only.*ardupilot"):
        open_autopilot(m.vehicles[0], m)
    kf = tmp_path / "k.bin"
    kf.write_bytes(bytes(32))
    m = mission_for(free_udp_port(), extra=f'signing_key_file = "{kf}"')
    with pytest.raises(UnsupportedAutopilot, match="sign"):
        open_autopilot(m.vehicles[0], m)


def test_px4_preflight_and_setpoints_both_frames(rig):
    for frame in ("global_int", "local_ned"):
        m, mock, link = rig(frame)
        link.set_rates({"GLOBAL_POSITION_INT": 20})
        assert mock._intervals["GLOBAL_POSITION_INT"] == pytest.approx(0.05)
        link.wait_ready(5)
        t = link.preflight(ALT, (0.3, 0.4))
        assert t.mode == "OFFBOARD" and t.armed and mock.mode == "OFFBOARD"
        assert wait_until(lambda: abs(mock.alt_m - ALT) <= 0.05, 2.0), mock.alt_m  # settles at the target
        target = (1.2, 1.0)
        link.send_setpoint(target, ALT)
        geo = GeoFrame.from_mission(m.geo)
        want = linkmodel.roundtrip_setpoint(geo, np.array(target), mock.origin_xy, frame)
        assert wait_until(lambda: np.array_equal(mock.target_xy, want), 2.0)
        assert wait_until(lambda: np.hypot(*(np.array(link.telemetry().position_xy_m) - target)) < 0.02, 5.0)
        time.sleep(1.3)
        assert mock.mode == "OFFBOARD"  # the stream keeps proof of life


def test_spray_via_set_actuator(rig):
    m, mock, link = rig()
    pump = m.vehicle_model.pump_max_rate
    for rate in (0.0, 3.21, pump):
        link.set_spray(rate)
        got = linkmodel.actuator_to_spray(mock.actuator[m.spray.actuator_index - 1], pump)
        assert got == linkmodel.roundtrip_spray(rate, "px4", m.spray, pump)
    assert [a for k, a in enumerate(mock.actuator) if k != m.spray.actuator_index - 1] == [-1.0] * 5
