"""MAVLink 2 signing end to end with the generated per-vehicle key: the real mock autopilot
(sim_bridge.MockAutopilot) and the agent's pymavlink backend over loopback UDP."""

from __future__ import annotations

import os
import time

os.environ.setdefault("MAVLINK20", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from ground_station.keys import generate_bundle  # noqa: E402
from onboard.autopilot import AutopilotTimeout, CommandTimeout, open_autopilot  # noqa: E402
from sim_bridge import MockAutopilot  # noqa: E402
from sprayswarm.config import load_mission_text  # noqa: E402
from sprayswarm.signing import load_signing_key  # noqa: E402
from tests.helpers import free_udp_port, wait_until  # noqa: E402

pytestmark = pytest.mark.timeout(60)
np.seterr(all="raise", under="ignore")

ALT = 4.0
START = (0.3, 0.4)


def mission_for(port: int, key_file=None):
    key_line = f'signing_key_file = "{key_file}"' if key_file else ""
    return load_mission_text(f"""
name = "signing"
[domain]
width_m = 2.0
height_m = 2.0
[[vehicles]]
id = 2
start_east_m = {START[0]}
start_north_m = {START[1]}
flavour = "px4"
mavlink_port = {port}
{key_line}
""")


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    base = tmp_path_factory.mktemp("sign")
    m = mission_for(14000)
    return generate_bundle(m, base / "ours").bundle, generate_bundle(m, base / "other").bundle


@pytest.fixture
def rig():
    """make(mock_key_file, link_key_file) -> (mock, link); both closed afterwards."""
    made = []

    def make(mock_key, link_key):
        port = free_udp_port()
        mock = MockAutopilot.from_mission(mission_for(port, mock_key), 2, clock="realtime", prearm_delay_s=0.0)
        made.append(mock.start())
        m = mission_for(port, link_key)
        link = open_autopilot(m.vehicles[0], m, command_timeout_s=0.3, command_retries=1)
        made.append(link)
        return mock, link

    yield make
    for obj in reversed(made):
        obj.close() if hasattr(obj, "close") else obj.stop()


def test_generated_key_is_loaded_by_both_sides(bundle):
    ours, _ = bundle
    kf = ours.signing_key_file(2)
    m = mission_for(14001, kf)
    mock = MockAutopilot.from_mission(m, 2)  # not started: only its key is inspected
    assert mock.signing_key == load_signing_key(kf) and len(mock.signing_key) == 32


def test_same_key_arms_and_flies(bundle, rig):
    ours, _ = bundle
    kf = ours.signing_key_file(2)
    mock, link = rig(kf, kf)
    link.connect(5)
    link.wait_ready(5)
    t = link.preflight(ALT, START)
    assert t.armed and t.mode == "OFFBOARD" and mock.armed
    target = (1.2, 0.9)
    link.send_setpoint(target, ALT, 0)
    assert wait_until(lambda: np.hypot(*(np.array(link.telemetry().position_xy_m) - target)) < 0.05, 8.0)
    assert mock.counters["signing_rejected"] == 0
    assert link.counters.bad_signature == 0
    assert mock.counters["cmd_400"] >= 1  # COMPONENT_ARM_DISARM was accepted as signed


def test_unsigned_agent_is_ignored_by_signing_autopilot(bundle, rig):
    ours, _ = bundle
    mock, link = rig(ours.signing_key_file(2), None)
    link.connect(5)  # an unsigned link still reads the mock's signed heartbeats
    with pytest.raises(CommandTimeout):
        link.arm()
    assert not mock.armed
    assert mock.counters["cmd_400"] == 0
    assert mock.counters["signing_rejected"] >= 2  # the arm command and its retry
    link.send_setpoint((1.5, 1.5), ALT, 0)
    time.sleep(0.3)
    assert mock.setpoints_received == 0 and np.array_equal(mock.target_xy, np.array(START))


def test_wrong_key_is_rejected_both_ways(bundle, rig):
    ours, other = bundle
    mock, link = rig(ours.signing_key_file(2), other.signing_key_file(2))
    assert load_signing_key(ours.signing_key_file(2)) != load_signing_key(other.signing_key_file(2))
    with pytest.raises(AutopilotTimeout):
        link.connect(1.0)  # every heartbeat fails the signature check on the agent side
    assert link.counters.bad_signature > 0 and link.counters.received == 0
    with pytest.raises(CommandTimeout):
        link.arm()
    assert not mock.armed and mock.counters["cmd_400"] == 0
    assert mock.counters["signing_rejected"] >= 2
