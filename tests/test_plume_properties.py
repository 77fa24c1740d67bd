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
    apply_sinks,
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
    kind = draw(st.sampled_from(["gaussian", "disc"]))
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
