"""Fault injection on the mock, observed from a real pymavlink peer."""

from __future__ import annotations

import os
import time

os.environ["MAVLINK20"] = "1"
import pytest  # noqa: E402
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mav  # noqa: E402

from sim_bridge import Faults, MockAutopilot  # noqa: E402
from sim_bridge.faults import FaultError  # noqa: E402
from sprayswarm.geo import GeoFrame  # noqa: E402
from tests.helpers import free_udp_port  # noqa: E402

pytestmark = pytest.mark.timeout(60)
GEO = GeoFrame(47.397742, 8.545594, 488.0)


@pytest.fixture
def rig():
    made = []

    def make(faults: Faults, flavour="px4"):
        port = free_udp_port()
        m = MockAutopilot(vehicle_id=1, flavour=flavour, port=port, start_xy=(1, 1), geo=GEO, faults=faults).start()
        c = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
        made.append((m, c))
        assert c.recv_match(type="HEARTBEAT", blocking=True, timeout=3) is not None
        return m, c

    yield make
    for m, c in made:
        c.close()
        m.stop()


def count(c, mtype, seconds):
    n, end = 0, time.monotonic() + seconds
    while time.monotonic() < end:
        x = c.recv_match(blocking=True, timeout=0.05)
        if x is not None and x.get_type() == mtype:
            n += 1
    return n


def cmd(c, command, *p, timeout=1.0):
    p = list(p) + [0.0] * (7 - len(p))
    c.mav.command_long_send(1, 1, command, 0, *p)
    return c.recv_match(type="COMMAND_ACK", blocking=True, timeout=timeout)


def test_fault_validation():
    with pytest.raises(FaultError, match="drop_out"):
        Faults(drop_out=1.5)
    with pytest.raises(FaultError, match="delay_s"):
        Faults(delay_s=-1)


def test_drop_outgoing_fraction(rig):
    m, c = rig(Faults(drop_out=0.5, seed=1))
    n = count(c, "GLOBAL_POSITION_INT", 2.0)  # 10 Hz nominal -> ~10 of 20
    assert 4 <= n <= 16, n
    assert m.counters["dropped_out"] > 0


def test_drop_incoming(rig):
    f = Faults(seed=2)
    m, c = rig(f)
    f.drop_in = 0.6
    acks = sum(cmd(c, 31000, timeout=0.3) is not None for _ in range(20))
    assert 2 <= acks <= 16, acks
    f.drop_in = 0.0
    assert cmd(c, 31000) is not None


def test_delay(rig):
    f = Faults()
    m, c = rig(f)
    t0 = time.monotonic()
    assert cmd(c, 31000) is not None
    fast = time.monotonic() - t0
    f.delay_s = 0.4
    time.sleep(0.5)
    while c.recv_match(blocking=False) is not None:
        pass
    t0 = time.monotonic()
    ack = cmd(c, 31000, timeout=2.0)
    slow = time.monotonic() - t0
    assert ack is not None and slow >= 0.38 and fast < 0.3, (fast, slow)


def test_refuse_arming_and_battery_low(rig):
    f = Faults(arm_refusal="PreArm: Battery below minimum")
    m, c = rig(f, flavour="ardupilot")
    assert cmd(c, 511, mav.MAVLINK_MSG_ID_SYS_STATUS, 2e5).result == mav.MAV_RESULT_ACCEPTED  # ArduPilot: ask first
    time.sleep(2.2)  # past the default ArduPilot pre-arm delay
    texts = []
    c.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    end, ack = time.monotonic() + 2, None
    while time.monotonic() < end and not (ack and texts):
        x = c.recv_match(type=["COMMAND_ACK", "STATUSTEXT"], blocking=True, timeout=0.1)
        if x is not None and x.get_type() == "STATUSTEXT":
            texts.append(x.text)
        elif x is not None and x.command == 400:
            ack = x
    assert ack.result == mav.MAV_RESULT_FAILED and "PreArm: Battery below minimum" in texts
    assert not m.armed
    f.arm_refusal = None
    assert cmd(c, 176, 1, 5).result == mav.MAV_RESULT_ACCEPTED  # LOITER
    assert cmd(c, 400, 1).result == mav.MAV_RESULT_ACCEPTED
    f.battery_low = True
    s = c.recv_match(type="SYS_STATUS", blocking=True, timeout=3)
    s = c.recv_match(type="SYS_STATUS", blocking=True, timeout=3)
    assert s.battery_remaining <= 10
    hb = c.recv_match(type="HEARTBEAT", blocking=True, timeout=3)
    assert hb.system_status == mav.MAV_STATE_CRITICAL


def test_link_loss_and_recovery(rig):
    f = Faults()
    m, c = rig(f)
    f.link_lost = True
    time.sleep(0.2)
    while c.recv_match(blocking=False) is not None:
        pass
    assert count(c, "HEARTBEAT", 1.5) == 0
    assert cmd(c, 31000, timeout=0.5) is None
    f.link_lost = False
    assert count(c, "HEARTBEAT", 1.5) >= 1
    assert cmd(c, 31000) is not None
