"""Three ArduCopter SITL instances, built from ArduPilot's source, flown by `run --arm`."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest

from sprayswarm.config import load_mission
from tests.sitl.flight_log import (assert_local_flight_with_slow_altitude, output_follows, outside_fence,
                                   read_flight)
from tests.sitl.harness import require_isolated, start_arducopter
from tests.sitl.missions import home_of, sitl_mission

SPEEDUP = 10
COPTER_GUIDED, COPTER_RTL, COPTER_LAND = 4, 6, 9
# what the mission needs of ArduCopter (README, "Flying real vehicles and SITL")
PARAMS = {
    "SERVO9_FUNCTION": 0,      # the pump: a plain output driven by DO_SET_SERVO
    "FS_GCS_ENABLE": 1,        # RTL when the agent's heartbeats stop
    "FS_GCS_TIMEOUT": 3,
    "SCR_ENABLE": 1,           # the pump guard (deploy/ardupilot/scripts)
}


def run_mission(tmp_path, mission, timeout_s=600.0, extra=()):
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "ground_station", "run", str(mission), "--out", str(out),
                           "--arm", "--insecure", "--auto-ports", *extra],
                          capture_output=True, text=True, timeout=timeout_s)
    return proc, out


def run_logs(out, lines=12):
    """The last lines of every process log of a run: the isolated /tmp is gone after the test,
    so a failure message carries them."""
    tails = []
    for p in sorted((out / "logs").glob("*.log")):
        tails.append(f"--- {p.name}\n" + "\n".join(p.read_text(errors="replace").splitlines()[-lines:]))
    return "\n".join(tails)


@pytest.fixture
def copters(tmp_path):
    require_isolated()
    started = []

    def start(n, mission):
        for i in range(n):
            started.append(start_arducopter(tmp_path / f"copter{i}", i, i + 1, home_of(mission, i), SPEEDUP, PARAMS))
        return started

    yield start
    for s in started:
        s.stop()


def test_three_arducopters_fly_spray_and_land(tmp_path, copters):
    mission = sitl_mission(tmp_path / "mission.toml",
                           [{"flavour": "ardupilot", "connection": f"tcp:127.0.0.1:{5760 + 10 * i}"} for i in range(3)],
                           speedup=SPEEDUP, duration_s=60.0)
    sitls = copters(3, mission)
    t0 = time.monotonic()
    proc, out = run_mission(tmp_path, mission)
    wall = time.monotonic() - t0
    tails = "\n".join(f"--- {s.name}\n{s.log_tail(8)}" for s in sitls)
    assert proc.returncode == 0, f"run failed:\n{proc.stderr[-3000:]}\n{tails}\n{run_logs(out)}"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["spray_sum"] > 0 and summary["P_final"] < summary["injected"], summary  # sprayed, and it told
    for i in range(3):
        log = read_flight(out / "tlogs" / f"uav{i + 1}.tlog", i + 1)
        assert any(mode == COPTER_GUIDED and armed for _, mode, armed in log.modes), f"uav{i + 1} never armed in GUIDED"
        assert log.max_alt_m > 9.0, f"uav{i + 1} climbed to {log.max_alt_m} m only"
        assert log.setpoints >= 0.8 * 60.0 / 0.5, log.setpoints
        bad, top = outside_fence(log, load_mission(mission))
        assert bad == 0, f"uav{i + 1}: {bad} setpoints outside the geofence (largest coordinate {top:.2f} m)"
        assert log.spray_commands and set(log.acks.get(183, [])) == {0}, log.acks  # every DO_SET_SERVO accepted
        assert any(p[1] > 1000 for _, _, p in log.spray_commands), "never commanded the pump on"
        ok, n = output_follows(log, 9, lambda p: p[1], lag_s=0.5)
        assert n > 20 and ok >= 0.95 * n, f"uav{i + 1}: SERVO9 followed the command in {ok} of {n} reports"
        assert log.modes[-1][1] in (COPTER_LAND, COPTER_RTL), f"uav{i + 1} ended in mode {log.modes[-1][1]}"
    print(f"three ArduCopters: 60 s mission at {SPEEDUP}x in {wall:.1f} s of wall time")


def test_an_arducopter_flies_local_ned_setpoints_with_the_altitude_stream_slowed(tmp_path, copters):
    """Local NED setpoints (the paper configs' frame) against ArduCopter, with the EKF origin it
    reports. Once airborne, GLOBAL_POSITION_INT, which then carries only the altitude, is asked
    down to 2 Hz (``set_flying_rates``), while LOCAL_POSITION_NED keeps streaming at 20 Hz."""
    mission = sitl_mission(tmp_path / "mission.toml", [{"flavour": "ardupilot", "connection": "tcp:127.0.0.1:5760"}],
                           speedup=SPEEDUP, duration_s=30.0, frame="local_ned")
    sitls = copters(1, mission)
    proc, out = run_mission(tmp_path, mission)
    assert proc.returncode == 0, f"run failed:\n{proc.stderr[-3000:]}\n{sitls[0].log_tail(8)}\n{run_logs(out)}"
    assert json.loads((out / "summary.json").read_text())["spray_sum"] > 0
    log = read_flight(out / "tlogs" / "uav1.tlog", 1)
    assert any(mode == COPTER_GUIDED and armed for _, mode, armed in log.modes), "never armed in GUIDED"
    assert log.max_alt_m > 9.0, log.max_alt_m
    assert log.modes[-1][1] in (COPTER_LAND, COPTER_RTL), log.modes[-1]
    assert_local_flight_with_slow_altitude(out / "tlogs" / "uav1.tlog", log, COPTER_GUIDED, (COPTER_LAND, COPTER_RTL))
