"""Hypothesis properties of the plume: for random grids, sources, sinks, footprints, winds
and step patterns, ρ stays ≥ 0 and the mass ledger balances to 1e-10 after every step."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ground_station.plume import (
    ConstantSource,
    ExpSource,
    Grid,
    Plume,
    PulseSource,
    CellSinkOperator,
    apply_sinks,
    cell_footprints,
    footprint_weights,
)

SETTINGS = settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])

coord = st.floats(-0.2, 1.2, allow_nan=False)  # (fractions of W/H) also outside the domain


@st.composite
def sources(draw, W, H):
    kind = draw(st.sampled_from(["exp", "const", "pulse"]))
    moving = draw(st.booleans())
    if moving:
        n = draw(st.integers(2, 4))
        times = np.cumsum(draw(st.lists(st.floats(0.05, 1.0), min_size=n, max_size=n)))
        pts = [(float(t), draw(coord) * W, draw(coord) * H) for t in times]
        where = dict(path=pts)
    else:
        where = dict(xy=(draw(coord) * W, draw(coord) * H))
    start = draw(st.floats(0.0, 0.5))
    if kind == "exp":
        return ExpSource(draw(st.floats(0.0, 50.0)), draw(st.floats(0.0, 5.0)), start_s=start, **where)
    if kind == "const":
        return ConstantSource(draw(st.floats(0.0, 10.0)), start_s=start, **where)
    return PulseSource(draw(st.floats(0.0, 20.0)), draw(st.floats(0.0, 0.5)), start_s=start, **where)


@st.composite
def scenarios(draw):
    W = draw(st.floats(0.5, 50.0))
    H = draw(st.floats(0.5, 50.0))
    g = Grid(W, H, draw(st.integers(1, 18)), draw(st.integers(1, 18)))
    windy = draw(st.booleans())
    wind = (draw(st.floats(-2.0, 2.0)), draw(st.floats(-2.0, 2.0))) if windy else (0.0, 0.0)
    k = draw(st.floats(0.0, 0.5)) * W * H  # scale with the domain
    srcs = draw(st.lists(sources(W, H), max_size=3))
    n = draw(st.integers(0, 4))
    kind = draw(st.sampled_from(["gaussian", "disc", "cell"]))
    radius = draw(st.floats(0.0, 0.3)) * min(W, H)
    steps = []
    for _ in range(draw(st.integers(1, 5))):
        xy = np.array([[draw(coord) * W, draw(coord) * H] for _ in range(n)]).reshape(n, 2)
        rate = np.array([draw(st.floats(0.0, 30.0)) for _ in range(n)])
        steps.append((draw(st.floats(0.01, 0.5)), xy, rate, draw(st.integers(1, 4))))
    initial = draw(st.sampled_from([None, "random"]))
    return g, k, wind, srcs, kind, radius, steps, initial


@SETTINGS
@given(scenarios(), st.integers(0, 2**32 - 1))
def test_rho_non_negative_and_ledger_balances_every_step(scn, seed):
    g, k, wind, srcs, kind, radius, steps, initial = scn
    rng = np.random.default_rng(seed)
    init = rng.random(g.shape) ** 3 * rng.uniform(0, 5) if initial == "random" else None
    with np.errstate(all="raise", under="ignore"):
        p = Plume(g, k, 0.1, srcs, wind_mps=wind, initial=init, footprint_radius_m=radius, footprint_kind=kind)
        for duration, xy, rate, sub in steps:
            t0 = p.t
            rep = p.advance(duration, xy, rate, substeps=sub)
            assert p.rho.min() >= 0.0
            assert p.ledger.balance_error(p.mass()) <= 1e-10
            np.testing.assert_allclose(rep.removed + rep.wasted, rate * duration, rtol=1e-10, atol=1e-12)
            assert np.all(rep.removed >= 0) and np.all(rep.wasted >= 0)
            expect_inj = sum(s.mass_between(t0, p.t) for s in srcs)
            assert rep.injected == pytest.approx(expect_inj, rel=1e-10, abs=1e-12)
            # clipping only ever fixes roundoff
            assert rep.clipped <= 1e-12 * max(p.ledger.scale(), 1e-300)
            assert rep.mass_samples[-1, 1] == pytest.approx(p.mass(), rel=1e-14, abs=1e-300)


@SETTINGS
@given(
    st.integers(1, 12),
    st.integers(1, 12),
    st.integers(0, 5),
    st.sampled_from(["gaussian", "disc"]),
    st.floats(0.0, 0.5),
    st.integers(0, 2**32 - 1),
)
def test_apply_sinks_invariants(nx, ny, n, kind, radius, seed):
    rng = np.random.default_rng(seed)
    g = Grid(1.0, 2.0, nx, ny)
    rho = rng.random(g.shape) * (rng.random(g.shape) < 0.6)  # some empty cells
    xy = rng.uniform(-0.2, 2.2, size=(n, 2))
    amounts = rng.exponential(0.2, size=n) * (rng.random(n) < 0.8)
    with np.errstate(all="raise", under="ignore"):
        w = footprint_weights(g, xy, radius, kind)
        new, removed, wasted = apply_sinks(g, rho, w, amounts)
    np.testing.assert_allclose(w.sum(axis=(1, 2)), 1.0, rtol=1e-13)
    assert new.min() >= 0.0
    assert np.all(new <= rho)
    np.testing.assert_allclose(removed + wasted, amounts, rtol=1e-12, atol=1e-15)
    assert g.mass(rho) - g.mass(new) == pytest.approx(removed.sum(), rel=1e-10, abs=1e-14)
    demand = np.tensordot(amounts, w, axes=1) if n else np.zeros(g.shape)
    # a cell either keeps its surplus or is emptied
    np.testing.assert_allclose(new * g.cell_area_m2, np.maximum(rho * g.cell_area_m2 - demand, 0.0), atol=1e-13)


@SETTINGS
@given(st.integers(1, 14), st.integers(1, 14), st.integers(0, 5), st.floats(0.0, 1.5), st.integers(0, 2**32 - 1))
def test_cell_footprints_are_the_sensed_cells_weighted_by_rho(nx, ny, n, radius, seed):
    """Each ``cell`` footprint sums to 1, lies in its own Voronoi cell within ``radius``, is
    proportional to ρ there (uniform where the cell holds nothing), and no two overlap; a spray
    no larger than the cell's mass removes the same fraction of each of its cells and wastes nothing."""
    rng = np.random.default_rng(seed)
    g = Grid(1.0, 2.0, nx, ny)
    rho = rng.random(g.shape) * (rng.random(g.shape) < 0.6)
    xy = rng.uniform(-0.2, 2.2, size=(n, 2))
    with np.errstate(all="raise", under="ignore"):
        w = cell_footprints(g, rho, xy, radius).dense()
    assert w.shape == (n,) + g.shape
    np.testing.assert_allclose(w.sum(axis=(1, 2)), 1.0, rtol=1e-13)
    X, Y = g.mesh()
    d2 = (X[None] - xy[:, 0, None, None]) ** 2 + (Y[None] - xy[:, 1, None, None]) ** 2
    own = np.zeros(n, bool)  # footprints on their own sensed cell (the others: the cell under the UAV)
    for k in range(n):
        support = w[k] > 0
        in_cell = bool((d2[k][support] <= d2[:, support].min(axis=0)).all() and (d2[k][support] <= radius * radius).all())
        if support.sum() == 1 and not in_cell:
            continue  # no centre in its sensed cell: the cell under the UAV
        own[k] = True
        assert np.all(d2[k][support] <= radius * radius * (1 + 1e-12))
        assert np.all(d2[k][support] <= d2[:, support].min(axis=0))  # its own Voronoi cell
        mine = support if rho[support].sum() == 0 else support & (rho > 0)
        ratio = w[k][mine] / (rho[mine] if rho[support].sum() > 0 else 1.0)
        np.testing.assert_allclose(ratio, ratio[0], rtol=1e-12)
    if n:
        assert (np.count_nonzero(w[own], axis=0) <= 1).all()
        cell_mass = np.array([g.mass(rho * (w[k] > 0)) for k in range(n)])
        amounts = cell_mass * rng.uniform(0, 1, n) * own  # (a fallback cell may be another UAV's too)
        with np.errstate(all="raise", under="ignore"):
            new, removed, wasted = apply_sinks(g, rho, cell_footprints(g, rho, xy, radius), amounts)
        np.testing.assert_allclose(wasted, 0.0, atol=1e-12)
        for k in np.flatnonzero(own):
            cells = (w[k] > 0) & (rho > 0)
            if cells.any():
                np.testing.assert_allclose(new[cells] / rho[cells], 1 - amounts[k] / cell_mass[k], rtol=1e-9, atol=1e-12)


def test_cell_footprint_on_a_uniform_field_is_linear_removal():
    """Analytic: one UAV whose sensed cell is the whole domain sprays a constant rate u on a
    uniform field with no source: the field stays uniform (uniform removal, zero-flux diffusion),
    its mass falls as M0 − u·t exactly, nothing is wasted until it is gone, then all of it is."""
    g = Grid(1.0, 1.0, 20, 20)
    p = Plume(g, 0.01, 0.01, (), initial=np.full(g.shape, 0.9), footprint_radius_m=2.0, footprint_kind="cell")
    m0, u = p.mass(), 0.5
    for step in range(1, 4):
        rep = p.advance(0.5, [[0.3, 0.6]], [u], substeps=5)
        assert p.mass() == pytest.approx(m0 - u * 0.5 * step, rel=1e-12)
        np.testing.assert_allclose(p.rho, p.rho.mean(), rtol=1e-10)
        assert rep.wasted[0] == pytest.approx(0.0, abs=1e-12)
    rep = p.advance(0.5, [[0.3, 0.6]], [u], substeps=5)  # 0.15 left, 0.25 sprayed
    assert p.mass() == pytest.approx(0.0, abs=1e-12)
    assert rep.removed[0] == pytest.approx(m0 - u * 1.5, rel=1e-12)
    assert rep.wasted[0] == pytest.approx(u * 0.5 - (m0 - u * 1.5), rel=1e-12)


def test_cell_kind_is_refused_where_weights_cannot_follow_the_field():
    g = Grid(1.0, 1.0, 4, 4)
    with pytest.raises(ValueError, match="cell_footprints"):
        footprint_weights(g, [[0.5, 0.5]], 0.2, "cell")


@SETTINGS
@given(st.integers(1, 14), st.integers(1, 14), st.integers(0, 5), st.floats(0.0, 1.5), st.integers(0, 2**32 - 1))
def test_cell_sink_operator_is_the_cell_footprints(nx, ny, n, radius, seed):
    """The prepared ``cell`` operator (labels once, a fraction per cell) removes what the explicit
    ρ-weighted footprints remove, for sprays below, at and above each cell's mass."""
    rng = np.random.default_rng(seed)
    g = Grid(1.0, 2.0, nx, ny)
    rho = rng.random(g.shape) * (rng.random(g.shape) < 0.6)
    rho[rng.random(g.shape) < 0.05] = -1e-17  # roundoff left by a solver step
    xy = rng.uniform(-0.2, 2.2, size=(n, 2))
    amounts = rng.exponential(0.3, size=n) * (rng.random(n) < 0.8)
    with np.errstate(all="raise", under="ignore"):
        want = apply_sinks(g, rho, cell_footprints(g, rho, xy, radius), amounts)
        got = apply_sinks(g, rho, CellSinkOperator(g, xy, radius), amounts)
    for a, b in zip(got, want):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15)


def _reference_advance(p: Plume, duration, xy, rate, sub):
    """Plume.advance spelled out with the pure substep() on fresh arrays (its definition)."""
    from ground_station.plume import SinkOperator, footprint_boxes, substep

    dt = duration / sub
    solver = p.solver_for(dt)
    if p.footprint_kind == "cell":
        weights = CellSinkOperator(p.grid, xy, p.footprint_radius_m)
    else:
        weights = SinkOperator(p.grid, footprint_boxes(p.grid, xy, p.footprint_radius_m, p.footprint_kind))
    rho, out = p.rho, []
    for m in range(sub):
        r = substep(p.grid, solver, rho, p.t + m * dt, p.sources, weights, rate * dt)
        rho = r.rho
        out.append((r.removed, r.wasted, r.injected, r.clipped, p.grid.mass(rho)))
    return rho, out


@SETTINGS
@given(scenarios(), st.integers(0, 2**32 - 1))
def test_advance_is_substep_after_substep_to_the_last_bit(scn, seed):
    """Plume.advance works on one field in place (sources and prepared sinks): every number it
    gives, and the ledger it keeps, are those of substep() on fresh arrays, bit for bit."""
    g, k, wind, srcs, kind, radius, steps, initial = scn
    rng = np.random.default_rng(seed)
    init = rng.random(g.shape) ** 3 * rng.uniform(0, 5) if initial == "random" else None
    p = Plume(g, k, 0.1, srcs, wind_mps=wind, initial=init, footprint_radius_m=radius, footprint_kind=kind)
    ledger = dict(injected=p.ledger.injected, neutralized=0.0, wasted=0.0, clipped=0.0)
    per_uav = [np.zeros(len(steps[0][2])), np.zeros(len(steps[0][2]))]  # the ledger's per-UAV sums
    for duration, xy, rate, sub in steps:
        rho, parts = _reference_advance(p, duration, xy, rate, sub)
        rep = p.advance(duration, xy, rate, substeps=sub)
        assert np.array_equal(p.rho, rho)
        removed, wasted = np.zeros(len(rate)), np.zeros(len(rate))
        for m, (rem, was, inj, clip, mass) in enumerate(parts):
            removed += rem
            wasted += was
            ledger["injected"] += inj
            ledger["neutralized"] += float(rem.sum())
            ledger["wasted"] += float(was.sum())
            ledger["clipped"] += clip
            per_uav = [per_uav[0] + rem, per_uav[1] + was] if len(rem) else per_uav
            assert rep.mass_samples[m, 1] == mass
        assert np.array_equal(rep.removed, removed) and np.array_equal(rep.wasted, wasted)
        assert rep.injected == sum(x[2] for x in parts) and rep.clipped == sum(x[3] for x in parts)
        got = p.ledger.as_dict()
        assert {key: got[key] for key in ledger} == ledger
        if len(rate):
            assert got["neutralized_per_uav"] == per_uav[0].tolist() and got["wasted_per_uav"] == per_uav[1].tolist()
