"""Transport solvers of the plume: analytic heat kernel, conservation, DCT == sparse,
wind advection, positivity, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.fft

from ground_station.plume import (
    DctSolver,
    Grid,
    Plume,
    SparseSolver,
    fv_operator,
    laplacian_eigenvalues,
    make_solver,
)
from ground_station.plume.grid import PlumeInputError
from hypothesis import given, settings
from hypothesis import strategies as st

from ground_station.plume.solver import MATRIX_MAX_SIDE, _AxisDct, dct_matrix


@pytest.fixture(autouse=True)
def strict_numpy():
    # Underflow (e.g. far Gaussian tails) is benign; everything else is an error.
    with np.errstate(all="raise", under="ignore"):
        yield


def neumann_gaussian(grid: Grid, x0: float, y0: float, var: float) -> np.ndarray:
    """Unit-mass Gaussian of variance ``var`` per axis, with the mirror images that make it
    the exact solution of the heat equation with zero-flux walls on the rectangle."""
    X, Y = grid.mesh()
    W, H = grid.width_m, grid.height_m

    def axis(z, z0, L):
        out = np.zeros_like(z)
        for m in (-1, 0, 1):
            for c in (z0 + 2 * m * L, -z0 + 2 * m * L):
                out += np.exp(-((z - c) ** 2) / (2 * var))
        return out / math.sqrt(2 * math.pi * var)

    return axis(X, x0, W) * axis(Y, y0, H)


def heat_kernel_error(n: int, dt: float, T: float = 0.5, k: float = 0.01, s0: float = 0.05) -> float:
    g = Grid(1.0, 1.0, n, n)
    rho0 = neumann_gaussian(g, 0.5, 0.5, s0**2)
    p = Plume(g, k, dt, initial=rho0)
    p.advance(T, substeps=round(T / dt))
    exact = neumann_gaussian(g, 0.5, 0.5, s0**2 + 2 * k * T)
    return float(np.max(np.abs(p.rho - exact)) / np.max(exact))


def test_gaussian_heat_kernel_matches_analytic_and_converges():
    # Refine dx and dt together: backward Euler is O(dt) and the FV Laplacian O(dx^2),
    # so the error must fall at each refinement, by ~2x once the O(dt) term dominates.
    errs = [heat_kernel_error(n, dt) for n, dt in ((40, 0.04), (80, 0.02), (160, 0.01))]
    assert errs[0] > errs[1] > errs[2]
    assert errs[1] / errs[2] > 1.6
    # Leading BE error ~ (dt/2)·T·|∂²ρ/∂t²|/ρ_max ≈ dt·T·k²·(…)/σ⁴: about 1 % at dt=0.01.
    assert errs[2] < 0.02


def test_backward_euler_is_first_order_in_time():
    # Same grid, halve dt: the time error halves. The reference is the exact solution of the
    # semi-discrete ODE dρ/dt = Aρ (DCT modes decay as exp(kλt)), so only the time error is left.
    g = Grid(1.0, 1.0, 64, 64)
    k, T = 0.01, 0.4
    rho0 = neumann_gaussian(g, 0.4, 0.6, 0.06**2)
    lam = laplacian_eigenvalues(g.ny, g.dy)[:, None] + laplacian_eigenvalues(g.nx, g.dx)[None, :]
    ref = scipy.fft.idctn(scipy.fft.dctn(rho0, norm="ortho") * np.exp(k * lam * T), norm="ortho")
    errs = []
    for dt in (0.04, 0.02, 0.01):
        s = make_solver(g, k, dt)
        r = rho0
        for _ in range(round(T / dt)):
            r = s.step(r)
        errs.append(np.max(np.abs(r - ref)))
    for a, b in zip(errs, errs[1:]):
        assert 1.7 < a / b < 2.1


def test_dct_basis_diagonalises_fv_laplacian():
    g = Grid(2.0, 1.0, 9, 7)
    A = fv_operator(g, 1.0).toarray()
    lam = laplacian_eigenvalues(g.ny, g.dy)[:, None] + laplacian_eigenvalues(g.nx, g.dx)[None, :]
    for q, p in ((0, 0), (1, 0), (0, 3), (4, 6), (6, 8)):
        e = np.zeros(g.shape)
        e[q, p] = 1.0
        mode = scipy.fft.idctn(e, type=2, norm="ortho")
        np.testing.assert_allclose(A @ mode.ravel(), lam[q, p] * mode.ravel(), atol=1e-10 * abs(lam).max())


@pytest.mark.parametrize("method,wind", [("dct", (0.0, 0.0)), ("sparse", (0.0, 0.0)), ("sparse", (0.3, -0.2))])
def test_mass_conserved_to_roundoff_over_many_steps(method, wind):
    g = Grid(1.0, 2.0, 30, 45)
    rng = np.random.default_rng(1)
    rho = rng.random(g.shape) ** 4
    m0 = g.mass(rho)
    s = make_solver(g, 0.02, 0.05, wind, method=method)
    assert s.method == method
    for _ in range(500):
        rho = s.step(rho)
        assert abs(g.mass(rho) - m0) <= 1e-12 * m0


def test_dct_and_sparse_agree_without_wind():
    g = Grid(3.0, 2.0, 37, 23)
    rng = np.random.default_rng(7)
    r1 = r2 = rng.random(g.shape)
    d = make_solver(g, 0.05, 0.1, method="dct")
    s = make_solver(g, 0.05, 0.1, method="sparse")
    assert isinstance(d, DctSolver) and isinstance(s, SparseSolver)
    for _ in range(20):
        r1, r2 = d.step(r1), s.step(r2)
    assert np.max(np.abs(r1 - r2)) <= 1e-10 * np.max(np.abs(r1))
    assert not np.allclose(r1, rng.random(g.shape))  # the step did something


def test_auto_picks_dct_for_calm_and_sparse_for_wind():
    g = Grid(1.0, 1.0, 8, 8)
    assert make_solver(g, 0.01, 0.1).method == "dct"
    assert make_solver(g, 0.01, 0.1, (0.0, 0.1)).method == "sparse"


@pytest.mark.parametrize("wind", [(0.2, 0.1), (-0.15, 0.25)])
def test_wind_moves_centre_of_mass_at_wind_velocity(wind):
    # Upwind FV + backward Euler: away from walls Σ x (ρ⁺ − ρ) = dt·u·M exactly, and diffusion
    # does not move the centre of mass; so the COM travels at w regardless of dt.
    # The plume stays > 10 σ (physical + numerical spreading) from every wall.
    g = Grid(2.0, 2.0, 160, 160)
    k, T = 0.001, 1.0
    x0, y0 = 1.0 - 0.5 * wind[0] * T, 1.0 - 0.5 * wind[1] * T
    p = Plume(g, k, 0.02, wind_mps=wind, initial=neumann_gaussian(g, x0, y0, 0.03**2))
    X, Y = g.mesh()
    m0 = p.mass()
    p.advance(T, substeps=50)
    m = p.mass()
    com = np.array([np.sum(X * p.rho), np.sum(Y * p.rho)]) * g.cell_area_m2 / m
    np.testing.assert_allclose(com, [x0 + wind[0] * T, y0 + wind[1] * T], atol=1e-9)
    assert abs(m - m0) <= 1e-12 * m0
    assert p.rho.min() >= 0.0
    # it spread (numerical + physical diffusion) but did not blow up
    assert p.rho.max() < neumann_gaussian(g, x0, y0, 0.03**2).max()


def test_implicit_matrix_is_m_matrix_and_preserves_positivity():
    g = Grid(1.0, 1.0, 12, 10)
    A = fv_operator(g, 0.01, (1.5, -0.7))
    np.testing.assert_allclose(np.asarray(A.sum(axis=0)).ravel(), 0.0, atol=1e-12)
    M = (np.eye(g.nx * g.ny) - 10.0 * A.toarray())
    off = M - np.diag(np.diag(M))
    assert np.all(np.diag(M) > 0) and np.all(off <= 0)
    # a spike advected hard with a huge dt stays non-negative
    rho = g.zeros()
    rho[5, 0] = 1.0
    out = make_solver(g, 0.01, 10.0, (1.5, -0.7)).step(rho)
    assert out.min() >= -1e-15


def test_plume_reuses_solver_for_same_dt_and_rebuilds_on_change():
    g = Grid(1.0, 1.0, 16, 16)
    p = Plume(g, 0.01, 0.01)
    s = p.solver_for(0.01)
    p.advance(0.1, substeps=10)
    assert p.solver_for(0.1 / 10) is s
    p.advance(0.05, substeps=2)
    s2 = p.solver_for(0.025)
    assert s2 is not s and s2.dt == pytest.approx(0.025)
    assert p.t == pytest.approx(0.15)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(k=-0.1), r"k \(diffusivity"),
        (dict(k=float("nan")), r"k \(diffusivity"),
        (dict(dt=0.0), r"dt \(time step"),
        (dict(dt=-1.0), r"dt \(time step"),
        (dict(dt=float("inf")), r"dt \(time step"),
        (dict(wind_mps=(float("nan"), 0.0)), r"wind_mps\[0\]"),
        (dict(wind_mps=(1.0,)), r"wind_mps: expected"),
        (dict(method="fft"), r"method: expected one of"),
        (dict(method="dct", wind_mps=(0.1, 0.0)), r"needs zero wind"),
    ],
)
def test_bad_input_is_rejected_with_clear_message(kwargs, match):
    args = dict(k=0.01, dt=0.1, wind_mps=(0.0, 0.0), method="auto") | kwargs
    with pytest.raises(ValueError, match=match):
        make_solver(Grid(1.0, 1.0, 4, 4), **args)


def test_bad_grid_and_field_shape_are_rejected():
    with pytest.raises(ValueError, match="Grid.width_m"):
        Grid(0.0, 1.0, 4, 4)
    with pytest.raises(ValueError, match="Grid.nx"):
        Grid(1.0, 1.0, 0, 4)
    with pytest.raises(TypeError, match="Grid.ny"):
        Grid(1.0, 1.0, 4, 2.5)
    s = make_solver(Grid(1.0, 1.0, 4, 5), 0.01, 0.1)
    with pytest.raises(ValueError, match=r"expected shape \(ny, nx\) = \(5, 4\)"):
        s.step(np.zeros((4, 5)))


def test_exact_dct_step_is_the_matrix_exponential_conservative_and_positive():
    """'dct-exact' multiplies each DCT mode by exp(dt·k·λ): it equals expm(dt·A) of the
    finite-volume operator, keeps mass to roundoff and keeps a spike non-negative."""
    from scipy.linalg import expm

    from ground_station.plume import Grid, fv_operator, make_solver

    g = Grid(1.0, 0.8, 7, 5)
    k, dt = 0.05, 0.3
    A = fv_operator(g, k, (0.0, 0.0)).toarray()
    rho = np.random.default_rng(3).uniform(0, 1, g.shape)
    exact = (expm(dt * A) @ rho.ravel()).reshape(g.shape)
    solver = make_solver(g, k, dt, method="dct-exact")
    out = solver.step(rho)
    np.testing.assert_allclose(out, exact, rtol=1e-12, atol=1e-14)
    assert abs(out.sum() - rho.sum()) <= 1e-13 * rho.sum()
    spike = np.zeros(g.shape)
    spike[2, 3] = 1.0
    assert solver.step(spike).min() >= -1e-15
    # two half steps equal one full step (no time-stepping error at all)
    half = make_solver(g, k, dt / 2, method="dct-exact")
    np.testing.assert_allclose(half.step(half.step(rho)), out, rtol=1e-12, atol=1e-14)


def _fresh_python(code: str, cwd):
    """Run ``code`` in a fresh interpreter (nothing imported yet); it must exit 0."""
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=cwd)
    assert r.returncode == 0, r.stderr
    return r


def test_scipy_fft_is_imported_only_by_a_dct_solver_on_a_large_grid(tmp_path):
    """scipy.fft costs about a quarter of a second to import. In a fresh interpreter the run's
    modules leave it unloaded; a DCT solver on the paper's 100² grid steps without it (dense DCT
    matrices), and one above MATRIX_MAX_SIDE cells a side loads it when it is made, after `run`
    has started its children."""
    code = ("import sys\n"
            "import ground_station.mission_run, ground_station.outputs, ground_station.cli\n"
            "print('scipy.fft' in sys.modules)\n"
            "import numpy as np\n"
            "from ground_station.plume import Grid, DctSolver\n"
            "from ground_station.plume.solver import MATRIX_MAX_SIDE\n"
            "for n in (100, MATRIX_MAX_SIDE + 1):\n"
            "    for exact in (False, True):\n"
            "        s = DctSolver(Grid(nx=n, ny=n, width_m=1.0, height_m=1.0), 0.01, 0.1, exact=exact)\n"
            "        with s.single_threaded():\n"
            "            rho = s.step(np.ones((n, n)))\n"
            "        print(n, s.transform, 'scipy.fft' in sys.modules, round(float(rho.sum()), 6))\n")
    r = _fresh_python(code, tmp_path)
    big = MATRIX_MAX_SIDE + 1
    assert r.stdout.splitlines() == ["False", "100 matrix False 10000.0", "100 matrix False 10000.0",
                                     f"{big} fft True {float(big * big)}", f"{big} fft True {float(big * big)}"], r.stdout


@pytest.mark.parametrize("shape", [(100, 100), (23, 37), (8, 8), (64, 128), (24, 37), (37, 24), (2, 3)])
@pytest.mark.parametrize("exact", [False, True])
def test_matrix_and_fft_transforms_agree_to_roundoff(shape, exact):
    """The dense DCT matrices and scipy.fft make the same step: 200 steps of a rough field on
    square and oblong grids agree to 1e-12 of its peak, and both keep the mass."""
    ny, nx = shape
    g = Grid(1.5, 0.7, nx, ny)
    rho0 = np.random.default_rng(11).random(g.shape) ** 6
    a = DctSolver(g, 0.02, 0.05, exact=exact, transform="matrix")
    b = DctSolver(g, 0.02, 0.05, exact=exact, transform="fft")
    assert (a.transform, b.transform) == ("matrix", "fft")
    ra = rb = rho0
    with a.single_threaded():
        for _ in range(200):
            ra, rb = a.step(ra), b.step(rb)
    assert np.max(np.abs(ra - rb)) <= 1e-12 * np.max(rho0)
    assert abs(g.mass(ra) - g.mass(rho0)) <= 1e-12 * g.mass(rho0)
    assert not np.allclose(ra, rho0)  # the steps did something
    with pytest.raises(PlumeInputError, match="transform"):
        DctSolver(g, 0.02, 0.05, transform="fftw")


def test_the_matrix_transform_steps_on_one_blas_thread_and_restores_the_setting():
    """Within single_threaded() BLAS runs on one thread; after it, on what it ran on before."""
    from threadpoolctl import threadpool_info

    def blas_threads():
        return sorted({i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"})

    before = blas_threads()
    s = DctSolver(Grid(1.0, 1.0, 16, 16), 0.01, 0.1)
    assert s.transform == "matrix"
    with s.single_threaded():
        inside = blas_threads()
        s.step(np.ones((16, 16)))
    assert inside == [1] and blas_threads() == before


def test_without_threadpoolctl_the_plume_steps_on_blas_default_threads(tmp_path):
    """A base install has no threadpoolctl: the matrix transform still steps (same results),
    with one warning that says what to install."""
    code = ("import sys\n"
            "sys.modules['threadpoolctl'] = None  # import threadpoolctl now raises ImportError\n"
            "import numpy as np\n"
            "from ground_station.plume import Grid, DctSolver\n"
            "s = DctSolver(Grid(nx=16, ny=16, width_m=1.0, height_m=1.0), 0.01, 0.1)\n"
            "for _ in range(2):\n"
            "    with s.single_threaded():\n"
            "        rho = s.step(np.ones((16, 16)))\n"
            "print(s.transform, round(float(rho.sum()), 9))\n")
    r = _fresh_python(code, tmp_path)
    assert r.stdout.split() == ["matrix", "256.0"], r.stdout
    assert r.stderr.count("threadpoolctl is not installed") == 1, r.stderr


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 40), m=st.integers(1, 7), seed=st.integers(0, 2**32 - 1))
def test_the_split_axis_transform_is_the_dct_along_either_axis(n, m, seed):
    """The even/odd split of an axis of even length (and the plain matrix of an odd one) is
    ``C @ x`` with the modes in its :attr:`order`, along axis 0 and along axis 1, and its
    inverse gives the field back, to roundoff, for any field."""
    x = np.random.default_rng(seed).normal(size=(n, m))
    ax = _AxisDct(n)
    assert ax.split == (n % 2 == 0)
    assert sorted(ax.order.tolist()) == list(range(n))
    want = (dct_matrix(n) @ x)[ax.order]
    tol = 1e-13 * max(1.0, float(np.abs(x).max())) * n
    got0 = ax.forward0(x, out=np.empty((n, m)))
    got1 = ax.forward1(np.ascontiguousarray(x.T), out=np.empty((m, n)))
    assert np.max(np.abs(got0 - want)) <= tol
    assert np.max(np.abs(got1 - want.T)) <= tol
    assert np.max(np.abs(ax.inverse0(got0, out=np.empty((n, m))) - x)) <= tol
    assert np.max(np.abs(ax.inverse1(got1, out=np.empty((m, n))) - x.T)) <= tol


def test_a_step_leaves_its_input_alone_and_returns_a_fresh_field():
    """The split transform works in scratch arrays the solver keeps: a step must neither
    change the field it is given nor hand back one that the next step overwrites."""
    g = Grid(1.0, 1.0, 20, 20)
    s = DctSolver(g, 0.02, 0.05, transform="matrix")
    rho0 = np.random.default_rng(3).random(g.shape)
    keep = rho0.copy()
    r1 = s.step(rho0)
    r1_copy = r1.copy()
    r2 = s.step(r1)
    assert np.array_equal(rho0, keep)
    assert np.array_equal(r1, r1_copy)
    assert r2 is not r1 and r1.flags.c_contiguous and r1.flags.writeable
