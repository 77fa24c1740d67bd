"""`sim` against SITL: the same mission flown in one process and on PX4 SIH, the gap between them,
and the gap again after fit-vehicle fitted vehicle_model to the SITL copter's response."""

from __future__ import annotations

import json
import subprocess
import sys

from ground_station.vehicle_fit import trajectory_gap
from tests.sitl.missions import sitl_mission
from tests.sitl.test_arducopter import run_logs, run_mission
from tests.sitl.test_px4 import PUMP_OUTPUT, SPEEDUP, px4  # noqa: F401 - the fixture


def sim(mission, out, *overrides):
    sets = [x for o in overrides for x in ("--set", o)]
    p = subprocess.run([sys.executable, "-m", "ground_station", "sim", str(mission), "--out", str(out), "--quiet",
                        *sets], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr


def test_sim_predicts_the_sitl_copter_better_after_fit_vehicle(tmp_path, px4):  # noqa: F811
    mission = sitl_mission(tmp_path / "mission.toml", [{"flavour": "px4", "connection": "udpin:127.0.0.1:14540"}],
                           speedup=SPEEDUP, duration_s=40.0)
    px4(mission)
    proc, run_dir = run_mission(tmp_path, mission, extra=("--set", f"spray.px4_pump_output={PUMP_OUTPUT}"))
    assert proc.returncode == 0, f"{proc.stderr[-3000:]}\n{run_logs(run_dir)}"
    sim(mission, tmp_path / "sim_before")
    fit = subprocess.run([sys.executable, "-m", "ground_station", "fit-vehicle", str(run_dir)],
                         capture_output=True, text=True, timeout=300)
    assert fit.returncode == 0, fit.stderr
    fitted = dict(line.split(" = ") for line in fit.stdout.splitlines() if " = " in line)
    sim(mission, tmp_path / "sim_after", *(f"vehicle_model.{k}={v}" for k, v in fitted.items()))
    before = trajectory_gap(tmp_path / "sim_before", run_dir)
    after = trajectory_gap(tmp_path / "sim_after", run_dir)
    print("\nsim vs PX4 SIH:", json.dumps({"fit": fit.stdout.splitlines()[0], "fitted": fitted,
                                          "before": before, "after": after}, indent=1))
    assert after["rms_m"] < before["rms_m"], (before, after)
