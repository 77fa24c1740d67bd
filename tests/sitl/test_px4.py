"""PX4 SITL with SIH (sihsim_quadx), built from PX4's source, flown by `run --arm` with both
backends: OFFBOARD take-off on the streamed setpoint, DO_SET_ACTUATOR, the pump output read back."""

from __future__ import annotations

import json

import pytest

from sprayswarm.config import load_mission
from tests.sitl.flight_log import (assert_local_flight_with_slow_altitude, output_follows, outside_fence,
                                   read_flight)
from tests.sitl.harness import require_isolated, start_px4
from tests.sitl.missions import home_of, sitl_mission
from tests.sitl.test_arducopter import run_logs, run_mission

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
