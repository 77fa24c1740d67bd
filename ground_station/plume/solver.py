"""Implicit transport step for the plume PDE (paper eq. 2.1 without the source terms).

One step of backward Euler for ``∂ρ/∂t = k∇²ρ − w·∇ρ`` on a :class:`~.grid.Grid` with
zero-flux walls (``∂ρ/∂n = 0`` and no advective flux through the boundary):

    (I − dt·A) ρ_{n+1} = ρ_n

``A`` is the finite-volume operator: the 5-point Laplacian with Neumann walls plus
first-order upwind advection for a uniform wind. Every column of ``A`` sums to zero, so
the step conserves mass; ``I − dt·A`` is an M-matrix, so it keeps ρ ≥ 0 and is stable for
every ``dt``.

Two solvers share the ``.step(rho) -> rho`` interface:

* :class:`DctSolver` (``method="dct"``, no wind): the orthonormal DCT-II diagonalises the
  Neumann Laplacian exactly, with eigenvalues
  ``λ_pq = −(4/dx²) sin²(πp/(2nx)) − (4/dy²) sin²(πq/(2ny))``; a step is a forward DCT, a
  division by ``1 − dt·k·λ_pq`` and an inverse DCT. O(N log N) with ``scipy.fft``; on grids of
  up to :data:`MATRIX_MAX_SIDE` cells a side the transforms are products with the dense DCT
  matrices instead (BLAS), about as fast there and without ``scipy.fft``'s import. Along a side of
  even length they use the DCT's symmetry (:class:`_AxisDct`): half the multiplications.
* :class:`SparseSolver` (``method="sparse"``, any wind): ``I − dt·A`` is factorised once with
  SuperLU (:func:`scipy.sparse.linalg.splu`); a step is one triangular solve pair.

:func:`make_solver` validates the input and picks one (``"auto"``: DCT when the wind is zero).
"""

from __future__ import annotations

import contextlib
import logging
import math
import os

import numpy as np

# scipy.fft and scipy.sparse (with its linalg) are imported by the solver that needs them, not
# with this module. scipy.fft costs about a quarter of a second (it pulls in scipy.special and
# scipy's array-API layer): grids of up to MATRIX_MAX_SIDE a side never import it, and on larger
# ones it is made with the plume, after `run` has started its children, so that the quarter
# second overlaps their start-up instead of coming before it. A windless mission never needs
# scipy.sparse, whose import is about a tenth of a `sim`

from .grid import Grid, PlumeInputError

__all__ = [
    "MATRIX_MAX_SIDE",
    "DctSolver",
    "SparseSolver",
    "make_solver",
    "fv_operator",
    "laplacian_eigenvalues",
    "METHODS",
]

log = logging.getLogger(__name__)

METHODS = ("auto", "dct", "dct-exact", "sparse")

_PARALLEL_MIN_CELLS = 300 * 300
"""Below this many cells the threaded FFT is slower than the single-threaded one."""


MATRIX_MAX_SIDE = 128
"""Up to this many cells on each side, :class:`DctSolver` transforms with dense DCT matrices.

Measured on the 2-core machine of the README (*The plume solver*), the forward and
inverse transform with a division between cost, against ``scipy.fft.dctn``/``idctn``: 39 against
59 µs at 50², 170 against 149 µs at 100², 254 against 232 µs at 128², and 1,250 against 500 µs
at 200² (the matrix products grow as n³), with the full matrices; the even/odd split
(:class:`_AxisDct`) cut the matrices' step by about a quarter (on the AVX-512 machine that
followed, 150–222 against 197–269 µs at 100², where its ``scipy.fft`` takes 108–197 µs: README
*The plume solver*). The matrices spare ``scipy.fft``'s import (a quarter of a second: it pulls
in scipy.special), which is a sixth of a paper case's ``sim`` end to end, more than the steps
could save. The exact propagator is separable, so there it is two products in all
(``M_y ρ M_xᵀ``)."""


_blas = None  # the ThreadpoolController, made on first use (it lists the loaded BLAS libraries: ~5 ms)


def one_blas_thread():
    """A context in which BLAS runs on one thread (``threadpoolctl``), restoring its setting after.

    Our processes run in parallel with each other (a `sim` beside its figure renderers, `run`'s
    ground station beside the agents and autopilots, one sweep mission per worker), and OpenBLAS
    threads that spin while another process holds the core are slower than one thread: `sim` of a
    paper case took 1.5-2.3 s end to end with OpenBLAS's two threads against 1.0-1.7 s with one
    (interleaved, docs/benchmark-log.md). Entering it costs about 40 µs, so it wraps a whole
    :meth:`~ground_station.plume.model.Plume.advance`, not each step."""
    global _blas
    if _blas is None:
        try:
            from threadpoolctl import ThreadpoolController
        except ImportError:  # a base install (no [ground]): the same results, only slower beside other work
            log.warning("threadpoolctl is not installed: the plume's BLAS runs on its default threads "
                        "(pip install 'sprayswarm[ground]')")
            _blas = False
        else:
            _blas = ThreadpoolController()
    return _blas.limit(limits=1, user_api="blas") if _blas else contextlib.nullcontext()


def dct_matrix(n: int) -> np.ndarray:
    """The orthonormal DCT-II matrix ``C`` (``n × n``): ``C @ x`` is
    ``scipy.fft.dct(x, type=2, norm="ortho")``, and ``C.T`` is its inverse."""
    p = np.arange(n)[:, None]
    i = np.arange(n)[None, :]
    c = np.sqrt(2.0 / n) * np.cos(np.pi * p * (2 * i + 1) / (2 * n))
    c[0] /= math.sqrt(2.0)
    return c


class _AxisDct:
    """The orthonormal DCT-II along one axis of a field, as products with dense matrices.

    On an axis of even length ``n = 2h`` it uses the DCT's symmetry,
    ``C[p, n−1−i] = (−1)^p C[p, i]``: the even modes are the ``h × h`` block ``E = C[0::2, :h]``
    applied to ``x[:h] + x[n−1:h−1:−1]``, the odd ones ``O = C[1::2, :h]`` applied to
    ``x[:h] − x[n−1:h−1:−1]``, and the inverse puts the halves back the same way. That is half
    the multiplications of ``C @ x``, and the same transform to roundoff. The spectrum comes
    in the order :attr:`order` (even modes first, then odd ones); :class:`DctSolver` orders its
    divisors so. An axis of odd length uses ``C`` itself (:attr:`order` is then ``0..n−1``).

    The halves go through scratch arrays this object keeps (a fresh temporary for each cost
    a fifth of the step), so one instance transforms one field at a time: a solver belongs to
    one :class:`~.model.Plume`, which steps on one thread."""

    def __init__(self, n: int) -> None:
        c = dct_matrix(n)
        self.n = n
        self.split = n % 2 == 0
        self._scratch: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        if self.split:
            h = self.h = n // 2
            self.order = np.r_[0:n:2, 1:n:2]
            self.e, self.o = np.ascontiguousarray(c[0::2, :h]), np.ascontiguousarray(c[1::2, :h])
            self.et, self.ot = np.ascontiguousarray(self.e.T), np.ascontiguousarray(self.o.T)
        else:
            self.order = np.arange(n)
            self.c, self.ct = c, np.ascontiguousarray(c.T)

    def _pair(self, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        pair = self._scratch.get(shape)
        if pair is None:
            pair = self._scratch[shape] = (np.empty(shape), np.empty(shape))
        return pair

    # along axis 0 (the rows of an (n, m) field)
    def forward0(self, x: np.ndarray, out: np.ndarray) -> np.ndarray:
        if not self.split:
            return np.matmul(self.c, x, out=out)
        h, n = self.h, self.n
        top, bottom = x[:h], x[n - 1:h - 1:-1]
        plus, minus = self._pair((h, x.shape[1]))
        np.add(top, bottom, out=plus)
        np.subtract(top, bottom, out=minus)
        np.matmul(self.e, plus, out=out[:h])
        np.matmul(self.o, minus, out=out[h:])
        return out

    def inverse0(self, c: np.ndarray, out: np.ndarray) -> np.ndarray:
        if not self.split:
            return np.matmul(self.ct, c, out=out)
        h, n = self.h, self.n
        even, odd = self._pair((h, c.shape[1]))
        np.matmul(self.et, c[:h], out=even)
        np.matmul(self.ot, c[h:], out=odd)
        np.add(even, odd, out=out[:h])
        np.subtract(even, odd, out=out[n - 1:h - 1:-1])
        return out

    # along axis 1 (the columns of an (m, n) field)
    def forward1(self, x: np.ndarray, out: np.ndarray) -> np.ndarray:
        if not self.split:
            return np.matmul(x, self.ct, out=out)
        h, n = self.h, self.n
        left, right = x[:, :h], x[:, n - 1:h - 1:-1]
        plus, minus = self._pair((x.shape[0], h))
        np.add(left, right, out=plus)
        np.subtract(left, right, out=minus)
        np.matmul(plus, self.et, out=out[:, :h])
        np.matmul(minus, self.ot, out=out[:, h:])
        return out

    def inverse1(self, c: np.ndarray, out: np.ndarray) -> np.ndarray:
        if not self.split:
            return np.matmul(c, self.c, out=out)
        h, n = self.h, self.n
        even, odd = self._pair((c.shape[0], h))
        np.matmul(c[:, :h], self.e, out=even)
        np.matmul(c[:, h:], self.o, out=odd)
        np.add(even, odd, out=out[:, :h])
        np.subtract(even, odd, out=out[:, n - 1:h - 1:-1])
        return out


def _finite_number(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise PlumeInputError(f"{name}: expected a finite number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise PlumeInputError(f"{name}: expected a finite number, got {value!r}")
    return v


def _validate(grid: Grid, k: float, dt: float, wind_mps) -> tuple[float, float, tuple[float, float]]:
    if not isinstance(grid, Grid):
        raise TypeError(f"grid: expected a plume Grid, got {type(grid).__name__}")
    k = _finite_number("k (diffusivity, m^2/s)", k)
    if k < 0:
        raise PlumeInputError(f"k (diffusivity, m^2/s): expected a finite number >= 0, got {k!r}")
    dt = _finite_number("dt (time step, s)", dt)
    if dt <= 0:
        raise PlumeInputError(f"dt (time step, s): expected a finite number > 0, got {dt!r}")
    try:
        w = tuple(wind_mps)
    except TypeError:
        raise PlumeInputError(f"wind_mps: expected (east_mps, north_mps), got {wind_mps!r}") from None
    if len(w) != 2:
        raise PlumeInputError(f"wind_mps: expected (east_mps, north_mps), got {wind_mps!r}")
    wind = (_finite_number("wind_mps[0] (east, m/s)", w[0]), _finite_number("wind_mps[1] (north, m/s)", w[1]))
    return k, dt, wind


def laplacian_eigenvalues(n: int, h: float) -> np.ndarray:
    """Eigenvalues ``−(4/h²) sin²(πp/(2n))``, ``p = 0..n−1``, of the 1-D Neumann FV Laplacian
    (cell size ``h`` metres); the DCT-II basis vectors are its eigenvectors."""
    p = np.arange(n)
    return -(4.0 / h**2) * np.sin(np.pi * p / (2 * n)) ** 2


def fv_operator(grid: Grid, k: float, wind_mps=(0.0, 0.0)) -> "scipy.sparse.csr_matrix":
    """Finite-volume operator ``A`` (1/s) of ``k∇²ρ − w·∇ρ`` with zero-flux walls.

    Unknowns are ``rho.ravel()`` of a ``(ny, nx)`` field (index ``j*nx + i``). Diffusion is
    the 5-point stencil; advection is first-order upwind with a uniform wind
    ``(east_mps, north_mps)``. Only interior faces carry flux, so each column sums to zero.
    """
    import scipy.sparse as sp

    k, _, (u, v) = _validate(grid, k, 1.0, wind_mps)
    nx, ny = grid.nx, grid.ny
    idx = np.arange(nx * ny).reshape(ny, nx)
    rows: list[np.ndarray] = []
    cols: list[np.ndarray] = []
    vals: list[np.ndarray] = []

    def face(a: np.ndarray, b: np.ndarray, diff: float, vel: float, h: float) -> None:
        # Faces between cells a (west/south) and b (east/north).
        a = a.ravel()
        b = b.ravel()
        if a.size == 0:
            return
        # d rho_a/dt gets (-ca) rho_a + cb rho_b; d rho_b/dt the opposite.
        ca = diff + max(vel, 0.0) / h  # outflow from a through the face
        cb = diff + max(-vel, 0.0) / h  # outflow from b through the face
        one = np.ones(a.size)
        for r, c, val in ((a, a, -ca), (b, a, ca), (b, b, -cb), (a, b, cb)):
            if val != 0.0:
                rows.append(r)
                cols.append(c)
                vals.append(val * one)

    face(idx[:, :-1], idx[:, 1:], k / grid.dx**2, u, grid.dx)
    face(idx[:-1, :], idx[1:, :], k / grid.dy**2, v, grid.dy)
    n = nx * ny
    if not rows:
        return sp.csr_matrix((n, n))
    A = sp.coo_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
    )
    return A.tocsr()


class DctSolver:
    """Diffusion step via the DCT-II (no wind). ``step(rho) -> rho``.

    ``exact=False``: backward Euler, each mode divided by ``1 − dt·k·λ``.
    ``exact=True``: the exact propagator of the semi-discrete equation, each mode multiplied
    by ``exp(dt·k·λ)`` — no time-stepping error at all, for the same cost. It is conservative
    (the (0, 0) mode is multiplied by exactly 1) and positivity preserving (the exponential of
    the finite-volume Laplacian, a Metzler matrix, is entrywise non-negative).

    ``transform``: ``"matrix"`` (dense DCT matrices, BLAS), ``"fft"`` (``scipy.fft``) or
    ``"auto"`` (matrices up to :data:`MATRIX_MAX_SIDE` cells a side). The two agree to
    roundoff (about 1e-13 of the field's largest value after 100 steps)."""

    method = "dct"

    def __init__(self, grid: Grid, k: float, dt: float, workers: int | None = None, exact: bool = False,
                 transform: str = "auto") -> None:
        k, dt, _ = _validate(grid, k, dt, (0.0, 0.0))
        self.grid, self.k, self.dt, self.wind_mps = grid, k, dt, (0.0, 0.0)
        self.exact = bool(exact)
        if self.exact:
            self.method = "dct-exact"
        lam = laplacian_eigenvalues(grid.ny, grid.dy)[:, None] + laplacian_eigenvalues(grid.nx, grid.dx)[None, :]
        # backward Euler: >= 1; exact: 1/exp(dt k λ) >= 1; the (0, 0) mode (the mass) is exactly 1.
        # On fine grids the fastest exact modes overflow to inf: dividing by it gives 0, their
        # exact decay to double precision, so the overflow is expected, not an error
        with np.errstate(over="ignore"):
            self._denom = np.exp(-dt * k * lam) if self.exact else 1.0 - dt * k * lam
        if transform not in ("auto", "matrix", "fft"):
            raise PlumeInputError(f"transform: expected 'auto', 'matrix' or 'fft', got {transform!r}")
        if transform == "auto":
            transform = "matrix" if max(grid.nx, grid.ny) <= MATRIX_MAX_SIDE else "fft"
        self.transform = transform
        if workers is None:
            workers = min(2, os.cpu_count() or 1) if grid.nx * grid.ny >= _PARALLEL_MIN_CELLS else 1
        self.workers = int(workers)
        if transform == "matrix":
            if self.exact:  # exp(dt k (λ_y + λ_x)) = exp(dt k λ_y) exp(dt k λ_x): one matrix a side
                cy, cx = dct_matrix(grid.ny), dct_matrix(grid.nx)
                with np.errstate(over="ignore"):
                    ey = 1.0 / np.exp(-dt * k * laplacian_eigenvalues(grid.ny, grid.dy))
                    ex = 1.0 / np.exp(-dt * k * laplacian_eigenvalues(grid.nx, grid.dx))
                self._my = np.ascontiguousarray(cy.T @ (ey[:, None] * cy))
                self._mxt = np.ascontiguousarray((cx.T @ (ex[:, None] * cx)).T)
            else:  # backward Euler: the divisors in the split transforms' mode order
                self._ay, self._ax = _AxisDct(grid.ny), _AxisDct(grid.nx)
                self._denom_split = np.ascontiguousarray(self._denom[self._ay.order][:, self._ax.order])
                self._work_a, self._work_b = np.empty(grid.shape), np.empty(grid.shape)  # (see _AxisDct)
        else:
            import scipy.fft  # (see the imports at the top)

            self._dctn, self._idctn = scipy.fft.dctn, scipy.fft.idctn

    def single_threaded(self):
        """The context to step in (:func:`one_blas_thread` for the matrix transform)."""
        return one_blas_thread() if self.transform == "matrix" else contextlib.nullcontext()

    def step(self, rho: np.ndarray) -> np.ndarray:
        """One step of ``dt`` seconds; returns a new ``(ny, nx)`` array."""
        rho = self.grid.check_field(rho)
        if self.transform == "matrix":
            if self.exact:
                return self._my @ rho @ self._mxt
            ay, ax, a, b = self._ay, self._ax, self._work_a, self._work_b
            ax.forward1(ay.forward0(rho, out=a), out=b)
            b /= self._denom_split
            return ax.inverse1(ay.inverse0(b, out=a), out=np.empty(self.grid.shape))
        c = self._dctn(rho, type=2, norm="ortho", workers=self.workers)
        c /= self._denom
        return self._idctn(c, type=2, norm="ortho", workers=self.workers, overwrite_x=True)


class SparseSolver:
    """Backward-Euler step of diffusion plus upwind advection, ``I − dt·A`` factorised once
    with SuperLU. ``step(rho) -> rho``."""

    method = "sparse"

    def __init__(self, grid: Grid, k: float, dt: float, wind_mps=(0.0, 0.0)) -> None:
        k, dt, wind = _validate(grid, k, dt, wind_mps)
        self.grid, self.k, self.dt, self.wind_mps = grid, k, dt, wind
        self.operator = fv_operator(grid, k, wind)
        import scipy.sparse as sp
        import scipy.sparse.linalg as spla

        n = grid.nx * grid.ny
        M = (sp.identity(n, format="csc") - dt * self.operator).tocsc()
        self._lu = spla.splu(M)
        log.debug("factorised %d x %d implicit operator (nnz L+U = %d)", n, n, self._lu.L.nnz + self._lu.U.nnz)

    def single_threaded(self):
        """The context to step in (none: SuperLU's triangular solves do not use BLAS threads)."""
        return contextlib.nullcontext()

    def step(self, rho: np.ndarray) -> np.ndarray:
        """One backward-Euler step of ``dt`` seconds; returns a new ``(ny, nx)`` array."""
        rho = self.grid.check_field(rho)
        return self._lu.solve(np.ascontiguousarray(rho).ravel()).reshape(self.grid.shape)


def make_solver(
    grid: Grid,
    k: float,
    dt: float,
    wind_mps=(0.0, 0.0),
    method: str = "auto",
    workers: int | None = None,
) -> DctSolver | SparseSolver:
    """Build the implicit step for diffusivity ``k`` (m²/s, the paper's k), time step ``dt``
    (s) and uniform wind ``wind_mps = (east, north)`` (m/s).

    ``method``: ``"dct"`` (fast, requires zero wind), ``"sparse"`` (general) or ``"auto"``
    (DCT when the wind is zero, else sparse). Raises PlumeInputError (a ValueError) on bad input.
    """
    k, dt, wind = _validate(grid, k, dt, wind_mps)
    if method not in METHODS:
        raise PlumeInputError(f"method: expected one of {METHODS}, got {method!r}")
    calm = wind == (0.0, 0.0)
    if method == "dct" and not calm:
        raise PlumeInputError(
            f"method='dct' needs zero wind (the DCT does not diagonalise advection), got wind_mps={wind}; use 'sparse' or 'auto'"
        )
    if method == "dct-exact":
        if not calm:
            raise PlumeInputError(f"method='dct-exact' needs zero wind, got wind_mps={wind}; use 'sparse' or 'auto'")
        return DctSolver(grid, k, dt, workers=workers, exact=True)
    if method == "dct" or (method == "auto" and calm):
        return DctSolver(grid, k, dt, workers=workers)
    return SparseSolver(grid, k, dt, wind)
