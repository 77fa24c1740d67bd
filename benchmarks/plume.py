"""Plume solver speed: wall seconds per simulated second, beside py-pde at matched accuracy.

Problem (the paper's setting): pure diffusion, ``k = 0.01`` m²/s on the unit square with
zero-flux walls, initial Gaussian of standard deviation 0.05 at the centre, ``T = 0.5`` s.
The *fine reference* is the analytic solution (a Gaussian of variance ``s0² + 2kT`` plus
its mirror images, exact for zero-flux walls); the error is ``max|ρ − ρ_ref| / max ρ_ref``
at ``T`` on the cell centres. Both codes use the same cell-centred grid, the same 5-point
Neumann Laplacian and the same initial samples, so they share the spatial error and differ
only in time stepping.

Matching accuracy. py-pde's only practical solver for this stiff problem is its explicit
Euler (numba backend): its implicit solver is a fixed-point iteration that converges only
below the same step limit. So py-pde runs at its largest stable step
``dt = 0.95·dx²/(4k)`` (rounded so ``T/dt`` is whole); it cannot get cheaper. Two rows per grid:

* ``target=ours@paper-dt``: ours at the paper's sub-step ``dt = 0.01`` s; py-pde at its
  stable step, which is at least as accurate (its error is shown; if it were less accurate
  its step would be halved until it is not).
* ``target=py-pde``: ours at the largest ``dt = 0.01/2^m`` (m ≤ 7) whose error is within
  10 % of py-pde's error; if none is, the smallest is shown and the note says so.

Timing: the median over 3 repeats of a block of steps (compilation and factorisation
excluded), divided by ``dt``. At 1001² py-pde's per-step time is measured on a short block
and scaled to one simulated second (marked "extrapolated"; its error is not measured
there). A row compares the DCT and the SuperLU (``splu``) step at 1001², and two rows
time our DCT step on FFT-friendly sizes (200², 1000²) for contrast.
Targets (reported, not asserted): ≥ 10× faster than py-pde at 201², faster than real
time at 1001² with ``dt = 0.01`` s.
"""

from __future__ import annotations

import logging
import math
import statistics
import time
import warnings

import numpy as np

from ground_station.plume import Grid, make_solver

__all__ = ["rows"]

log = logging.getLogger(__name__)

K = 0.01
T = 0.5
S0 = 0.05
PAPER_DT = 0.01
GRIDS = (51, 101, 201, 1001)
REPEATS = 3


def _gauss_images(z: np.ndarray, z0: float, var: float, L: float = 1.0) -> np.ndarray:
    out = np.zeros_like(z)
    for m in (-1, 0, 1):
        for c in (z0 + 2 * m * L, -z0 + 2 * m * L):
            out += np.exp(-((z - c) ** 2) / (2 * var))
    return out / math.sqrt(2 * math.pi * var)


def _initial_and_reference(g: Grid) -> tuple[np.ndarray, np.ndarray]:
    X, Y = g.mesh()
    with np.errstate(under="ignore"):
        rho0 = _gauss_images(X, 0.5, S0**2) * _gauss_images(Y, 0.5, S0**2)
        v = S0**2 + 2 * K * T
        ref = _gauss_images(X, 0.5, v) * _gauss_images(Y, 0.5, v)
    return rho0, ref


def _err(rho: np.ndarray, ref: np.ndarray) -> float:
    return float(np.max(np.abs(rho - ref)) / np.max(ref))


def _median_time(fn, repeats: int = REPEATS) -> float:
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


class _Ours:
    def __init__(self, g: Grid, dt: float, method: str = "dct") -> None:
        self.g, self.dt = g, dt
        t0 = time.perf_counter()
        self.solver = make_solver(g, K, dt, method=method)
        self.build_s = time.perf_counter() - t0

    def run(self, rho: np.ndarray, steps: int) -> np.ndarray:
        with self.solver.single_threaded():  # as the plume steps it
            for _ in range(steps):
                rho = self.solver.step(rho)
        return rho

    def step_time(self, rho: np.ndarray, steps: int) -> float:
        self.run(rho, 1)
        return _median_time(lambda: self.run(rho, steps)) / steps


class _PyPde:
    def __init__(self, n: int, dt: float, backend: str = "numba") -> None:
        import pde  # optional: the "bench" extra

        self.grid = pde.CartesianGrid([[0.0, 1.0], [0.0, 1.0]], [n, n])
        eq = pde.DiffusionPDE(diffusivity=K, bc={"derivative": 0})
        solver_cls = getattr(pde, "EulerSolver", None) or pde.ExplicitSolver
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.solver = solver_cls(eq, backend=backend, adaptive=False)
        self.dt = dt
        self.pde = pde
        self._stepper = None

    def field(self, rho_yx: np.ndarray):
        return self.pde.ScalarField(self.grid, np.ascontiguousarray(rho_yx.T))  # py-pde: axis 0 = x

    def run(self, rho_yx: np.ndarray, steps: int) -> np.ndarray:
        state = self.field(rho_yx)
        if self._stepper is None:
            self._stepper = self.solver.make_stepper(state, dt=self.dt)
            self._stepper(state.copy(), 0.0, self.dt)  # numba compilation
        # Stop half a step early so float rounding of t never adds or drops a step.
        self._stepper(state, 0.0, (steps - 0.5) * self.dt)
        return state.data.T.copy()

    def step_time(self, rho: np.ndarray, steps: int) -> float:
        self.run(rho, 1)  # compiles
        state = self.field(rho)
        clock = [0.0]

        def block() -> None:  # the stepper alone: no field construction or copies timed
            clock[0] = self._stepper(state, clock[0], clock[0] + (steps - 0.5) * self.dt)

        return _median_time(block) / steps


def _pypde_dt(n: int) -> float:
    limit = 0.95 * (1.0 / n) ** 2 / (4 * K)
    return T / math.ceil(T / limit)


def _row(name, grid, ours_dt, ours_err, ours_s, ref, ref_dt, ref_err, ref_s, note=""):
    return {
        "name": name,
        "grid": f"{grid}x{grid}",
        "ours_dt_s": ours_dt,
        "ours_rel_err": ours_err,
        "ours_s_per_sim_s": ours_s,
        "ref": ref,
        "ref_dt_s": ref_dt,
        "ref_rel_err": ref_err,
        "ref_s_per_sim_s": ref_s,
        "speedup_x": (ref_s / ours_s) if (ours_s and ref_s) else None,
        "note": note,
    }


def _grid_rows(n: int, pypde_backend: str = "numba") -> list[dict]:
    """The rows of one ``n × n`` grid. ``pypde_backend="numpy"`` (the quick run) spares
    py-pde's numba compilation, about 20 s on 2 cores, and its timings are then not the ones
    to compare with: its rows say so."""
    g = Grid(1.0, 1.0, n, n)
    rho0, ref = _initial_and_reference(g)
    big = n >= 1000
    out: list[dict] = []

    ours = _Ours(g, PAPER_DT)
    ours_err = None if big else _err(ours.run(rho0, round(T / PAPER_DT)), ref)
    ours_s = ours.step_time(rho0, 5 if big else 50) / PAPER_DT

    try:
        pp = _PyPde(n, _pypde_dt(n), pypde_backend)
    except ImportError:
        out.append(_row("diffusion, target=ours@paper-dt", n, PAPER_DT, ours_err, ours_s, "py-pde", None, None, None, "py-pde not installed"))
        return out
    if big:
        pp_s = pp.step_time(rho0, 200) / pp.dt
        out.append(_row("diffusion, target=ours@paper-dt", n, PAPER_DT, None, ours_s, "py-pde euler", pp.dt, None, pp_s,
                        "py-pde extrapolated from a 200-step timing; errors not measured at this size"))
        out.extend(_exact_rows(g, rho0, None, "py-pde euler", pp.dt, None, pp_s))
        return out
    pp_err = _err(pp.run(rho0, round(T / pp.dt)), ref)
    while pp_err > ours_err and pp.dt > 1e-6:  # never the case in practice; keep the rule honest
        pp = _PyPde(n, pp.dt / 2, pypde_backend)
        pp_err = _err(pp.run(rho0, round(T / pp.dt)), ref)
    pp_s = pp.step_time(rho0, max(20, min(2000, round(0.05 / pp.dt)))) / pp.dt
    ref_name = "py-pde euler" if pypde_backend == "numba" else f"py-pde euler ({pypde_backend} backend, not its fast one)"
    out.append(_row("diffusion, target=ours@paper-dt", n, PAPER_DT, ours_err, ours_s, ref_name, pp.dt, pp_err, pp_s))

    # ours at the accuracy of py-pde's stable step
    note = ""
    for m in range(8):
        dt = PAPER_DT / 2**m
        o = _Ours(g, dt)
        e = _err(o.run(rho0, round(T / dt)), ref)
        if e <= 1.1 * pp_err:
            break
    else:
        note = f"ours never within 10% of py-pde's error down to dt={dt:g} s"
    s = o.step_time(rho0, 50) / dt
    out.append(_row("diffusion, target=py-pde", n, dt, e, s, ref_name, pp.dt, pp_err, pp_s, note))
    out.extend(_exact_rows(g, rho0, ref, ref_name, pp.dt, pp_err, pp_s))
    return out


EXACT_DTS = (0.1, T)  # one exact step per control period; one per output interval


def _exact_rows(g: Grid, rho0, ref, ref_name, ref_dt, ref_err, ref_s) -> list[dict]:
    """The exact-in-time DCT propagator (``method="dct-exact"``): no time-stepping error, so it
    matches (beats) py-pde's accuracy on the same grid with any step. Two rows: one step per
    control period (0.1 s, what a mission run with sources and sprayers would take) and one
    step per output interval (T, what pure diffusion needs)."""
    out = []
    for dt in EXACT_DTS:
        o = _Ours(g, dt, "dct-exact")
        err = None if ref is None else _err(o.run(rho0, round(T / dt)), ref)
        s = o.step_time(rho0, 5 if g.nx >= 1000 else 50) / dt
        note = "" if ref is None else ("error <= py-pde's" if err <= ref_err * 1.0001 else "error above py-pde's")
        out.append(_row(f"diffusion, dct-exact (dt={dt:g})", g.nx, dt, err, s, ref_name, ref_dt, ref_err, ref_s, note))
    return out


def _dct_vs_splu(n: int = 1001) -> dict:
    g = Grid(1.0, 1.0, n, n)
    rho0, _ = _initial_and_reference(g)
    d = _Ours(g, PAPER_DT, "dct")
    s = _Ours(g, PAPER_DT, "sparse")
    d_s = d.step_time(rho0, 5) / PAPER_DT
    s_s = s.step_time(rho0, 2) / PAPER_DT
    diff = float(np.max(np.abs(d.run(rho0, 1) - s.run(rho0, 1))) / rho0.max())
    return _row("DCT vs splu step (dt=0.01)", n, PAPER_DT, None, d_s, "ours splu", PAPER_DT, None, s_s,
                f"splu factorisation {s.build_s:.1f} s; max |dct-splu|/max = {diff:.1e}")


def _fft_friendly(n: int) -> dict:
    """Ours only, on a grid whose size has only small prime factors (pocketfft is several
    times slower on sizes such as 101 (prime), 201 = 3·67 and 1001 = 7·11·13)."""
    g = Grid(1.0, 1.0, n, n)
    rho0, _ = _initial_and_reference(g)
    s = _Ours(g, PAPER_DT).step_time(rho0, 5 if n >= 1000 else 50) / PAPER_DT
    return _row("DCT step on an FFT-friendly size (dt=0.01)", n, PAPER_DT, None, s, "", None, None, None, "ours only")


def rows() -> list[dict]:
    """Benchmark rows (see the module docstring for what is matched and measured)."""
    out: list[dict] = []
    for n in GRIDS:
        out.extend(_grid_rows(n))
    out.append(_dct_vs_splu())
    out.extend(_fft_friendly(n) for n in (200, 1000))
    return out


if __name__ == "__main__":
    for r in rows():
        print(r)
