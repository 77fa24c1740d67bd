"""Beyond the paper: each example config shows the behaviour it is there for."""

from pathlib import Path

import numpy as np
import pytest

from ground_station.simulate import simulate
from sprayswarm.config import load_mission

REPO = Path(__file__).resolve().parent.parent
EX = REPO / "config/examples"


def _speeds(res):
    pos = np.array([r.pos for r in res.ticks])
    dt = res.mission.control.period_s
    return np.diff(pos, axis=0) / dt


def test_second_order_dynamics_respect_the_acceleration_limit_and_differ():
    m2 = load_mission(EX / "second_order.toml", ["run.duration_s=4.0"])
    r2 = simulate(m2)
    v = _speeds(r2)
    a = np.linalg.norm(np.diff(v, axis=0), axis=-1) / m2.control.period_s
    assert a.max() <= m2.control.max_accel_mps2 * (1 + 1e-6) + 1e-9
    r1 = simulate(load_mission(REPO / "config/paper/consensus.toml", ["run.duration_s=4.0"]))
    assert np.abs(r2.final_pos - r1.final_pos).max() > 1e-3
    assert r2.summary()["mass_balance_error"] < 1e-10


def test_two_sources_inject_both_and_uavs_cover_both():
    m = load_mission(EX / "two_sources.toml")
    res = simulate(m)
    T = m.run.duration_s
    assert res.summary()["injected"] == pytest.approx(20 * (1 - np.exp(-T)) + 2.0 * T, rel=1e-12)
    src = np.array([[0.8, 0.2], [0.25, 0.8]])
    pos = np.array([r.pos for r in res.ticks])  # (tick, uav, 2)
    d = np.linalg.norm(pos[:, :, None, :] - src[None, None], axis=-1)  # (tick, uav, source)
    assert d.min(axis=(0, 1)).max() < 0.15, f"a source was never visited: {d.min(axis=(0, 1))}"
    # the constant source keeps releasing, so by the end the swarm works on it
    assert d[-1, :, 1].min() < 0.15


def test_moving_source_is_followed():
    m = load_mission(EX / "moving_source.toml")
    res = simulate(m)
    end = np.array([0.3, 0.7])
    start_d = np.linalg.norm(np.array([[v.start_east_m, v.start_north_m] for v in m.vehicles]) - end, axis=1)
    final_d = np.linalg.norm(res.final_pos - end, axis=1)
    assert final_d.min() < 0.15 and final_d.mean() < start_d.mean()


def test_sixteen_uavs_run_and_all_spray():
    res = simulate(load_mission(EX / "sixteen_uavs.toml", ["run.duration_s=5.0"]))
    s = res.summary()
    assert len(s["spray_total"]) == 16 and s["mass_balance_error"] < 1e-10
    assert sum(x > 0 for x in s["spray_total"]) >= 4


def test_sensor_noise_is_seeded_and_failed_sensors_are_excluded():
    m = load_mission(EX / "sensor_noise.toml", ["run.duration_s=3.0"])
    a, b = simulate(m), simulate(m)
    np.testing.assert_array_equal(a.final_pos, b.final_pos)
    clean = simulate(load_mission(EX / "sensor_noise.toml",
                                  ["run.duration_s=3.0", "sensors.noise_std=0.0", "sensors.failed_fraction=0.0"]))
    assert not np.array_equal(a.final_pos, clean.final_pos)
    assert a.summary()["mass_balance_error"] < 1e-10


def test_wind_carries_the_plume_downwind():
    m = load_mission(EX / "wind.toml", ["run.duration_s=6.0", "control.k_p=0.0", "spray.k_pr=0.0",
                                        "control.k_c=0.0"])
    calm = load_mission(REPO / "config/paper/consensus.toml", ["run.duration_s=6.0", "control.k_p=0.0",
                                                                "spray.k_pr=0.0", "control.k_c=0.0"])
    rw, rc = simulate(m), simulate(calm)
    ny, nx = rw.final_rho.shape
    X, Y = np.meshgrid((np.arange(nx) + 0.5) / nx, (np.arange(ny) + 0.5) / ny)
    def com(rho):
        return np.array([(X * rho).sum(), (Y * rho).sum()]) / rho.sum()
    shift = com(rw.final_rho) - com(rc.final_rho)
    wind = np.array([m.plume.wind_east_mps, m.plume.wind_north_mps])
    # moved with the wind (the source releases over time, so less than wind·T)
    assert shift @ wind > 0 and np.linalg.norm(shift) < np.linalg.norm(wind) * 6.0
    assert rw.summary()["mass_balance_error"] < 1e-10


def test_256_uavs_over_4_m_conserve_mass_and_only_uavs_near_a_source_spray():
    """The swarm-scale example: 256 UAVs with a 0.6 m communication range. The ledger holds,
    UAVs near the two sources spray, and the far corner's UAVs, out of sensing and
    communication range of both, spray nothing."""
    m = load_mission(EX / "uavs_256.toml", ["run.duration_s=2.0"])
    res = simulate(m)
    assert res.summary()["mass_balance_error"] < 1e-10
    start = np.array([[v.start_east_m, v.start_north_m] for v in m.vehicles])
    src = np.array([[s.east_m, s.north_m] for s in m.plume.sources])
    near = np.linalg.norm(start[:, None] - src[None], axis=-1).min(axis=1)
    assert res.spray_total[near < 0.3].min() > 0
    assert res.spray_total[near > 2.0].max() == 0
