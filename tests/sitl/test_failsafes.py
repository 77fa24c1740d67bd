"""Failsafes against the real autopilots: the companion computer dies, arming is refused."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from tests.sitl import test_arducopter as ac  # noqa: E402
from tests.sitl import test_px4 as px  # noqa: E402
from tests.sitl.harness import REPO, require_isolated, start_arducopter, start_px4  # noqa: E402
from tests.sitl.missions import home_of, sitl_mission  # noqa: E402


def start_link_agent(mission, vid: int, rate: float) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-m", "tests.sitl.link_agent", str(mission), str(vid), str(rate)],
                         cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = p.stdout.readline()
    if line.strip() != "airborne":
        p.kill()
        raise AssertionError(f"link agent never got airborne: {line}{p.stderr.read()[-2000:]}")
    return p


def watch(conn, sysid: int, seconds: float, pred) -> tuple[float | None, list]:
    """Wall seconds until ``pred(msg)`` holds for a message of ``sysid`` (None if never), and what was seen."""
    seen, t0 = [], time.monotonic()
    while time.monotonic() - t0 < seconds:
        m = conn.recv_match(blocking=True, timeout=0.2)
        if m is None or m.get_srcSystem() != sysid:
            continue
        seen.append(m)
        if pred(m):
            return time.monotonic() - t0, seen
    return None, seen


@pytest.fixture
def sitls():
    require_isolated()
    started = []
    yield started
    for s in started:
        s.stop()


def test_px4_leaves_offboard_when_the_companion_dies(tmp_path, sitls):
    mission = sitl_mission(tmp_path / "m.toml", [{"flavour": "px4", "connection": "udpin:127.0.0.1:14540"}],
                           speedup=px.SPEEDUP, extra="")
    sitls.append(start_px4(tmp_path / "px4", 0, home_of(mission, 0), px.SPEEDUP, {**px.PARAMS, "COM_OF_LOSS_T": 1.0}))
    gcs = mavutil.mavlink_connection("udpin:127.0.0.1:14550")  # PX4's GCS link: an observer that sends nothing
    agent = start_link_agent(mission, 1, 0.5)
    try:
        t, _ = watch(gcs, 1, 5.0, lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == px.PX4_OFFBOARD)
        assert t is not None, "not in OFFBOARD before the kill"
        agent.send_signal(signal.SIGKILL)
        agent.wait(5)
        t, seen = watch(gcs, 1, 15.0 / px.SPEEDUP,
                        lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode != px.PX4_OFFBOARD)
        texts = [m.text for m in seen if m.get_type() == "STATUSTEXT"]
        assert t is not None, f"PX4 stayed in OFFBOARD after its companion died: {texts}"
        assert t * px.SPEEDUP < 1.0 + 3.0, t  # COM_OF_LOSS_T, plus the observer's heartbeat period
        pump = [m.servo5_raw for m in seen if m.get_type() == "SERVO_OUTPUT_RAW"]
        print(f"PX4 left OFFBOARD {t:.1f} s after the kill ({texts}); pump output after: {sorted(set(pump))}")
    finally:
        agent.kill()
        gcs.close()


def test_arducopter_gcs_failsafe_returns_with_the_pump_off(tmp_path, sitls):
    mission = sitl_mission(tmp_path / "m.toml", [{"flavour": "ardupilot", "connection": "tcp:127.0.0.1:5760"}],
                           speedup=ac.SPEEDUP)
    sitls.append(start_arducopter(tmp_path / "copter", 0, 1, home_of(mission, 0), ac.SPEEDUP, ac.PARAMS))
    agent = start_link_agent(mission, 1, 0.5)
    obs = mavutil.mavlink_connection("tcp:127.0.0.1:5762", source_system=200)  # SERIAL1: another port, no heartbeats
    try:
        for msg_id in (mavutil.mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, mavutil.mavlink.MAVLINK_MSG_ID_HEARTBEAT):
            obs.mav.command_long_send(1, 1, 511, 0, msg_id, 2e5, 0, 0, 0, 0, 0)
        t, _ = watch(obs, 1, 10.0, lambda m: m.get_type() == "SERVO_OUTPUT_RAW" and m.servo9_raw > 1000)
        assert t is not None, "the pump was never on"
        agent.send_signal(signal.SIGKILL)
        agent.wait(5)
        t, seen = watch(obs, 1, 30.0 / ac.SPEEDUP + 5,
                        lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode in (ac.COPTER_RTL, ac.COPTER_LAND))
        texts = [m.text for m in seen if m.get_type() == "STATUSTEXT"]
        assert t is not None, f"no GCS failsafe after the companion died: {texts}"
        t_off, after = watch(obs, 1, 3.0, lambda m: m.get_type() == "SERVO_OUTPUT_RAW" and m.servo9_raw == 1000)
        assert t_off is not None, f"pump still on in RTL: {[m.servo9_raw for m in after if m.get_type() == 'SERVO_OUTPUT_RAW']}"
        print(f"ArduCopter failsafe {t:.1f} s after the kill ({texts}); pump off {t_off:.1f} s later")
    finally:
        agent.kill()
        obs.close()


def test_arducopter_misses_an_agent_with_its_own_system_id_beside_a_ground_station_at_255(tmp_path, sitls):
    """The agent sends as 245 (``agent_system_id``, MAV_GCS_SYSID set to it) while a ground
    station at 255, QGC's id, beats on another port of the same autopilot: once the agent is
    killed the firmware's GCS failsafe still takes the vehicle home."""
    mission = sitl_mission(tmp_path / "m.toml", [{"flavour": "ardupilot", "connection": "tcp:127.0.0.1:5760",
                                                 "agent_system_id": 245}], speedup=ac.SPEEDUP)
    sitls.append(start_arducopter(tmp_path / "copter", 0, 1, home_of(mission, 0), ac.SPEEDUP,
                                  {**ac.PARAMS, "MAV_GCS_SYSID": 245}))
    agent = start_link_agent(mission, 1, 0.5)
    qgc = mavutil.mavlink_connection("tcp:127.0.0.1:5762", source_system=255, source_component=190)
    try:
        qgc.mav.command_long_send(1, 1, 511, 0, mavutil.mavlink.MAVLINK_MSG_ID_HEARTBEAT, 2e5, 0, 0, 0, 0, 0)
        t, _ = watch(qgc, 1, 10.0, lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == ac.COPTER_GUIDED)
        assert t is not None, "not in GUIDED before the kill"
        agent.send_signal(signal.SIGKILL)
        agent.wait(5)
        t0, t, seen = time.monotonic(), None, []
        while t is None and time.monotonic() - t0 < 30.0 / ac.SPEEDUP + 5:
            qgc.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            t, more = watch(qgc, 1, 0.03, lambda m: m.get_type() == "HEARTBEAT"
                            and m.custom_mode in (ac.COPTER_RTL, ac.COPTER_LAND))
            seen += more
        texts = [m.text for m in seen if m.get_type() == "STATUSTEXT"]
        assert t is not None, f"no GCS failsafe while a ground station at 255 beat on: {texts}"
        print(f"ArduCopter failsafe {time.monotonic() - t0:.1f} s after the kill, a GCS at 255 beating ({texts})")
    finally:
        agent.kill()
        qgc.close()


def test_prearm_refusal_is_reported_with_the_autopilots_own_text(tmp_path, sitls):
    """PX4 refuses to arm below COM_ARM_BAT_MIN: `run` fails in one line carrying PX4's words.
    Its refusal names no check ("Resolve system health failures first", chunked over two
    STATUSTEXTs and joined here); the check ("Low battery") was named once, before the arm
    request, and the line carries it as an earlier warning."""
    mission = sitl_mission(tmp_path / "m.toml", [{"flavour": "px4", "connection": "udpin:127.0.0.1:14540"}],
                           speedup=px.SPEEDUP)
    sitls.append(start_px4(tmp_path / "px4", 0, home_of(mission, 0), px.SPEEDUP,
                           {**px.PARAMS, "COM_ARM_BAT_MIN": 1.5}))
    proc, out = ac.run_mission(tmp_path, mission, timeout_s=300, extra=("--set", "run.autopilot_timeout_s=20"))
    assert proc.returncode != 0
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("error: ") and "arm refused until timeout; the autopilot said: " in last, last
    assert "Arming denied: Resolve system health failures first" in last, last  # both chunks, joined
    # the failed check itself, which PX4 named once (a critical STATUSTEXT) before the arm request
    assert "Low battery" in last, last


def test_arducopter_prearm_failure_is_reported_with_its_own_text(tmp_path, sitls):
    """ArduCopter refuses to arm below BATT_ARM_VOLT: the one-line error carries its PreArm text."""
    mission = sitl_mission(tmp_path / "m.toml", [{"flavour": "ardupilot", "connection": "tcp:127.0.0.1:5760"}],
                           speedup=ac.SPEEDUP)
    sitls.append(start_arducopter(tmp_path / "copter", 0, 1, home_of(mission, 0), ac.SPEEDUP,
                                  {**ac.PARAMS, "BATT_ARM_VOLT": 30.0}))
    proc, out = ac.run_mission(tmp_path, mission, timeout_s=300, extra=("--set", "run.autopilot_timeout_s=20"))
    assert proc.returncode != 0
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("error: ") and "arm refused until timeout; the autopilot said: " in last, last
    assert "PreArm" in last and "arming voltage" in last.lower(), last
