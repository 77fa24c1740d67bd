"""Sources (exact injected mass, moving deposits) and sinks (1:1 removal, overdose,
shared demand) of the plume."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import quad

from ground_station.plume import (
    ConstantSource,
    ExpSource,
    Grid,
    Plume,
    PulseSource,
    apply_sinks,
    deposit,
    footprint_weights,
    source_increment,
)


@pytest.fixture(autouse=True)
def strict_numpy():
    with np.errstate(all="raise", under="ignore"):
        yield


PAPER_SOURCE = dict(amplitude=20.0, decay_per_s=1.0, xy=(0.8, 0.2))


@pytest.mark.parametrize("method,wind", [("dct", (0.0, 0.0)), ("sparse", (0.0, 0.0)), ("sparse", (0.05, 0.1))])
def test_paper_source_injects_exactly_its_integral(method, wind):
    g = Grid(1.0, 1.0, 41, 41)
    p = Plume(g, 0.01, 0.01, [ExpSource(**PAPER_SOURCE)], wind_mps=wind, method=method)
    T = 0.0
    for _ in range(30):
        rep = p.advance(0.1, substeps=10)
        T += 0.1
        exact = 20.0 * (1.0 - math.exp(-p.t))
        assert abs(p.mass() - exact) <= 1e-10 * exact
        assert p.ledger.balance_error(p.mass()) <= 1e-10
        assert rep.injected == pytest.approx(20.0 * (math.exp(-(p.t - 0.1)) - math.exp(-p.t)), rel=1e-12)
    assert p.t == pytest.approx(3.0)
    assert p.ledger.injected == pytest.approx(20.0 * (1 - math.exp(-3.0)), rel=1e-12)


@pytest.mark.parametrize(
    "src",
    [
        ExpSource(20.0, 1.0, xy=(0.5, 0.5)),
        ExpSource(3.0, 0.0, xy=(0.5, 0.5)),
        ExpSource(5.0, 2.5, xy=(0.5, 0.5), start_s=0.7),
        ConstantSource(1.5, xy=(0.5, 0.5), start_s=0.3),
        PulseSource(4.0, 0.45, xy=(0.5, 0.5), start_s=0.35),
        PulseSource(4.0, 0.0, xy=(0.5, 0.5), start_s=0.35),
    ],
)
def test_profile_integrals_are_exact_and_additive(src):
    edges = np.linspace(0.0, 2.0, 41)
    parts = [src.mass_between(a, b) for a, b in zip(edges, edges[1:])]
    whole = src.mass_between(0.0, 2.0)
    assert sum(parts) == pytest.approx(whole, rel=1e-13, abs=1e-15)
    # against numerical quadrature of rate(t), split at the kinks of the profile
    brk = sorted({0.0, 2.0, *(x for x in (src.start_s, src.start_s + getattr(src, "duration_s", 0.0)) if 0 < x < 2)})
    numeric = sum(quad(src.rate, a, b, epsabs=1e-13, epsrel=1e-13)[0] for a, b in zip(brk, brk[1:]))
    assert whole == pytest.approx(numeric, rel=1e-10, abs=1e-12)
    assert src.mass_between(1.0, 1.0) == 0.0


def test_closed_forms():
    assert PulseSource(4.0, 0.45, xy=(0, 0), start_s=0.35).mass_between(0.0, 10.0) == pytest.approx(1.8, rel=1e-15)
    assert ConstantSource(1.5, xy=(0, 0)).mass_between(2.0, 4.5) == pytest.approx(3.75, rel=1e-15)
    assert ExpSource(20.0, 1.0, xy=(0, 0)).mass_between(0.0, 3.0) == pytest.approx(20 * (1 - math.exp(-3)), rel=1e-15)
    with pytest.raises(ValueError, match="t0 <= t1"):
        ConstantSource(1.0, xy=(0, 0)).mass_between(1.0, 0.5)


def test_deposit_is_exact_mass_with_exact_centre_and_clamped():
    g = Grid(2.0, 1.0, 20, 13)
    X, Y = g.mesh()
    for xy in ((0.731, 0.4177), (1.0, 0.5), (0.2, 0.3)):
        f = deposit(g, xy, 2.5)
        assert f.sum() * g.cell_area_m2 == pytest.approx(2.5, rel=1e-14)
        assert np.count_nonzero(f) <= 4 and f.min() >= 0
        com = (np.sum(X * f) / f.sum(), np.sum(Y * f) / f.sum())
        np.testing.assert_allclose(com, xy, atol=1e-13)  # bilinear keeps the first moment
    # outside the domain: clamped to the corner cell, still exact mass
    f = deposit(g, (-5.0, 7.0), 1.0)
    assert f[-1, 0] * g.cell_area_m2 == pytest.approx(1.0, rel=1e-14)
    assert np.count_nonzero(f) == 1


def test_moving_source_deposits_along_its_path():
    # With k = 0 the field is exactly the sum of the mid-step deposits.
    g = Grid(1.0, 1.0, 50, 50)
    path = [(0.0, 0.2, 0.2), (1.0, 0.8, 0.5), (2.0, 0.8, 0.9)]
    src = ConstantSource(1.0, path=path)
    assert src.position(-1.0) == (0.2, 0.2) and src.position(9.0) == (0.8, 0.9)
    assert src.position(0.5) == pytest.approx((0.5, 0.35))
    p = Plume(g, 0.0, 0.1, [src])
    X, Y = g.mesh()
    for step in range(20):
        before = p.rho.copy()
        p.advance(0.1)
        d = p.rho - before
        assert d.sum() * g.cell_area_m2 == pytest.approx(0.1, rel=1e-12)
        com = (np.sum(X * d) / d.sum(), np.sum(Y * d) / d.sum())
        np.testing.assert_allclose(com, src.position(0.1 * step + 0.05), atol=1e-12)
    assert p.mass() == pytest.approx(2.0, rel=1e-13)


def test_several_sources_at_once():
    g = Grid(1.0, 1.0, 30, 30)
    srcs = [ExpSource(**PAPER_SOURCE), ConstantSource(2.0, xy=(0.1, 0.9)), PulseSource(10.0, 0.2, xy=(0.5, 0.5), start_s=0.5)]
    inc, m = source_increment(g, srcs, 0.4, 0.9)
    expect = sum(s.mass_between(0.4, 0.9) for s in srcs)
    assert m == pytest.approx(expect, rel=1e-15)
    assert inc.sum() * g.cell_area_m2 == pytest.approx(expect, rel=1e-13)
    p = Plume(g, 0.01, 0.05, srcs)
    p.advance(1.0, substeps=20)
    assert p.mass() == pytest.approx(20 * (1 - math.exp(-1)) + 2.0 + 2.0, rel=1e-11)


def test_bad_source_input():
    with pytest.raises(ValueError, match="exactly one of xy"):
        ConstantSource(1.0)
    with pytest.raises(ValueError, match="ExpSource.amplitude"):
        ExpSource(-1.0, 1.0, xy=(0, 0))
    with pytest.raises(ValueError, match="PulseSource.duration_s"):
        PulseSource(1.0, float("nan"), xy=(0, 0))
    with pytest.raises(ValueError, match="strictly increasing"):
        ConstantSource(1.0, path=[(0, 0, 0), (0, 1, 1)])


# --------------------------------------------------------------------------- sinks


@pytest.mark.parametrize("kind", ["gaussian", "disc"])
def test_footprints_sum_to_one_and_respect_radius(kind):
    g = Grid(1.0, 1.0, 60, 60)
    xy = np.array([[0.5, 0.5], [0.0, 0.0], [0.97, 0.3], [-3.0, 0.4]])
    r = 0.05
    w = footprint_weights(g, xy, r, kind)
    assert w.shape == (4, 60, 60)
    np.testing.assert_allclose(w.sum(axis=(1, 2)), 1.0, rtol=1e-14)
    X, Y = g.mesh()
    cut = 3 * r if kind == "gaussian" else r
    for i in range(3):
        d = np.hypot(X - xy[i, 0], Y - xy[i, 1])
        assert np.all(w[i][d > cut + 1e-12] == 0)
        assert np.all(w[i][d < cut - 1e-12] > 0)
    if kind == "gaussian":
        d = np.hypot(X - 0.5, Y - 0.5)
        inside = d <= 3 * r
        ratio = w[0][inside] / np.exp(-d[inside] ** 2 / (2 * r * r))
        np.testing.assert_allclose(ratio, ratio[0], rtol=1e-12)
    # a footprint covering no centre falls back to the (clamped) cell under the UAV
    assert w[3, 24, 0] == 1.0


def test_tiny_footprint_goes_to_nearest_cell():
    g = Grid(1.0, 1.0, 10, 10)
    w = footprint_weights(g, [[0.33, 0.71]], 0.0, "disc")
    assert w[0, 7, 3] == 1.0 and w.sum() == 1.0
    with pytest.raises(ValueError, match="footprint kind"):
        footprint_weights(g, [[0.3, 0.3]], 0.1, "square")
    with pytest.raises(ValueError, match="radius_m"):
        footprint_weights(g, [[0.3, 0.3]], -0.1)


def test_sink_with_plenty_of_pollutant_removes_its_amount():
    g = Grid(1.0, 1.0, 40, 40)
    rho = np.full(g.shape, 5.0)
    w = footprint_weights(g, [[0.5, 0.5], [0.2, 0.8]], 0.05)
    amounts = np.array([0.01, 0.003])
    new, removed, wasted = apply_sinks(g, rho, w, amounts)
    np.testing.assert_allclose(removed, amounts, rtol=1e-13)
    np.testing.assert_allclose(wasted, 0.0, atol=1e-17)
    assert g.mass(rho) - g.mass(new) == pytest.approx(amounts.sum(), rel=1e-10)


def test_overdose_is_wasted_and_rho_stays_non_negative():
    g = Grid(1.0, 1.0, 40, 40)
    rho = g.zeros()
    rho[20, 20] = 3.0  # mass 3 * cell area
    m = g.mass(rho)
    w = footprint_weights(g, [[0.5125, 0.5125]], 0.05, "disc")
    new, removed, wasted = apply_sinks(g, rho, w, [1.0])
    assert removed[0] == pytest.approx(m, rel=1e-12)
    assert wasted[0] == pytest.approx(1.0 - m, rel=1e-12)
    assert removed[0] + wasted[0] == pytest.approx(1.0, rel=1e-15)
    assert new.min() == 0.0 and g.mass(new) == 0.0


def test_overlapping_sinks_share_in_proportion_to_demand():
    g = Grid(1.0, 1.0, 30, 30)
    rho = np.full(g.shape, 0.1)
    w = footprint_weights(g, [[0.5, 0.5], [0.5, 0.5]], 0.1)
    a = np.array([1.0, 3.0])  # far more than the 0.1 units of pollutant in the whole domain
    new, removed, wasted = apply_sinks(g, rho, w, a)
    assert removed[1] / removed[0] == pytest.approx(3.0, rel=1e-12)
    np.testing.assert_allclose(removed + wasted, a, rtol=1e-14)
    assert new.min() >= 0.0
    # partially overlapping footprints: shares are per cell, total removal is min(mass, demand)
    w2 = footprint_weights(g, [[0.4, 0.5], [0.6, 0.5]], 0.1)
    a2 = np.array([0.02, 0.05])
    new2, removed2, wasted2 = apply_sinks(g, rho, w2, a2)
    demand = np.tensordot(a2, w2, axes=1)
    cell_mass = rho * g.cell_area_m2
    assert removed2.sum() == pytest.approx(np.minimum(cell_mass, demand).sum(), rel=1e-12)
    np.testing.assert_allclose(removed2 + wasted2, a2, rtol=1e-14)
    assert np.all(wasted2 > 0) and new2.min() >= 0


def test_plume_ledger_tracks_sinks_per_uav():
    g = Grid(1.0, 1.0, 51, 51)
    p = Plume(g, 0.01, 0.01, [ExpSource(**PAPER_SOURCE)], footprint_radius_m=0.05)
    xy = np.array([[0.33, 0.33], [0.33, 0.66], [0.66, 0.33], [0.8, 0.2]])
    rate = np.array([1.0, 0.5, 2.0, 3.0])
    tot_r, tot_w = np.zeros(4), np.zeros(4)
    for _ in range(20):
        rep = p.advance(0.1, xy, rate, substeps=10)
        np.testing.assert_allclose(rep.removed + rep.wasted, rate * 0.1, rtol=1e-12)
        tot_r += rep.removed
        tot_w += rep.wasted
        assert p.ledger.balance_error(p.mass()) <= 1e-10
        assert p.rho.min() >= 0
        assert rep.mass_samples.shape == (10, 2)
        assert rep.max_mass_in_step == rep.mass_samples[:, 1].max()
    np.testing.assert_allclose(p.ledger.neutralized_per_uav, tot_r)
    np.testing.assert_allclose(p.ledger.wasted_per_uav, tot_w)
    assert p.ledger.neutralized_per_uav[3] > p.ledger.neutralized_per_uav[1]  # the UAV on the source removes most
    with pytest.raises(ValueError, match="sink_rate"):
        p.advance(0.1, xy, -rate)


@given(st.lists(st.tuples(st.floats(-0.1, 1.1), st.floats(-0.1, 1.1)), min_size=1, max_size=24),
       st.floats(0.0, 0.2), st.sampled_from(["gaussian", "disc"]))
@settings(max_examples=60, deadline=None)
def test_sink_operator_triplets_are_exactly_the_dense_footprints(xy, radius, kind):
    """The prepared operator's (uav, cell, weight) triplets put back on the grid give the
    dense footprints exactly, and its touched cells are sorted and distinct (np.unique's)."""
    from ground_station.plume.sinks import SinkOperator, footprint_boxes

    g = Grid(1.0, 1.0, 37, 29)
    op = SinkOperator(g, footprint_boxes(g, xy, radius, kind))
    dense = np.zeros((len(xy), g.ny * g.nx))
    np.add.at(dense, (op.rows, op.cells[op.col]), op.vals)
    np.testing.assert_array_equal(dense.reshape(len(xy), g.ny, g.nx), footprint_weights(g, xy, radius, kind))
    np.testing.assert_array_equal(op.cells, np.unique(op.cells[op.col]))


@given(st.lists(st.lists(st.floats(0.0, 0.02), min_size=3, max_size=3), min_size=2, max_size=6))
@settings(max_examples=40, deadline=None)
def test_a_prepared_sink_operator_reused_gives_what_a_fresh_one_gives(sequence):
    """A :class:`SinkOperator` keeps the amounts it last checked (the same ones come at every
    sub-step): applied to a sequence of amounts in one array changed in place between calls
    (zeros included), each result is the one a fresh operator gives, bit for bit, and a bad
    amount is still refused after a good one."""
    from ground_station.plume.sinks import SinkOperator, footprint_boxes

    g = Grid(1.0, 1.0, 30, 24)
    xy = np.array([[0.3, 0.3], [0.35, 0.32], [0.8, 0.6]])
    rho = deposit(g, [0.32, 0.31], 1.0) + deposit(g, [0.8, 0.6], 0.01)
    fp = footprint_boxes(g, xy, 0.05)
    op = SinkOperator(g, fp)
    amounts = np.zeros(3)
    for row in sequence + sequence[:1]:
        amounts[:] = row  # the same array, new values
        got = op.apply(rho, amounts)
        want = SinkOperator(g, fp).apply(rho, np.array(row))
        for x, y in zip(got, want):
            np.testing.assert_array_equal(x, y)
    amounts[1] = -1.0
    with pytest.raises(ValueError, match="sink amounts"):
        op.apply(rho, amounts)
