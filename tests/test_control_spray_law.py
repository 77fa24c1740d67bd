"""The spray law's two readings of (3.5): k_pr times the mean concentration over V̄_i (as the
paper prints it) or times the pollutant P_total_i over V̄_i (``spray.law = "mass"``)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from ground_station.simulate import simulate
from onboard.control import CONTROLLERS, CellStats, ControlParams
from onboard.control.params import ControlParamsError
from sprayswarm.config import ConfigError, load_mission

REPO = Path(__file__).resolve().parents[1]
POS = np.array([[0.33, 0.33], [0.33, 0.66], [0.66, 0.33], [0.66, 0.66]])


def stats() -> CellStats:
    p_total = np.array([0.5, 0.0, 3.0, 1.2])
    count = np.array([200, 210, 40, 180])
    area = 1.0 / 841
    return CellStats(mass=p_total / area, p_total=p_total, mean_rho=p_total / (count * area), count=count,
                     centroid=POS + 0.01)


@pytest.mark.parametrize("algorithm", ["cvt", "consensus"])
def test_the_mass_law_sprays_k_pr_times_p_total_and_moves_alike(algorithm):
    st = stats()
    adj = ~np.eye(4, dtype=bool)
    plans = {}
    for law in ("mean", "mass"):
        prm = ControlParams(algorithm=algorithm, k_pr=0.3, k_a=0.1, spray_law=law, max_spray_rate=2.0)
        plans[law] = CONTROLLERS[algorithm](prm, np.arange(1, 5), POS, np.zeros((4, 2)), st, adj, np.zeros(4))
    np.testing.assert_allclose(plans["mass"].spray_rate, np.minimum(0.3 * st.p_total, 2.0), rtol=1e-15)
    np.testing.assert_allclose(plans["mean"].spray_rate, np.minimum(0.3 * st.mean_rho, 2.0), rtol=1e-15)
    # the law changes how much, not where: the same setpoints
    np.testing.assert_array_equal(plans["mass"].setpoint, plans["mean"].setpoint)
    assert plans["mass"].spray_rate[2] < plans["mean"].spray_rate[2]  # #3's small cell no longer sprays faster


def test_the_law_comes_from_the_config_and_a_bad_one_is_refused_in_one_line():
    m = load_mission(REPO / "config/paper/cvt.toml", ["spray.law=mass"])
    assert ControlParams.from_mission(m).spray_law == "mass"
    assert ControlParams.from_mission(load_mission(REPO / "config/paper/cvt.toml")).spray_law == "mean"
    with pytest.raises(ConfigError, match=r"spray\.law: Input should be 'mean' or 'mass'"):
        load_mission(REPO / "config/paper/cvt.toml", ["spray.law=sum"])
    with pytest.raises(ControlParamsError, match="spray_law"):
        ControlParams(spray_law="sum")


def test_a_mass_law_mission_sprays_a_fixed_fraction_of_what_each_uav_senses():
    """In `sim`, every unsaturated, unbudgeted UAV's spray over a period is k_pr times the
    P_total_i it sensed at the period's start (to the pump command's float32 resolution: the
    rate goes to the autopilot as a fraction of the pump's 10 units/s), and the ledger holds."""
    m = load_mission(REPO / "config/paper/cvt.toml", ["spray.law=mass", "spray.k_pr=0.3", "run.duration_s=3"])
    res = simulate(m)
    rates = np.array([t.spray_rate for t in res.ticks])
    p_total = np.array([t.p_total for t in res.ticks])
    assert rates.max() > 0.5 and math.isinf(m.spray.max_rate)
    np.testing.assert_allclose(rates, 0.3 * p_total, rtol=1e-6, atol=m.vehicle_model.pump_max_rate * 2.0**-22)
    assert res.max_balance_error < 1e-10
