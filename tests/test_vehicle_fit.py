"""fit-vehicle: vehicle_model fitted to a vehicle's response to its setpoints."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ground_station.mission_run import RunOptions, run_mission
from ground_station.vehicle_fit import Track, fit, read_track, replay
from sprayswarm import vehicle as vmodel
from sprayswarm.config import load_mission
from sprayswarm.geo import GeoFrame
from tests.test_run_e2e import REPO, with_free_ports

TRUE = vmodel.VehicleParams(max_speed_mps=0.8, max_accel_mps2=1.5, time_constant_s=0.7)


def synthetic_track(rng) -> Track:
    """Positions made by ``step`` itself with :data:`TRUE`, for setpoints that jump around."""
    sp_t = np.arange(0.0, 12.0, 1.5)
    sp_xy = rng.uniform(0, 6, size=(sp_t.size, 2))
    t = np.arange(0.0, 12.0, 0.1)
    probe = Track(t_s=t, pos=np.tile(sp_xy[0], (t.size, 1)), sp_t_s=sp_t, sp_xy=sp_xy)
    return Track(t_s=t, pos=replay(probe, TRUE), sp_t_s=sp_t, sp_xy=sp_xy)


def test_fit_recovers_the_parameters_that_made_the_track(rng):
    tracks = [synthetic_track(rng) for _ in range(2)]
    res = fit(tracks, vmodel.VehicleParams(max_speed_mps=2.0, max_accel_mps2=5.0, time_constant_s=0.2))
    assert res.max_speed_mps == pytest.approx(0.8, rel=0.02)
    assert res.max_accel_mps2 == pytest.approx(1.5, rel=0.05)
    assert res.response_time_s == pytest.approx(0.7, rel=0.05)
    assert res.rms_after_m < 1e-3 < res.rms_before_m


def test_fit_vehicle_on_a_mock_flown_run(tmp_path):
    """A real-time run on mock autopilots whose airframe is known (they move with ``step`` and
    that vehicle_model): fit-vehicle reads the agents' tlogs and finds its response time again.
    The controller never asks for more than 0.08 m/s here, so the flight does not excite the
    speed and acceleration limits: they stay where the fit starts (only what a flight excites
    can be identified)."""
    m = with_free_ports(load_mission(REPO / "config/paper/consensus.toml", [
        "run.clock=realtime", "run.duration_s=6.0", "vehicle_model.max_speed_mps=0.08",
        "vehicle_model.max_accel_mps2=0.4", "vehicle_model.response_time_s=0.6"]))
    run_mission(m, RunOptions(out=tmp_path))
    geo = GeoFrame.from_mission(m.geo)
    tracks = [read_track(tmp_path / "tlogs" / f"uav{v.id}.tlog", v.sysid, geo, 0.9 * m.geo.flight_alt_m, v.flavour)
              for v in m.vehicles]
    assert all(t.t_s[-1] > 5.0 and len(t.sp_t_s) > 20 for t in tracks)
    res = fit(tracks, vmodel.VehicleParams(max_speed_mps=1.0, max_accel_mps2=10.0, time_constant_s=0.1))
    assert res.response_time_s == pytest.approx(0.6, rel=0.25)
    assert res.rms_after_m < 0.5 * res.rms_before_m
    # the command line prints the same fit, ready to paste
    p = subprocess.run([sys.executable, "-m", "ground_station", "fit-vehicle", str(tmp_path)],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "[vehicle_model]" in p.stdout and "response_time_s" in p.stdout


def test_fit_vehicle_on_a_directory_without_a_run_is_one_line(tmp_path):
    p = subprocess.run([sys.executable, "-m", "ground_station", "fit-vehicle", str(tmp_path)],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "mission.toml" in p.stderr, p.stderr


def test_fit_vehicle_refuses_a_lockstep_run_and_a_sim_directory_in_one_line(tmp_path):
    """A lockstep run's mocks restart their time_boot_ms with the mission: the track's times went
    negative and fit-vehicle crashed (negative dimensions). A `sim` directory (which now has a
    mission.toml) gave four "could not open port" lines from pymavlink."""
    m = with_free_ports(load_mission(REPO / "config/paper/consensus.toml", ["run.duration_s=2.0"]))
    run_mission(m, RunOptions(out=tmp_path / "run", quiet=True))
    p = subprocess.run([sys.executable, "-m", "ground_station", "fit-vehicle", str(tmp_path / "run")],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "a lockstep run" in p.stderr, p.stderr
    geo = GeoFrame.from_mission(m.geo)
    with pytest.raises(ValueError, match=r"uav1.tlog: the vehicle's time_boot_ms goes back from \d+ to \d+ ms"):
        read_track(tmp_path / "run" / "tlogs" / "uav1.tlog", 1, geo, 0.9 * m.geo.flight_alt_m, m.vehicles[0].flavour)
    s = subprocess.run([sys.executable, "-m", "ground_station", "sim", "config/paper/consensus.toml", "--out",
                        str(tmp_path / "sim"), "--quiet", "--set", "run.duration_s=1.0"], cwd=REPO, timeout=120)
    assert s.returncode == 0
    p = subprocess.run([sys.executable, "-m", "ground_station", "fit-vehicle", str(tmp_path / "sim")],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "no tlogs/ (a `sim` directory?)" in p.stderr, p.stderr
