"""Sensor mesh of the plume: positions, bilinear sampling, seeded noise, failures."""

from __future__ import annotations

import numpy as np
import pytest

from ground_station.plume import Grid, Sampler, SensorMesh, sample
from sprayswarm.layout import grid_positions


@pytest.fixture(autouse=True)
def strict_numpy():
    with np.errstate(all="raise", under="ignore"):
        yield


def linear_field(g: Grid, a=0.3, b=2.0, c=-0.7):
    X, Y = g.mesh()
    return a + b * X + c * Y


def test_paper_grid_positions():
    p = grid_positions(1.0, 1.0)
    assert p.shape == (29 * 29, 2)
    np.testing.assert_allclose(p[0], [1 / 30, 1 / 30])
    np.testing.assert_allclose(p[-1], [29 / 30, 29 / 30])
    np.testing.assert_allclose(p[1], [2 / 30, 1 / 30])  # east runs fastest
    np.testing.assert_allclose(p[29], [1 / 30, 2 / 30])
    q = grid_positions(300.0, 200.0, nx=5, ny=3)
    np.testing.assert_allclose(np.unique(q[:, 0]), [50, 100, 150, 200, 250])
    np.testing.assert_allclose(np.unique(q[:, 1]), [50, 100, 150])
    with pytest.raises(ValueError, match="nx"):
        grid_positions(1.0, 1.0, nx=0)


def test_bilinear_sampling_of_a_linear_field_is_exact():
    g = Grid(3.0, 2.0, 31, 17)
    rho = linear_field(g)
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(g.xc[0], g.xc[-1], 500), rng.uniform(g.yc[0], g.yc[-1], 500)])
    v = sample(g, rho, pts)
    np.testing.assert_allclose(v, 0.3 + 2.0 * pts[:, 0] - 0.7 * pts[:, 1], rtol=1e-13, atol=1e-13)
    # between a wall and the first centre the value is held (clamped)
    edge = np.array([[0.0, 1.0], [3.0, 1.0], [1.5, 0.0], [-1.0, 5.0]])
    clamped = np.column_stack([np.clip(edge[:, 0], g.xc[0], g.xc[-1]), np.clip(edge[:, 1], g.yc[0], g.yc[-1])])
    np.testing.assert_allclose(sample(g, rho, edge), 0.3 + 2.0 * clamped[:, 0] - 0.7 * clamped[:, 1], rtol=1e-13)
    # at cell centres sampling returns the cell value
    np.testing.assert_allclose(sample(g, rho, [[g.xc[4], g.yc[9]]]), [rho[9, 4]], rtol=1e-14)


def test_sampler_matches_sample_and_reuses_stencil():
    g = Grid(1.0, 1.0, 20, 20)
    pts = grid_positions(1.0, 1.0)
    s = Sampler(g, pts)
    rng = np.random.default_rng(3)
    for _ in range(3):
        rho = rng.random(g.shape)
        np.testing.assert_array_equal(s(rho), sample(g, rho, pts))
    with pytest.raises(ValueError, match=r"expected shape \(ny, nx\)"):
        s(np.zeros((3, 3)))


def test_noise_is_seeded_and_clipped():
    g = Grid(1.0, 1.0, 25, 25)
    mesh = SensorMesh(grid_positions(1.0, 1.0), noise_std=0.05)
    rho = linear_field(g, a=1.0, b=0.0, c=0.0)
    a = mesh.read(g, rho, np.random.default_rng(42))
    b = mesh.read(g, rho, np.random.default_rng(42))
    c = mesh.read(g, rho, np.random.default_rng(43))
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    assert abs(a.mean() - 1.0) < 4 * 0.05 / np.sqrt(a.size)
    assert np.std(a) == pytest.approx(0.05, rel=0.1)
    z = mesh.read(g, g.zeros(), np.random.default_rng(1))
    assert z.min() == 0.0 and z.max() > 0  # negative readings clipped to 0
    assert np.mean(z == 0.0) == pytest.approx(0.5, abs=0.1)
    with pytest.raises(ValueError, match="needs a seeded numpy Generator"):
        mesh.read(g, rho, None)


def test_noise_free_read_is_exact_without_rng():
    g = Grid(1.0, 1.0, 25, 25)
    pos = grid_positions(1.0, 1.0)
    rho = linear_field(g)
    v = SensorMesh(pos).read(g, rho)
    inside = (pos[:, 0] >= g.xc[0]) & (pos[:, 0] <= g.xc[-1]) & (pos[:, 1] >= g.yc[0]) & (pos[:, 1] <= g.yc[-1])
    np.testing.assert_allclose(v[inside], 0.3 + 2.0 * pos[inside, 0] - 0.7 * pos[inside, 1], rtol=1e-13)


@pytest.mark.parametrize("failed", [[0, 5, 840], np.isin(np.arange(841), [0, 5, 840])])
def test_failed_sensors_read_nan(failed):
    g = Grid(1.0, 1.0, 25, 25)
    mesh = SensorMesh(grid_positions(1.0, 1.0), noise_std=0.01, failed=failed)
    v = mesh.read(g, linear_field(g), np.random.default_rng(0))
    assert np.flatnonzero(np.isnan(v)).tolist() == [0, 5, 840]
    assert np.all(np.isfinite(np.delete(v, [0, 5, 840])))


def test_random_failures_helper_and_bad_input():
    m = SensorMesh.random_failures(841, 0.1, np.random.default_rng(5))
    assert m.dtype == bool and m.sum() == 84
    np.testing.assert_array_equal(m, SensorMesh.random_failures(841, 0.1, np.random.default_rng(5)))
    pos = grid_positions(1.0, 1.0, 3, 3)
    with pytest.raises(ValueError, match="failure fraction"):
        SensorMesh.random_failures(10, 1.5, np.random.default_rng(0))
    with pytest.raises(ValueError, match="noise_std"):
        SensorMesh(pos, noise_std=-1.0)
    with pytest.raises(ValueError, match="failed indices"):
        SensorMesh(pos, failed=[9])
    with pytest.raises(ValueError, match="failed mask"):
        SensorMesh(pos, failed=np.zeros(4, bool))
    with pytest.raises(ValueError, match=r"shape \(S, 2\)"):
        SensorMesh(np.zeros((3, 3)))


def test_readings_below_the_detection_limit_or_the_roundoff_floor_read_zero():
    """Every reading is the bare one, or 0 where it is below max(detection_limit,
    roundoff_floor · max ρ); failed sensors stay NaN."""
    g = Grid(1.0, 1.0, 25, 25)
    pos = grid_positions(1.0, 1.0)
    X, Y = g.mesh()
    rho = 50.0 * np.exp(-((X - 0.8) ** 2 + (Y - 0.2) ** 2) / 0.002)  # peak ~50, tail far below 1e-20
    bare = SensorMesh(pos, failed=[3]).read(g, rho)
    for limit, floor in [(0.0, 1e-14), (1e-6, 0.0), (1e-6, 1e-3), (0.0, 0.0)]:
        v = SensorMesh(pos, failed=[3], detection_limit=limit, roundoff_floor=floor).read(g, rho)
        cut = max(limit, floor * rho.max())
        zero = bare < cut
        assert np.isnan(v[3]) and np.isnan(bare[3])
        ok = ~np.isnan(bare)
        assert np.all(v[ok & zero] == 0.0) and np.array_equal(v[ok & ~zero], bare[ok & ~zero])
        if cut > 0:
            assert (ok & zero & (bare > 0)).any()  # the floor had something to cut
    for name in ("detection_limit", "roundoff_floor"):
        for bad in (-1.0, float("nan"), True):
            with pytest.raises(ValueError, match=name):
                SensorMesh(pos, **{name: bad})
