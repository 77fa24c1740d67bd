"""Voronoi cells: partition, cell_stats (centroids, NaN handling, locality), adjacency."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.control import (
    CellStats,
    ControlInputError,
    adjacency_from_range,
    cell_stats,
    nearest_agent,
    partition,
)
from tests.control_helpers import _strict_fp, paper_sensors  # noqa: F401 (fixture)


def cell_centres(m: int) -> np.ndarray:
    g = (np.arange(m) + 0.5) / m
    x, y = np.meshgrid(g, g)
    return np.column_stack([x.ravel(), y.ravel()])


def reference_labels(sensors: np.ndarray, agents: np.ndarray) -> np.ndarray:
    """Nearest agent by a plain Python loop; ties to the lower index."""
    out = []
    for q in sensors:
        best, best_d = -1, math.inf
        for i, p in enumerate(agents):
            d = (q[0] - p[0]) ** 2 + (q[1] - p[1]) ** 2
            if d < best_d:
                best, best_d = i, d
        out.append(best)
    return np.array(out)


# --- partition -------------------------------------------------------------------------


def test_partition_matches_loop_reference():
    rng = np.random.default_rng(1)
    s = paper_sensors()
    for n in (1, 3, 17):
        a = rng.random((n, 2))
        np.testing.assert_array_equal(partition(s, a), reference_labels(s, a))


def test_partition_many_agents_uses_blocks_consistently():
    # n large enough that the sensors are processed in several blocks
    rng = np.random.default_rng(2)
    s = rng.random((2000, 2))
    a = rng.random((300, 2))
    labels, d2 = nearest_agent(s, a)
    full = ((s[:, None, :] - a[None, :, :]) ** 2).sum(axis=2)
    np.testing.assert_array_equal(labels, full.argmin(axis=1))
    np.testing.assert_allclose(d2, full.min(axis=1), rtol=1e-15, atol=0)


def test_partition_ties_go_to_lower_index_or_lowest_id():
    # sensor x = 0.5 is exactly equidistant from agents at x = 0.25 and x = 0.75
    s = np.array([[0.5, 0.5], [0.5, 0.1]])
    a = np.array([[0.75, 0.5], [0.25, 0.5]])
    np.testing.assert_array_equal(partition(s, a), [0, 0])
    # with ids, the tie goes to the lowest id whatever the row order
    np.testing.assert_array_equal(partition(s, a, ids=np.array([7, 3])), [1, 1])
    np.testing.assert_array_equal(partition(s, a[::-1], ids=np.array([3, 7])), [0, 0])


def test_partition_rejects_bad_shapes():
    with pytest.raises(ControlInputError, match="agents_xy"):
        partition(paper_sensors(), np.zeros((0, 2)))
    with pytest.raises(ControlInputError, match="sensor_xy"):
        partition(np.zeros((5, 3)), np.zeros((1, 2)))


# --- centroids -------------------------------------------------------------------------


def direct_stats(s, v, a, r_s):
    """Independent per-agent computation of (count, mass, centroid) by explicit masks."""
    labels = reference_labels(s, a)
    out = []
    for i, p in enumerate(a):
        m = (labels == i) & np.isfinite(v) & (np.hypot(s[:, 0] - p[0], s[:, 1] - p[1]) <= r_s)
        out.append((m.sum(), v[m].sum(), s[m].mean(axis=0) if m.any() else p))
    return out


def test_uniform_density_centroid_is_mean_of_cell_points():
    rng = np.random.default_rng(3)
    s = paper_sensors()
    v = np.ones(len(s))
    for n, r_s in ((4, 0.3), (9, 0.15), (5, 10.0)):
        a = rng.random((n, 2))
        cs = cell_stats(s, v, a, r_s, 1.0 / len(s))
        for i, (count, mass, centroid) in enumerate(direct_stats(s, v, a, r_s)):
            assert cs.count[i] == count
            assert cs.mass[i] == pytest.approx(mass, rel=1e-14)
            np.testing.assert_allclose(cs.centroid[i], centroid, rtol=0, atol=1e-13)


def test_single_agent_covering_domain_has_domain_centre():
    s = paper_sensors()
    cs = cell_stats(s, np.full(len(s), 2.5), np.array([[0.1, 0.9]]), 2.0, 1.0 / len(s))
    np.testing.assert_allclose(cs.centroid[0], [0.5, 0.5], atol=1e-14)
    assert cs.count[0] == len(s)
    assert cs.mean_rho[0] == pytest.approx(2.5, rel=1e-14)
    assert cs.p_total[0] == pytest.approx(2.5, rel=1e-13)  # ∫ρ over the unit square


def test_disc_cut_by_bisector_matches_analytic_centroid():
    # Two agents at x = 0.4 and 0.6: V̄_1 is the disc of radius r around (0.4, 0.5) minus the
    # circular segment beyond the bisector x = 0.5 (chord at distance h = 0.1 from the centre).
    r, h = 0.2, 0.1
    seg_area = r * r * math.acos(h / r) - h * math.sqrt(r * r - h * h)
    shift = (2.0 / 3.0) * (r * r - h * h) ** 1.5 / (math.pi * r * r - seg_area)
    m = 400
    s = cell_centres(m)
    a = np.array([[0.4, 0.5], [0.6, 0.5]])
    cs = cell_stats(s, np.ones(len(s)), a, r, 1.0 / m**2)
    np.testing.assert_allclose(cs.centroid[0], [0.4 - shift, 0.5], atol=5e-4)
    np.testing.assert_allclose(cs.centroid[1], [0.6 + shift, 0.5], atol=5e-4)
    # area of V̄_1 = sum of sensor areas = disc minus segment
    assert cs.count[0] / m**2 == pytest.approx(math.pi * r * r - seg_area, rel=5e-3)


def test_nan_readings_are_excluded():
    rng = np.random.default_rng(4)
    s = paper_sensors()
    v = rng.random(len(s))
    bad = rng.random(len(s)) < 0.2
    v_nan = np.where(bad, np.nan, v)
    a = rng.random((6, 2))
    area = 1.0 / len(s)
    with_nan = cell_stats(s, v_nan, a, 0.35, area)
    without = cell_stats(s[~bad], v[~bad], a, 0.35, area)
    for f in ("mass", "p_total", "mean_rho", "count", "centroid"):
        np.testing.assert_array_equal(getattr(with_nan, f), getattr(without, f))
    # relationships between the fields
    np.testing.assert_allclose(with_nan.p_total, with_nan.mass * area, rtol=1e-13)
    np.testing.assert_allclose(with_nan.mean_rho, with_nan.mass / with_nan.count, rtol=1e-15)
    assert all(np.isfinite(getattr(with_nan, f)).all() for f in ("mass", "p_total", "mean_rho", "centroid"))
    for i, (count, mass, _) in enumerate(direct_stats(s, v_nan, a, 0.35)):
        assert with_nan.count[i] == count
        assert with_nan.mass[i] == pytest.approx(mass, rel=1e-13)


def test_total_mass_with_unbounded_radius_is_sum_of_valid_readings():
    rng = np.random.default_rng(5)
    s = paper_sensors()
    v = np.where(rng.random(len(s)) < 0.1, np.nan, rng.random(len(s)))
    cs = cell_stats(s, v, rng.random((7, 2)), math.inf, 1.0)
    assert cs.mass.sum() == pytest.approx(np.nansum(v), rel=1e-13)
    assert cs.count.sum() == np.isfinite(v).sum()


def test_empty_and_zero_mass_cells_hold_position():
    s = paper_sensors()
    v = np.zeros(len(s))
    v[0] = 1.0  # one reading near (1/30, 1/30)
    a = np.array([[0.05, 0.05], [0.9, 0.9], [0.5, 0.5]])
    cs = cell_stats(s, v, a, 0.2, 1.0)
    np.testing.assert_array_equal(cs.centroid[0], s[0])
    np.testing.assert_array_equal(cs.centroid[1:], a[1:])  # zero mass -> p_i itself
    assert cs.count[1] > 0 and cs.mean_rho[1] == 0.0
    # an agent with no sensor within r_s
    cs2 = cell_stats(s, v, np.array([[0.52, 0.52]]), 0.01, 1.0)
    assert cs2.count[0] == 0 and cs2.mean_rho[0] == 0.0
    np.testing.assert_array_equal(cs2.centroid[0], [0.52, 0.52])


def test_sensing_disc_is_inclusive():
    s = np.array([[0.5, 0.75]])  # exactly r_s = 0.25 away
    cs = cell_stats(s, np.array([3.0]), np.array([[0.5, 0.5]]), 0.25, 1.0)
    assert cs.count[0] == 1 and cs.mass[0] == 3.0


def test_cell_stats_rejects_bad_input():
    s = paper_sensors()
    a = np.array([[0.5, 0.5]])
    with pytest.raises(ControlInputError, match="values"):
        cell_stats(s, np.ones(3), a, 0.3, 1.0)
    with pytest.raises(ControlInputError, match="r_s"):
        cell_stats(s, np.ones(len(s)), a, 0.0, 1.0)
    with pytest.raises(ControlInputError, match="sensor_area_m2"):
        cell_stats(s, np.ones(len(s)), a, 0.3, -1.0)


def test_take_selects_rows():
    s = paper_sensors()
    cs = cell_stats(s, np.ones(len(s)), np.random.default_rng(0).random((5, 2)), 0.3, 1.0)
    sub = cs.take([3, 1])
    assert isinstance(sub, CellStats) and len(sub) == 2
    np.testing.assert_array_equal(sub.centroid, cs.centroid[[3, 1]])


# --- locality of the cells: an agent's own row from its own data ----------------------


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 12),
    r_s=st.floats(0.05, 0.5),
    snap=st.booleans(),
)
def test_agent_local_cell_stats_are_bit_identical(seed, n, r_s, snap):
    """An agent holding only the sensors within r_s and the UAVs within 2 r_s (itself first,
    neighbours in any order) computes exactly the row the full problem gives it."""
    rng = np.random.default_rng(seed)
    s = paper_sensors()
    a = rng.random((n, 2))
    if snap:  # positions on a coarse lattice create exact distance ties
        a = np.round(a * 8) / 8
        a = np.unique(a, axis=0)
        n = len(a)
    ids = rng.permutation(100)[:n]
    v = np.where(rng.random(len(s)) < 0.1, np.nan, rng.random(len(s)))
    full = cell_stats(s, v, a, r_s, 1.0 / len(s), ids=ids)
    comm = 2.0 * r_s
    adj = adjacency_from_range(a, comm)
    for i in range(n):
        nb = rng.permutation(np.nonzero(adj[i])[0])
        rows = np.concatenate([[i], nb]).astype(int)
        mine = np.hypot(s[:, 0] - a[i, 0], s[:, 1] - a[i, 1]) <= r_s
        local = cell_stats(s[mine], v[mine], a[rows], r_s, 1.0 / len(s), ids=ids[rows])
        for f in ("mass", "p_total", "mean_rho", "count", "centroid"):
            assert np.array_equal(getattr(local, f)[0], getattr(full, f)[i]), f


# --- adjacency -------------------------------------------------------------------------


def test_adjacency_from_range():
    pos = np.array([[0.0, 0.0], [3.0, 4.0], [10.0, 0.0]])
    adj = adjacency_from_range(pos, 5.0)  # inclusive: |p0 - p1| = 5
    np.testing.assert_array_equal(adj, [[False, True, False], [True, False, False], [False, False, False]])
    full = adjacency_from_range(pos, math.inf)
    np.testing.assert_array_equal(full, ~np.eye(3, dtype=bool))
    rng = np.random.default_rng(0)
    p = rng.random((20, 2))
    a = adjacency_from_range(p, 0.3)
    assert np.array_equal(a, a.T) and not a.diagonal().any()
