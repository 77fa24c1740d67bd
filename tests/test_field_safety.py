"""Field-trial safety: pre-flight checklist, failsafes, the agent's own geofence, abort,
explicit arming for real autopilots, real vehicles flown from telemetry, and a run with
the full security bundle (mTLS + ACL + signed MAVLink)."""

import json
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from ground_station.mission_run import RunOptions, run_mission, with_free_ports  # noqa: E402
from ground_station.simulate import simulate  # noqa: E402
from onboard.autopilot.base import Telemetry  # noqa: E402
from onboard.preflight import failsafe, fence, format_checklist, preflight_checks, settled_checks  # noqa: E402
from sim_bridge.flavours import px4_custom_mode  # noqa: E402
from sim_bridge.mock import MockAutopilot  # noqa: E402
from sprayswarm.config import load_mission  # noqa: E402
from tests.helpers import wait_until  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
CONFIG = REPO / "config/paper/consensus.toml"
PX4_RTL = px4_custom_mode(4, 5)
PX4_LOITER = px4_custom_mode(4, 3)

GOOD = Telemetry(position_xy_m=(0.3, 0.3), heartbeat_age_s=0.2, gps_fix=3, origin_set=True, home_set=True, home_alt_amsl_m=488.3,
                 battery_pct=95.0)


# ----------------------------------------------------------------------------- pure checks
def test_preflight_checklist_passes_and_names_each_failure():
    m = load_mission(CONFIG)
    v = m.vehicles[0]
    assert all(c.ok for c in preflight_checks(GOOD, m, v, np.array([0.3, 0.3])))
    bad = {
        "heartbeat": replace(GOOD, heartbeat_age_s=float("inf")),
        "gps fix / EKF origin": replace(GOOD, gps_fix=0, origin_set=False),
        "home position": replace(GOOD, home_set=False),
        "battery": replace(GOOD, battery_pct=30.0),
        "vehicle inside geofence": replace(GOOD, position_xy_m=(1.5, 0.3)),
    }
    for name, tel in bad.items():
        failed = [c.name for c in preflight_checks(tel, m, v, np.array([0.3, 0.3])) if not c.ok]
        assert failed == [name]
    text = format_checklist(1, preflight_checks(bad["battery"], m, v, np.array([0.3, 0.3])))
    assert "[ ] battery: 30 % (need 50 %)" in text and "[x] heartbeat" in text


def test_preflight_fails_a_home_off_the_mission_origin_altitude():
    """With geo.alt_reference = "origin" every altitude is above geo.origin_alt_m: a home 40 m
    below it (an origin altitude copied from another site) would fly the vehicle 50 m up; one too close under the flight
    altitude would fly it into the ground. Within the tolerance, the check passes and says by
    how much it is off."""
    m = load_mission(CONFIG, ["geo.alt_reference=origin"])
    v = m.vehicles[0]
    alt0, tol = m.geo.origin_alt_m, m.geo.home_alt_tolerance_m

    def home_check(home_amsl, geo=m.geo):
        mm = m.model_copy(update={"geo": geo})
        tel = replace(GOOD, home_alt_amsl_m=home_amsl)
        return next(c for c in preflight_checks(tel, mm, v, np.array([0.3, 0.3])) if c.name == "home position")

    ok = home_check(alt0 + 0.3)
    assert ok.ok and "+0.30 m from geo.origin_alt_m" in ok.detail
    assert home_check(alt0 - tol + 0.01).ok and home_check(alt0 + tol - 0.01).ok
    far = home_check(alt0 - 40.0)
    assert not far.ok and not far.can_wait and "is geo.origin_alt_m the site's AMSL altitude?" in far.detail
    assert not home_check(alt0 + tol + 0.01).ok
    low = home_check(alt0 + 2.0, m.geo.model_copy(update={"flight_alt_m": 2.5, "home_alt_tolerance_m": 5.0}))
    assert not low.ok and "0.50 m above home (need at least 1 m)" in low.detail
    missing = home_check(None)
    assert not missing.ok and missing.can_wait
    # above the take-off point (the default), the origin's altitude does not enter the flight
    takeoff = m.geo.model_copy(update={"alt_reference": "takeoff"})
    assert home_check(alt0 - 40.0, takeoff).ok and not home_check(None, takeoff).ok


class _FakeTime:
    """A clock that a sleep moves on (settled_checks takes both injected)."""

    def __init__(self):
        self.now = 0.0

    def clock(self):
        return self.now

    def sleep(self, s):
        self.now += s


def test_checks_that_can_pass_by_waiting_are_evaluated_again_and_the_rest_stop_at_once():
    m = load_mission(CONFIG)
    v = m.vehicles[0]
    start = np.array([0.3, 0.3])

    def run(sequence, settle_s=10.0):
        t, seen = _FakeTime(), []

        def evaluate():
            tel = sequence[min(len(seen), len(sequence) - 1)]
            seen.append(tel)
            return preflight_checks(tel, m, v, start)

        checks = settled_checks(evaluate, settle_s, t.clock, t.sleep)
        return [c.name for c in checks if not c.ok], len(seen), t.now

    late = replace(GOOD, heartbeat_age_s=4.1)  # a starved link: the heartbeat comes a moment later
    assert run([late, late, GOOD]) == ([], 3, pytest.approx(0.4))
    no_fix = replace(GOOD, gps_fix=0, origin_set=False, home_set=False)
    assert run([no_fix, GOOD]) == ([], 2, pytest.approx(0.2))
    # still failing at the end of the wait: the last checks, with what failed
    failed, n, waited = run([late])
    assert failed == ["heartbeat"] and 10.0 <= waited <= 10.2 + 1e-9 and n in (51, 52)
    # a battery below the minimum, or a vehicle outside the fence, does not wait
    low = replace(late, battery_pct=30.0)
    assert run([low, GOOD]) == (["heartbeat", "battery"], 1, 0.0)
    assert run([replace(GOOD, position_xy_m=(1.5, 0.3)), GOOD]) == (["vehicle inside geofence"], 1, 0.0)
    # but a battery or position report still to come does
    assert run([replace(GOOD, battery_pct=None, position_xy_m=None), GOOD]) == ([], 2, pytest.approx(0.2))


def test_failsafe_escalates_link_loss_and_covers_battery_tank_abort():
    kw = dict(last_neighbour_rx_s=100.0, link_timeout_s=1.0, battery_pct=80.0, battery_low_pct=20.0,
              tank_left=5.0, aborted=None)
    assert failsafe(now_s=100.5, last_clock_rx_s=100.0, **kw).kind == ""
    held = failsafe(now_s=101.5, last_clock_rx_s=100.0, **kw)
    assert (held.kind, held.action) == ("link_lost", "hold")
    rtl = failsafe(now_s=102.5, last_clock_rx_s=100.0, **kw)
    assert (rtl.kind, rtl.action) == ("link_lost", "rtl")
    assert failsafe(now_s=100.5, last_clock_rx_s=100.0, **{**kw, "battery_pct": 10.0}).kind == "battery_low"
    assert failsafe(now_s=100.5, last_clock_rx_s=100.0, **{**kw, "tank_left": 0.0}).kind == "tank_empty"
    assert failsafe(now_s=100.5, last_clock_rx_s=100.0, **{**kw, "aborted": "op"}).kind == "abort"
    refused = failsafe(now_s=101.5, last_clock_rx_s=100.0, **{**kw, "spray_refused": "DENIED"})
    assert (refused.kind, refused.action) == ("spray_refused", "rtl")  # before a link-loss hold
    # all neighbours silent counts as link loss too; a swarm of one has none to lose
    assert failsafe(now_s=101.5, last_clock_rx_s=101.4, **{**kw, "last_neighbour_rx_s": 100.0}).action == "hold"
    assert failsafe(now_s=105.0, last_clock_rx_s=104.9, **{**kw, "last_neighbour_rx_s": None}).kind == ""


def test_a_vehicle_someone_else_took_is_an_override_that_only_stops_the_spray():
    from onboard.preflight import MODE_GRACE_S

    kw = dict(now_s=100.5, last_clock_rx_s=100.0, last_neighbour_rx_s=100.0, link_timeout_s=1.0, battery_pct=80.0,
              battery_low_pct=20.0, tank_left=5.0, aborted=None, expected_mode="OFFBOARD")
    assert failsafe(**kw, mode="OFFBOARD", mode_off_s=60.0).kind == ""
    # a heartbeat a second late after the agent's own mode change is not someone else's doing
    assert failsafe(**kw, mode="POSCTL", mode_off_s=MODE_GRACE_S - 0.1).kind == ""
    took = failsafe(**kw, mode="POSCTL", mode_off_s=MODE_GRACE_S + 0.1)
    assert (took.kind, took.action) == ("override", "none") and "POSCTL" in took.reason and "OFFBOARD" in took.reason
    # before every other failsafe: an abort or a lost link must not command a vehicle the pilot flies
    assert failsafe(**{**kw, "aborted": "op", "now_s": 110.0}, mode="RTL", mode_off_s=9.0).kind == "override"
    assert failsafe(**kw, mode="OFFBOARD", pump_fault="stuck").kind == "pump_fault"
    assert failsafe(**kw, mode="OFFBOARD", armed=False, mode_off_s=MODE_GRACE_S - 0.1).kind == ""
    assert "disarmed" in failsafe(**kw, mode="OFFBOARD", armed=False, mode_off_s=MODE_GRACE_S + 0.1).reason
    # once the agent has sent its vehicle home, the autopilot's landing and disarm are no override
    assert failsafe(**{**kw, "expected_mode": None}, mode="LAND", armed=False, mode_off_s=60.0).kind == ""


def test_fence_clips_every_setpoint_into_the_domain():
    m = load_mission(CONFIG, ["control.geofence_margin_m=0.05"])
    sp, clipped = fence(np.array([1.3, -0.2]), m)
    assert clipped and np.allclose(sp, [0.95, 0.05])
    sp, clipped = fence(np.array([0.5, 0.5]), m)
    assert not clipped and np.allclose(sp, [0.5, 0.5])


# ----------------------------------------------------------------------------- helpers
def _heartbeat_modes(tlog: Path, sysid: int):
    """(time, custom_mode) of every autopilot heartbeat in a tlog, and the spray commands sent."""
    mlog = mavutil.mavlink_connection(str(tlog))
    modes, sprays = [], []
    while True:
        msg = mlog.recv_match(type=["HEARTBEAT", "COMMAND_LONG"])
        if msg is None:
            break
        if msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == sysid and msg.autopilot != 8:
            modes.append((msg._timestamp, msg.custom_mode))
        elif msg.get_type() == "COMMAND_LONG" and msg.command == mavutil.mavlink.MAV_CMD_DO_SET_ACTUATOR:
            sprays.append((msg._timestamp, msg.param1))
    return modes, sprays


def _start_run(out: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "ground_station", "run", str(CONFIG), "--out", str(out), "--auto-ports", "--quiet",
         *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)


def _wait_flying(out: Path, p: subprocess.Popen, timeout_s: float = 120) -> None:
    deadline = time.monotonic() + timeout_s
    traffic = out / "zenoh_traffic.csv"
    while time.monotonic() < deadline:
        if traffic.exists() and traffic.read_text().count("ClockTick") > 5:
            return
        assert p.poll() is None, p.stderr.read()
        time.sleep(0.3)
    raise AssertionError("mission never started")


def _vehicle_2_external(tmp_path: Path, duration_s: float, starts=None, backend: str = "pymavlink") -> tuple[Path, int]:
    """A real-time paper mission whose vehicle 2 is an autopilot `run` does not start (the test
    starts it, on the returned port): the config file and the port. ``starts``: start positions
    ``{id: (east_m, north_m)}`` that replace the paper's; ``backend``: vehicle 2's agent's."""
    port = with_free_ports(load_mission(CONFIG)).vehicles[1].port
    cfg = tmp_path / "field.toml"
    at = {v.id: (v.start_east_m, v.start_north_m) for v in load_mission(CONFIG).vehicles} | dict(starts or {})
    cfg.write_text(f'extends = "{CONFIG}"\n[run]\nclock = "realtime"\nduration_s = {duration_s}\n'
                   + "".join(f"[[vehicles]]\nid = {v.id}\nstart_east_m = {at[v.id][0]}\n"
                             f"start_north_m = {at[v.id][1]}\n"
                             + (f'connection = "udpin:127.0.0.1:{port}"\nbackend = "{backend}"\n' if v.id == 2 else "")
                             for v in load_mission(CONFIG).vehicles))
    return cfg, port


def _router(out: Path) -> str:
    return load_mission(out / "mission.toml").run.router_listen[0]


# ----------------------------------------------------------------------------- end to end
def test_abort_stops_spraying_and_returns_every_vehicle_to_launch(tmp_path):
    out = tmp_path / "run"
    p = _start_run(out, "--set", "run.duration_s=600")
    try:
        _wait_flying(out, p)
        # a mistyped mission name reached nobody: it said "abort sent" and exited 0
        typo = subprocess.run([sys.executable, "-m", "ground_station", "abort", "--mission", "paper-consensuss",
                               "--router", _router(out)], capture_output=True, text=True, cwd=REPO, timeout=60)
        assert typo.returncode == 1 and "no agent of mission 'paper-consensuss' is live" in typo.stderr, typo
        a = subprocess.run([sys.executable, "-m", "ground_station", "abort", "--mission", "paper-consensus",
                            "--router", _router(out), "--reason", "test abort"],
                           capture_output=True, text=True, cwd=REPO, timeout=60)
        assert a.returncode == 0, a.stderr
        assert "(agents live: vehicles 1-4)" in a.stdout, a.stdout
        stdout, stderr = p.communicate(timeout=90)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, stderr
    assert "aborted by the operator: test abort" in stdout
    for vid in (1, 2, 3, 4):
        modes, sprays = _heartbeat_modes(out / "tlogs" / f"uav{vid}.tlog", vid)
        rtl = [t for t, mode in modes if mode == PX4_RTL]
        assert rtl, f"vehicle {vid} never reported AUTO.RTL"
        before = [v for t, v in sprays if t <= rtl[0]]
        assert before and before[-1] == -1.0, f"vehicle {vid}: spray not off before RTL: {before[-3:]}"


def test_a_second_agent_for_a_flying_vehicle_is_refused(tmp_path):
    """`python -m onboard --mission M --vehicle 1` while vehicle 1's agent flies: it used to take
    the vehicle's link over (the first agent lost its telemetry and died, the lockstep mission
    stalled, vehicle 1 was lost). It now finds vehicle 1's liveliness token held, says so in one
    line and exits 2 before it opens the autopilot link (a lone agent opened it first, to be its
    autopilot's GCS at once, and so took the first agent's datagrams for a few seconds); the
    mission flies on without a loss."""
    out = tmp_path / "run"
    p = _start_run(out, "--set", "run.duration_s=600")
    try:
        _wait_flying(out, p)
        second = subprocess.run([sys.executable, "-m", "onboard", "--mission", "paper-consensus", "--router",
                                 _router(out).replace("0.0.0.0", "127.0.0.1"), "--vehicle", "1"],
                                capture_output=True, text=True, cwd=REPO, timeout=60)
        assert second.returncode == 2, second.stderr
        assert ("vehicle 1: another agent of this vehicle is live on the mission's router (liveliness token "
                "sprayswarm/paper-consensus/uav/1/alive); refusing to start a second one") in second.stderr
        # before its autopilot link: two processes may bind one UDP port, and the newer takes the datagrams
        assert "autopilot heard" not in second.stderr and "GCS heartbeat" not in second.stderr, second.stderr
        ticks = (out / "zenoh_traffic.csv").read_text().count("ClockTick")
        deadline = time.monotonic() + 60
        while (out / "zenoh_traffic.csv").read_text().count("ClockTick") < ticks + 20:
            assert time.monotonic() < deadline, "the mission stalled after the second agent"
            assert p.poll() is None, p.stderr.read()
            time.sleep(0.2)
        p.send_signal(signal.SIGINT)
        _, stderr = p.communicate(timeout=90)
    finally:
        if p.poll() is None:
            p.kill()
    s = json.loads((out / "summary.json").read_text())
    assert not s.get("lost_vehicles"), (s.get("lost_vehicles"), stderr)


def test_link_loss_holds_then_returns_to_launch_with_spray_off(tmp_path):
    """The ground station dies (SIGKILL, so it cannot say goodbye): each agent stops spraying,
    holds after link_timeout_s and returns to launch after twice that; then its children stop."""
    out = tmp_path / "run"
    # 1.5 s: the hold lasts longer than the mocks' 1 Hz heartbeat, so one reports it
    p = _start_run(out, "--set", "run.duration_s=600", "--set", "run.clock=realtime", "--set", "run.link_timeout_s=1.5")
    try:
        _wait_flying(out, p)
        pids = subprocess.run(["pgrep", "-f", str(out)], capture_output=True, text=True).stdout.split()
        os.kill(p.pid, signal.SIGKILL)
        killed = time.time()
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:  # the agents exit once they are returning to launch
            if not subprocess.run(["pgrep", "-f", f"onboard --mission paper-consensus --router {_router(out)}"],
                                  capture_output=True).stdout:
                break
            time.sleep(0.3)
        else:
            raise AssertionError("agents did not leave on link loss")
        # the mocks flew the failsafes with their agents; with no agent left the bridge, a
        # child of the killed run, stops by itself (sim_bridge.__main__.AGENTS_GONE_S later)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and subprocess.run(["pgrep", "-f", str(out)], capture_output=True).stdout:
            time.sleep(0.3)
        assert not subprocess.run(["pgrep", "-f", str(out)], capture_output=True).stdout, "the bridge did not stop"
    finally:
        for pid in subprocess.run(["pgrep", "-f", str(out)], capture_output=True, text=True).stdout.split():
            os.kill(int(pid), signal.SIGKILL)
    assert pids
    for vid in (1, 2, 3, 4):
        modes, sprays = _heartbeat_modes(out / "tlogs" / f"uav{vid}.tlog", vid)
        after = [(t, mode) for t, mode in modes if t > killed]
        hold = [t for t, mode in after if mode == PX4_LOITER]
        rtl = [t for t, mode in after if mode == PX4_RTL]
        assert hold and rtl and hold[0] < rtl[0], f"vehicle {vid}: {after[:5]}"
        assert 0.5 < hold[0] - killed < 4.0 and rtl[0] - hold[0] > 0.5
        before_hold = [v for t, v in sprays if t <= hold[0]]
        assert before_hold and before_hold[-1] == -1.0, f"vehicle {vid}: spray on when it began to hold"


def test_real_autopilot_needs_arm_and_is_flown_from_its_telemetry(tmp_path):
    """Vehicle 2 points at an autopilot that `run` does not start (here a mock started by the
    test, standing in for a SITL): without --arm the run refuses with one line; with --arm it
    starts no mock for it and the plume takes its position from its telemetry."""
    cfg, port = _vehicle_2_external(tmp_path, duration_s=3.0)
    r = subprocess.run([sys.executable, "-m", "ground_station", "run", str(cfg), "--out", str(tmp_path / "x"),
                        "--auto-ports", "--quiet"], capture_output=True, text=True, cwd=REPO, timeout=180)
    assert r.returncode == 2 and "pass --arm" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    m = with_free_ports(load_mission(cfg))
    as_mock = load_mission(CONFIG, ["run.clock=realtime"])
    with MockAutopilot.from_mission(as_mock, 2, port=port, clock="realtime").start() as sitl:
        res = run_mission(m, RunOptions(out=tmp_path / "run", arm=True, insecure=True))
        bridge_log = (tmp_path / "run" / "logs" / "sim_bridge.log").read_text()
        assert "vehicle 2" not in bridge_log  # run started no mock for the real vehicle
        truth = sitl.state.pos[0]
    pos = np.array([r.pos[1] for r in res.ticks])
    assert np.linalg.norm(pos[-1] - pos[0]) > 0.01, "vehicle 2 never moved in the plume's view"
    assert np.linalg.norm(pos[-1] - truth) < 0.2


def _fly_vehicle_2_faulted(tmp_path: Path, duration_s: float, tick: int, settled=None, **faults):
    """A real-time run whose vehicle 2 is a mock the test owns; from ``tick`` on, its faults
    take the ``faults`` values. ``settled(mock)``, if given, is waited for (10 s at most) before
    the mock stops. Returns ``(result, mock, settled in time)``."""
    cfg, port = _vehicle_2_external(tmp_path, duration_s=duration_s)
    m = with_free_ports(load_mission(cfg))
    as_mock = load_mission(CONFIG, ["run.clock=realtime"])
    with MockAutopilot.from_mission(as_mock, 2, port=port, clock="realtime").start() as sitl:
        def inject(rec):
            if rec.tick == tick:
                for name, value in faults.items():
                    setattr(sitl.faults, name, value)
        res = run_mission(m, RunOptions(out=tmp_path / "run", arm=True, insecure=True, progress=inject))
        ok = settled is None or wait_until(lambda: settled(sitl), 10.0)
    return res, sitl, ok


def test_refused_spray_command_mid_mission_stops_and_returns_to_launch(tmp_path):
    """The autopilot of vehicle 2 (a mock the test owns) starts refusing every spray command
    mid-mission. Its agent does not crash: it goes to the spray_refused failsafe (tries to
    stop the pump, says it could not, returns to launch) and the swarm flies on to the end."""
    res, sitl, _ = _fly_vehicle_2_faulted(tmp_path, 4.0, 10, spray_refusal="Sprayer: pump fault")
    assert len(res.ticks) == 40  # the run went on to the end
    assert sitl.mode == sitl.flavour.roles["rtl"]
    fs = [e for e in res.extra["events"] if e["kind"] == "failsafe" and e["vehicle_id"] == 2]
    assert fs and "spray_refused" in fs[0]["text"] and "spray stop REFUSED" in fs[0]["text"], fs
    assert not [e for e in res.extra["events"] if e["kind"] == "failsafe" and e["vehicle_id"] != 2]
    log2 = (tmp_path / "run" / "logs" / "agent2.log").read_text()
    assert "DENIED" in log2 and "Traceback" not in log2


def test_a_pilot_who_takes_a_vehicle_mid_mission_keeps_it_and_its_spray_stops(tmp_path):
    """At 1 s the pilot switches vehicle 2 (a mock the test owns) to POSCTL with the RC. Its agent
    stops the spray once the autopilot has reported the other mode for MODE_GRACE_S (an autopilot
    in the pilot's or its own failsafe's mode still drives a pump it is told to), commands nothing
    more (the vehicle is still in POSCTL at the end: no return to launch, no landing, no switch
    back), and the swarm flies on to the end."""
    from onboard.preflight import MODE_GRACE_S

    cfg, port = _vehicle_2_external(tmp_path, duration_s=8.0)
    m = with_free_ports(load_mission(cfg))
    as_mock = load_mission(CONFIG, ["run.clock=realtime"])
    seen = []
    with MockAutopilot.from_mission(as_mock, 2, port=port, clock="realtime").start() as sitl:
        pilot = sitl.flavour.roles["initial"]

        def takeover(rec):
            if rec.tick == 10:
                sitl.mode = pilot  # the RC mode switch
            seen.append((rec.tick, sitl.mode, sitl.spray_rate_actual))
        res = run_mission(m, RunOptions(out=tmp_path / "run", arm=True, insecure=True, progress=takeover))
        end_mode = sitl.mode
    assert len(res.ticks) == 80
    assert end_mode == pilot, end_mode
    late = [(k, mode, rate) for k, mode, rate in seen if k >= 10 + 10 * (MODE_GRACE_S + 1.5)]
    assert late and all(mode == pilot and rate == 0.0 for _, mode, rate in late), late
    fs = [e for e in res.extra["events"] if e["kind"] == "failsafe" and e["vehicle_id"] == 2]
    assert fs and "override" in fs[0]["text"] and pilot in fs[0]["text"] and "spray stopped" in fs[0]["text"], fs
    end = [e for e in res.extra["events"] if e["kind"] == "mission_end" and e["vehicle_id"] == 2]
    assert end and "override" in end[0]["text"] and "no land or return commanded" in end[0]["text"], end
    assert not [e for e in res.extra["events"] if e["kind"] == "failsafe" and e["vehicle_id"] != 2]
    assert "Traceback" not in (tmp_path / "run" / "logs" / "agent2.log").read_text()


def test_a_pump_output_that_does_not_follow_its_commands_returns_the_vehicle_to_launch(tmp_path):
    """Vehicle 2's PX4 mock has no output mapped to "Peripheral via Actuator Set 1" from 1 s on
    (PWM_MAIN_FUNC5 0, as on a vehicle set up wrong): it accepts every DO_SET_ACTUATOR and its
    SERVO_OUTPUT_RAW shows the pump output at 0 µs. An accepted command proved nothing, and the
    spray was counted while none left the nozzle. The agent sees the output off its command for
    PUMP_FAULT_S and returns to launch (pump_fault); the swarm flies on."""
    cfg, port = _vehicle_2_external(tmp_path, duration_s=8.0)
    m = with_free_ports(load_mission(cfg))
    as_mock = load_mission(CONFIG, ["run.clock=realtime"])
    with MockAutopilot.from_mission(as_mock, 2, port=port, clock="realtime").start() as sitl:
        def unmap(rec):
            if rec.tick == 10:
                sitl.set_param(f"PWM_MAIN_FUNC{m.spray.px4_pump_output}", 0)
        res = run_mission(m, RunOptions(out=tmp_path / "run", arm=True, insecure=True, progress=unmap))
    assert len(res.ticks) == 80
    fs = [e for e in res.extra["events"] if e["kind"] == "failsafe" and e["vehicle_id"] == 2]
    assert fs and "pump_fault" in fs[0]["text"] and "rtl" in fs[0]["text"], fs
    assert not [e for e in res.extra["events"] if e["kind"] == "failsafe" and e["vehicle_id"] != 2]
    assert "Traceback" not in (tmp_path / "run" / "logs" / "agent2.log").read_text()


def test_unanswered_spray_stop_at_the_end_still_lands(tmp_path):
    """The autopilot of vehicle 2 stops answering spray commands near the end (the mock's
    ``spray_unanswered``). The per-tick commands' missing ACKs are only counted; the pump-off at
    the end times out, and the agent still lands the vehicle and says so in ``mission_end``,
    where it used to die of the CommandTimeout with the vehicle in the air."""
    res, sitl, landed = _fly_vehicle_2_faulted(tmp_path, 3.0, 25, settled=lambda mock: mock.mode == mock.flavour.roles["land"],
                                               spray_unanswered=True)
    assert landed, sitl.mode
    ends = [e for e in res.extra["events"] if e["kind"] == "mission_end" and e["vehicle_id"] == 2]
    assert ends and "spray stop UNANSWERED" in ends[0]["text"] and ends[0]["severity"] == "warning", ends
    log2 = (tmp_path / "run" / "logs" / "agent2.log").read_text()
    assert "the spray stop went unanswered" in log2 and "Traceback" not in log2


def test_an_unanswered_lease_spray_stop_never_holds_the_mission_loop(tmp_path):
    """Four fifths of every agent's Zenoh samples are lost (seeded link faults), the clock ticks among
    them, so spray leases run out; from tick 3 vehicle 2's autopilot answers no spray command.
    The lease's stop goes without waiting for its ACK: the agent asks each pass what came of
    it, sends it again after the command timeout (1 s), and goes on ticking meanwhile. Waited
    for, as before, each stop held the mission loop for four attempts of 1 s."""
    cfg, port = _vehicle_2_external(tmp_path, duration_s=4.0)
    cfg.write_text(cfg.read_text() + "[link_faults]\nzenoh_drop = 0.8\n")
    m = with_free_ports(load_mission(cfg))
    as_mock = load_mission(CONFIG, ["run.clock=realtime"])
    with MockAutopilot.from_mission(as_mock, 2, port=port, clock="realtime").start() as sitl:
        def inject(rec):
            if rec.tick == 3:
                sitl.faults.spray_unanswered = True
        res = run_mission(m, RunOptions(out=tmp_path / "run", arm=True, insecure=True, progress=inject))
    assert len(res.ticks) == 40
    log2 = (tmp_path / "run" / "logs" / "agent2.log").read_text()
    sent = re.search(r"spray lease: (\d+) stops sent, (\d+) acknowledged", log2)
    assert sent and int(sent.group(1)) >= 1 and int(sent.group(2)) == 0, log2  # stops went; none answered
    assert "after 4 attempts); trying again" not in log2  # what a stop waited for used to log, 4 s on
    gaps = [float(x) for x in re.findall(r"no tick for ([0-9.]+) s", log2)]
    assert not gaps or max(gaps) < 2.5, gaps  # a lease (0.2 s) and a timeout (1 s), not four of them
    assert "Traceback" not in log2


def test_refused_land_at_the_end_returns_to_launch_instead(tmp_path):
    """Vehicle 2's autopilot refuses LAND from near the end (the mock's ``refused_modes``). At
    the end its agent asks for LAND, is refused, and returns to launch instead, saying so in
    ``mission_end``; before, the refusal ended the agent with the vehicle holding its last
    setpoint until the autopilot's own failsafe."""
    res, sitl, returned = _fly_vehicle_2_faulted(
        tmp_path, 3.0, 25, settled=lambda mock: mock.mode == mock.flavour.roles["rtl"],
        refused_modes=frozenset({"LAND"}))
    assert returned, sitl.mode
    ends = [e for e in res.extra["events"] if e["kind"] == "mission_end" and e["vehicle_id"] == 2]
    assert ends and "LAND not taken" in ends[0]["text"] and "RTL instead" in ends[0]["text"], ends
    assert ends[0]["severity"] == "warning"
    others = [e for e in res.extra["events"] if e["kind"] == "mission_end" and e["vehicle_id"] != 2]
    assert others and all("instead" not in e["text"] for e in others)
    assert "Traceback" not in (tmp_path / "run" / "logs" / "agent2.log").read_text()


def test_run_refuses_a_vehicle_whose_home_is_far_from_the_origin_altitude(tmp_path):
    """Vehicle 2's autopilot reports its home 30 m above geo.origin_alt_m (the mock's
    ``home_offset_m``: an origin altitude from another site), and the mission flies above the
    origin (geo.alt_reference = "origin"). Its agent fails the pre-flight
    checklist before arming, and `run` fails in one line that says why."""
    from ground_station.mission_run import RunFailed
    from sim_bridge.faults import Faults

    cfg, port = _vehicle_2_external(tmp_path, duration_s=3.0)
    m = with_free_ports(load_mission(cfg, ["geo.alt_reference=origin"]))
    as_mock = load_mission(CONFIG, ["run.clock=realtime"])
    with MockAutopilot.from_mission(as_mock, 2, port=port, clock="realtime",
                                    faults=Faults(home_offset_m=30.0)).start() as sitl:
        with pytest.raises(RunFailed) as err:
            run_mission(m, RunOptions(out=tmp_path / "run", arm=True, insecure=True))
        assert not sitl.armed
    text = str(err.value)
    assert "vehicle 2: pre-flight check failed: home position" in text, text
    assert "+30.00 m from geo.origin_alt_m" in text and "is geo.origin_alt_m the site's AMSL altitude?" in text
    assert "\n" not in text


def test_an_arducopter_without_its_gcs_failsafe_is_not_launched(tmp_path):
    """Vehicle 2 is an ArduCopter whose FS_GCS_ENABLE is 0: were its agent to die in the air, it
    would hold its last GUIDED target for ever, the pump at its last rate. Its agent reads the
    parameter from the autopilot and fails the pre-flight checklist before arming."""
    from ground_station.mission_run import RunFailed

    def ardupilot_2(mission):
        return mission.model_copy(update={"vehicles": [
            v.model_copy(update={"flavour": "ardupilot"}) if v.id == 2 else v for v in mission.vehicles]})

    cfg, port = _vehicle_2_external(tmp_path, duration_s=3.0)
    m = ardupilot_2(with_free_ports(load_mission(cfg)))
    as_mock = ardupilot_2(load_mission(CONFIG, ["run.clock=realtime"]))
    with MockAutopilot.from_mission(as_mock, 2, port=port, clock="realtime", prearm_delay_s=0.0).start() as sitl:
        sitl.set_param("FS_GCS_ENABLE", 0)
        with pytest.raises(RunFailed) as err:
            run_mission(m, RunOptions(out=tmp_path / "run", arm=True, insecure=True))
        assert not sitl.armed
    text = str(err.value)
    assert "vehicle 2: pre-flight check failed: GCS failsafe (FS_GCS_ENABLE 0" in text, text
    assert "\n" not in text


def test_the_autopilots_safety_parameters_make_checklist_items():
    from types import SimpleNamespace

    from onboard.preflight import param_checks, params_enough, safety_params

    spray = SimpleNamespace(servo_output=9, px4_pump_output=5, actuator_index=1)
    assert safety_params("px4", spray) == ("PWM_MAIN_FUNC5",)
    (mapped,) = param_checks("px4", {"PWM_MAIN_FUNC5": 301.0}, spray, 255)
    assert mapped.ok and mapped.name == "pump output mapped"
    (unmapped,) = param_checks("px4", {"PWM_MAIN_FUNC5": 0.0}, spray, 255)
    assert not unmapped.ok and "301" in unmapped.detail
    (elsewhere,) = param_checks("px4", {}, spray, 255)  # a board without PWM_MAIN_FUNCn: the readback watches it
    assert elsewhere.ok and "not checked" in elsewhere.detail
    good = {"FS_GCS_ENABLE": 1.0, "MAV_GCS_SYSID": 255.0, "SERVO9_FUNCTION": 0.0}  # 4.7 names
    assert params_enough("ardupilot", spray)(good)
    assert all(c.ok for c in param_checks("ardupilot", good, spray, 255))
    bad = {"FS_GCS_ENABLE": 0.0, "SYSID_MYGCS": 254.0, "SERVO9_FUNCTION": 22.0}
    assert [c.name for c in param_checks("ardupilot", bad, spray, 255) if not c.ok] == [
        "GCS failsafe", "GCS id", "pump output free"]
    missing = param_checks("ardupilot", {}, spray, 255)
    assert not any(c.ok for c in missing) and all("not reported" in c.detail for c in missing)
    assert not params_enough("ardupilot", spray)({"FS_GCS_ENABLE": 1.0, "SERVO9_FUNCTION": 0.0})


@pytest.mark.parametrize("backend", ["pymavlink", "mavsdk"])
def test_a_px4_whose_pump_output_carries_no_actuator_set_is_not_launched(tmp_path, backend):
    """Vehicle 2's PX4 has PWM_MAIN_FUNC5 0: it would accept every DO_SET_ACTUATOR and move no
    pump. Its agent reads the parameter (PX4's integers come byte for byte in the float) and
    fails the checklist before arming, with either backend (MAVSDK's through MavlinkDirect)."""
    from ground_station.mission_run import RunFailed

    if backend == "mavsdk":
        pytest.importorskip("mavsdk")
    cfg, port = _vehicle_2_external(tmp_path, duration_s=3.0, backend=backend)
    m = with_free_ports(load_mission(cfg))
    as_mock = load_mission(CONFIG, ["run.clock=realtime"])
    with MockAutopilot.from_mission(as_mock, 2, port=port, clock="realtime").start() as sitl:
        sitl.set_param(f"PWM_MAIN_FUNC{m.spray.px4_pump_output}", 0)
        with pytest.raises(RunFailed) as err:
            run_mission(m, RunOptions(out=tmp_path / "run", arm=True, insecure=True))
        assert not sitl.armed
    text = str(err.value)
    assert "vehicle 2: pre-flight check failed: pump output mapped (PWM_MAIN_FUNC5 0" in text, text


def test_run_with_security_bundle_agrees_with_sim(tmp_path):
    """mTLS + ACL on the router and signed MAVLink to every mock: transparent to the mission."""
    keys = tmp_path / "keys"
    r = subprocess.run([sys.executable, "-m", "ground_station", "keys", str(CONFIG), "--out", str(keys)],
                       capture_output=True, text=True, cwd=REPO, timeout=60)
    assert r.returncode == 0, r.stderr
    m = with_free_ports(load_mission(CONFIG, ["run.duration_s=2.0"]))
    res = run_mission(m, RunOptions(out=tmp_path / "run", security_dir=keys))
    ref = simulate(m)
    assert np.abs(res.mass - ref.mass).max() <= 1e-6 * ref.mass.max()
    served = load_mission(tmp_path / "run" / "mission.toml")
    assert served.run.router_listen[0].startswith("tls/")
    assert all(v.signing_key_file for v in served.vehicles)
    assert res.extra["dropped_messages"] == {}


@pytest.mark.timeout(300)
def test_hosts_each_given_only_their_own_bundle_files_fly_a_mission_equal_to_sim(tmp_path):
    """The deployment *Security* describes: the ground station holds its own identity, the
    public files and those of the vehicles it flies itself; host B only those of its vehicles
    3-4 and the bridge's. The bridge loaded no signing key (its mocks did not sign, and the
    agents heard only bad signatures: "no heartbeat" after 15 s), and `run` wanted the keys of
    every vehicle, external ones included."""
    import shutil

    keys = tmp_path / "keys"
    r = subprocess.run([sys.executable, "-m", "ground_station", "keys", str(CONFIG), "--out", str(keys)],
                       capture_output=True, text=True, cwd=REPO, timeout=60)
    assert r.returncode == 0, r.stderr

    def share(name, whose, vehicles):
        d = tmp_path / name
        d.mkdir(mode=0o700)
        files = ["ca.pem", "security.toml"] + [f"{w}.{ext}" for w in whose for ext in ("pem", "key")] + [
            f for v in vehicles for f in (f"uav-{v}.pem", f"uav-{v}.key", f"mavlink-uav{v}.key")]
        for f in files:
            shutil.copy2(keys / f, d / f)  # (keeps the private keys' 0600)
        return d

    gs = share("gs", ["ground-station", "sim-bridge"], (1, 2))
    for f in ("acl.json", "acl.json5"):
        shutil.copy2(keys / f, gs / f)
    host_b = share("host-b", ["sim-bridge"], (3, 4))
    out = tmp_path / "run"
    p = _start_run(out, "--set", "run.duration_s=2.0", "--external", "3-4", "--security", str(gs))
    hosted = []
    try:
        assert wait_until(lambda: (out / "mission.toml").exists() or p.poll() is not None, timeout_s=60)
        assert p.poll() is None, p.communicate()[1]
        router = _router(out).replace("0.0.0.0", "127.0.0.1")
        assert router.startswith("tls/")
        # the bridge and the agents given only the mission file take its router, tcp/ made tls/ by the
        # bundle (an agent with --config dialled tcp/ against the tls/ listener and never connected)
        plain = load_mission(out / "mission.toml").model_dump(mode="json")
        plain["run"]["router_listen"] = ["tcp/" + router.partition("/")[2]]
        (tmp_path / "b.json").write_text(json.dumps(plain))
        for cmd in (["sim_bridge", "--config", str(tmp_path / "b.json"), "--vehicles", "3-4"],
                    ["onboard", "--config", str(tmp_path / "b.json"), "--vehicles", "3-4"]):
            hosted.append(subprocess.Popen([sys.executable, "-m", *cmd, "--security", str(host_b)], cwd=tmp_path,
                                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True))
        _, err = p.communicate(timeout=240)
        assert p.returncode == 0, err + "".join(h.stderr.read() for h in hosted if h.poll() is not None)
    finally:
        for h in [p, *hosted]:
            if h.poll() is None:
                h.terminate()
                try:
                    h.wait(30)
                except subprocess.TimeoutExpired:
                    h.kill()
    ref = simulate(load_mission(CONFIG, ["run.duration_s=2.0"])).summary()
    got = json.loads((out / "summary.json").read_text())
    assert got["P_final"] == pytest.approx(ref["P_final"], rel=1e-9) and got["spray_total"] == pytest.approx(
        ref["spray_total"], rel=1e-9)


@pytest.mark.parametrize("url, device, baud", [
    ("/dev/ttyUSB0:57600", "/dev/ttyUSB0", 57600), ("/dev/ttyACM0", "/dev/ttyACM0", 57600),
    ("COM3,115200", "COM3", 115200), ("tcp:127.0.0.1:5760", "tcp:127.0.0.1:5760", 115200),
    ("udpin:0.0.0.0:14541", "udpin:0.0.0.0:14541", 115200), ("serial:///dev/ttyS0:921600", "/dev/ttyS0", 921600)])
def test_serial_connection_strings_are_not_mistaken_for_udp(url, device, baud):
    from onboard.autopilot.tlog_tap import serial_device

    assert serial_device(url) == (device, baud)


def test_field_example_is_valid_and_needs_arm(tmp_path):
    m = load_mission(REPO / "config/field/example.toml")
    assert m.run.clock == "realtime" and all(v.connection != "mock" for v in m.vehicles)
    assert {v.flavour for v in m.vehicles} == {"px4", "ardupilot"}
    r = subprocess.run([sys.executable, "-m", "ground_station", "run", str(REPO / "config/field/example.toml"),
                        "--out", str(tmp_path)], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert r.returncode == 2 and "pass --arm" in r.stderr
    bad = tmp_path / "lockstep.toml"
    bad.write_text(f'extends = "{REPO / "config/field/example.toml"}"\n[run]\nclock = "lockstep"\n')
    with pytest.raises(Exception, match="real autopilots: they cannot run in lockstep"):
        load_mission(bad)


def test_real_vehicles_need_a_security_bundle_or_insecure(tmp_path):
    """`run` with a real vehicle, and `python -m onboard` for one, refuse to start without a
    security bundle unless --insecure, in one line that says why."""
    cfg, _port = _vehicle_2_external(tmp_path, duration_s=3.0)
    r = subprocess.run([sys.executable, "-m", "ground_station", "run", str(cfg), "--out", str(tmp_path / "x"),
                        "--auto-ports", "--quiet", "--arm"], capture_output=True, text=True, cwd=REPO, timeout=60)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert "without a security bundle" in lines[0] and "--insecure" in lines[0]
    a = subprocess.run([sys.executable, "-m", "onboard", "--config", str(cfg), "--vehicle", "2", "--arm"],
                       capture_output=True, text=True, cwd=REPO, timeout=60)
    err = [ln for ln in a.stderr.splitlines() if ln.strip()]
    assert a.returncode == 2 and len(err) == 1 and "refusing to fly it without a security bundle" in err[0], a.stderr
