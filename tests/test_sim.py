"""The one-process simulation: the four paper cases, the examples and the paper's claims
checked as invariants (never against hard-coded numbers)."""

from pathlib import Path

import numpy as np
import pytest

from ground_station.simulate import simulate
from sprayswarm.config import load_mission

REPO = Path(__file__).resolve().parent.parent
PAPER = ["cvt", "consensus", "cvt_spray_limit", "consensus_spray_limit"]


@pytest.fixture(scope="module")
def paper_results():
    return {name: simulate(load_mission(REPO / "config" / "paper" / f"{name}.toml")) for name in PAPER}


@pytest.mark.parametrize("name", PAPER)
def test_paper_case_ledger_and_budgets(paper_results, name):
    res = paper_results[name]
    s = res.summary()
    m = res.mission
    # ledger: initial + injected − neutralized = ∫ρ at every step
    assert s["mass_balance_error"] < 1e-10
    assert max(r.balance_error for r in res.ticks) < 1e-10
    # the whole 20·e^{-t} release is injected by the final time, up to e^{-T}
    assert s["injected"] == pytest.approx(20 * (1 - np.exp(-m.run.duration_s)), rel=1e-12)
    # one unit of spray neutralizes one unit of pollutant: spray = neutralized + wasted
    np.testing.assert_allclose(np.array(s["spray_total"]),
                               np.array(s["neutralized"]) + np.array(s["spray_wasted"]), rtol=1e-9, atol=1e-12)
    assert s["P_final"] == pytest.approx(s["injected"] - sum(s["neutralized"]), rel=1e-9)
    # P_max is the largest sampled mass and happens inside the run
    assert 0 < s["t_max"] <= s["t_final"] and s["P_max"] >= s["P_final"]
    if m.spray.budget == "per_uav":
        assert max(s["spray_total"]) <= m.spray.k_s * (1 + 1e-9)
    if np.isfinite(m.spray.max_rate):
        assert max(r.spray_rate.max() for r in res.ticks) <= m.spray.max_rate * (1 + 1e-6)
    # the geofence: every position stays in the domain
    pos = np.array([r.pos for r in res.ticks])
    assert pos.min() >= 0 and pos[..., 0].max() <= m.domain.width_m and pos[..., 1].max() <= m.domain.height_m


def test_simulation_is_deterministic():
    m = load_mission(REPO / "config/examples/sensor_noise.toml")
    a, b = simulate(m), simulate(m)
    np.testing.assert_array_equal(a.mass, b.mass)
    np.testing.assert_array_equal(a.final_pos, b.final_pos)
    c = simulate(m, rng=np.random.default_rng(999))
    assert not np.array_equal(a.mass, c.mass), "noise must depend on the seed"


def test_nearest_uav_reacts_first(paper_results):
    """#3 starts nearest the source, so it enters the affected area first (paper Fig 2)."""
    s = paper_results["consensus"].summary()
    arrival = {int(k): v for k, v in s["arrival_time_s"].items() if v is not None}
    assert min(arrival, key=arrival.get) == 3


@pytest.mark.parametrize("name", sorted(p.stem for p in (REPO / "config/examples").glob("*.toml")))
def test_examples_run_with_exact_ledger(name):
    m = load_mission(REPO / "config/examples" / f"{name}.toml", ["run.duration_s=3.0"])
    res = simulate(m)
    s = res.summary()
    assert s["mass_balance_error"] < 1e-10
    assert len(s["spray_total"]) == len(m.vehicles)
    assert all(np.isfinite(s["spray_total"]))
