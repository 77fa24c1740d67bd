"""The plume model: a pure sub-step function and the small stateful :class:`Plume` shell.

One sub-step of length ``dt`` from ``t`` (operator splitting, first order):

1. deposit the sources' exact mass ``∫_t^{t+dt} f_d`` at their mid-step positions;
2. apply the UAV sinks ``f_c`` with amounts ``rate·dt`` (never below zero; overdose wasted);
3. one backward-Euler transport step ``(I − dt·A) ρ⁺ = ρ``;
4. set negative roundoff values to zero, accounting for that mass as ``clipped``.

The ledger then holds exactly: ``mass == initial + injected − neutralized + clipped`` to
roundoff (``Ledger.balance_error`` ≤ 1e-10).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from .grid import Grid, PlumeInputError
from .ledger import Ledger
from .sinks import CellSinkOperator, Footprints, SinkOperator, _validate_footprint, apply_sinks, footprint_boxes
from .solver import DctSolver, SparseSolver, make_solver
from .sources import Source, add_sources, add_sources_in_place

__all__ = ["StepReport", "SubstepResult", "substep", "Plume"]

log = logging.getLogger(__name__)

_DT_RTOL = 1e-9
"""Sub-step lengths within this relative tolerance re-use the same factorised solver."""


@dataclass(frozen=True)
class SubstepResult:
    rho: np.ndarray
    removed: np.ndarray  # (n,) pollutant removed per UAV
    wasted: np.ndarray  # (n,) neutralizer that found no pollutant, per UAV
    injected: float  # source mass deposited
    clipped: float  # mass added by clipping negative roundoff (>= 0)


def substep(
    grid: Grid,
    solver: DctSolver | SparseSolver,
    rho: np.ndarray,
    t: float,
    sources: Sequence[Source],
    weights: SinkOperator | CellSinkOperator | Footprints | np.ndarray,
    amounts: np.ndarray,
) -> SubstepResult:
    """Advance ``rho`` from ``t`` to ``t + solver.dt`` (pure; see the module docstring).

    ``weights`` are the sink footprints (:class:`~.sinks.Footprints` or ``(n, ny, nx)``, or a
    prepared operator: a :class:`~.sinks.CellSinkOperator`'s footprints follow the field after
    step 1); ``amounts (n,)`` the neutralizer units released in this sub-step.
    """
    dt = solver.dt
    rho, injected = add_sources(grid, rho, sources, t, t + dt)
    rho, removed, wasted = apply_sinks(grid, rho, weights, amounts)
    rho = solver.step(rho)
    clipped = _clip_negative(grid, rho)
    return SubstepResult(rho, removed, wasted, injected, clipped)


def _clip_negative(grid: Grid, rho: np.ndarray) -> float:
    """Set the negative roundoff of ``rho`` (in place) to zero; returns the mass that added."""
    if not rho.min() < 0.0:  # one reduction: negatives are rare (never with the DCT on these fields)
        return 0.0
    neg = rho < 0.0
    clipped = float(-rho[neg].sum() * grid.cell_area_m2)
    rho[neg] = 0.0
    return clipped


@dataclass(frozen=True)
class StepReport:
    """Result of :meth:`Plume.advance`, summed over its sub-steps."""

    removed: np.ndarray
    """(n,) pollutant neutralized per UAV (units)."""
    wasted: np.ndarray
    """(n,) neutralizer sprayed where there was no pollutant, per UAV (units)."""
    injected: float
    """Source mass released (units)."""
    clipped: float
    """Mass added by clipping negative roundoff (units; ~1e-18)."""
    max_mass_in_step: float
    """Largest total mass ``P`` at the end of any sub-step."""
    t_at_max: float
    """Time (s) of ``max_mass_in_step``."""
    mass_samples: np.ndarray
    """(substeps, 2) rows ``(t_s, P)`` at the end of each sub-step."""


class Plume:
    """Stateful shell around :func:`substep`: holds ``t`` (s), ``rho`` (ny, nx), the solver,
    the sources and the :class:`~.ledger.Ledger`.

    ``k`` is the diffusivity (m²/s, the paper's k), ``dt`` the nominal sub-step (s) used by
    :meth:`advance_to`; ``initial`` is a non-negative ``(ny, nx)`` field or a callable
    ``f(X, Y) -> field`` of the cell-centre coordinates.
    """

    def __init__(
        self,
        grid: Grid,
        k: float,
        dt: float,
        sources: Sequence[Source] = (),
        wind_mps=(0.0, 0.0),
        method: str = "auto",
        initial: np.ndarray | Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
        footprint_radius_m: float = 0.05,
        footprint_kind: str = "gaussian",
        t0_s: float = 0.0,
    ) -> None:
        self.grid = grid
        self._solvers: list[DctSolver | SparseSolver] = [make_solver(grid, k, dt, wind_mps, method)]
        self.k, self.dt, self.wind_mps, self.method = self._solvers[0].k, self._solvers[0].dt, self._solvers[0].wind_mps, method
        self.sources = tuple(sources)
        for s in self.sources:
            if not isinstance(s, Source):
                raise TypeError(f"sources: expected objects with mass_between(t0, t1) and position(t), got {type(s).__name__}")
        self.footprint_radius_m = _validate_footprint(footprint_radius_m, footprint_kind)
        self.footprint_kind = footprint_kind
        if not math.isfinite(t0_s):
            raise PlumeInputError(f"t0_s: expected a finite time in seconds, got {t0_s!r}")
        self.t = float(t0_s)
        if initial is None:
            rho = grid.zeros()
        elif callable(initial):
            X, Y = grid.mesh()
            rho = np.array(initial(X, Y), dtype=float)
        else:
            rho = np.array(initial, dtype=float)
        rho = grid.check_field(rho, "initial")
        if not np.all(np.isfinite(rho)) or np.any(rho < 0):
            raise PlumeInputError("initial: expected a finite, non-negative density field")
        self._set_rho(rho.copy())
        self.ledger = Ledger(initial=self.mass())

    def _set_rho(self, rho: np.ndarray) -> None:
        rho.setflags(write=False)
        self.rho = rho

    def mass(self) -> float:
        """Total pollutant ``P = ∫_Ω ρ`` (units)."""
        return self.grid.mass(self.rho)

    def solver_for(self, dt: float) -> DctSolver | SparseSolver:
        """The implicit solver for sub-step ``dt``, built once and cached (last two kept)."""
        for s in self._solvers:
            if abs(s.dt - dt) <= _DT_RTOL * s.dt:
                return s
        s = make_solver(self.grid, self.k, dt, self.wind_mps, self.method)
        log.debug("built %s solver for dt=%g s", s.method, dt)
        self._solvers = [self._solvers[0], s]
        return s

    def advance(self, duration_s: float, sink_xy=None, sink_rate=None, substeps: int = 1) -> StepReport:
        """Advance by ``duration_s`` seconds in ``substeps`` equal sub-steps with the sinks
        held at ``sink_xy (n, 2)`` (metres) spraying ``sink_rate (n,)`` (units/s, ≥ 0)."""
        if isinstance(substeps, bool) or not isinstance(substeps, (int, np.integer)) or substeps < 1:
            raise PlumeInputError(f"substeps: expected an integer >= 1, got {substeps!r}")
        if not isinstance(duration_s, (int, float, np.integer, np.floating)) or not math.isfinite(duration_s) or duration_s <= 0:
            raise PlumeInputError(f"duration_s: expected a finite number > 0, got {duration_s!r}")
        xy = np.zeros((0, 2)) if sink_xy is None else np.asarray(sink_xy, dtype=float).reshape(-1, 2)
        rate = np.zeros(xy.shape[0]) if sink_rate is None else np.asarray(sink_rate, dtype=float).reshape(-1)
        if rate.shape != (xy.shape[0],):
            raise PlumeInputError(f"sink_rate: expected shape ({xy.shape[0]},) to match sink_xy, got {rate.shape}")
        if not np.all(np.isfinite(rate)) or np.any(rate < 0):
            raise PlumeInputError(f"sink_rate: expected finite rates >= 0 (units/s), got {rate.tolist()}")
        n = xy.shape[0]
        dt = float(duration_s) / int(substeps)
        solver = self.solver_for(dt)
        if self.footprint_kind == "cell":  # the footprints follow the field, sub-step by sub-step
            weights = CellSinkOperator(self.grid, xy, self.footprint_radius_m)
        else:
            weights = SinkOperator(self.grid, footprint_boxes(self.grid, xy, self.footprint_radius_m, self.footprint_kind))
        amounts = rate * dt
        removed, wasted = np.zeros(n), np.zeros(n)
        injected = clipped = 0.0
        samples = np.empty((int(substeps), 2))
        t0, sdt, grid, ledger = self.t, solver.dt, self.grid, self.ledger
        # what substep() does, sub-step after sub-step, on a field this loop owns: the sources
        # and a prepared SinkOperator work on it in place (the same arithmetic, so the same
        # bits as substep(): a test checks it), which spares two copies and the checks of a
        # field that is known good. A CellSinkOperator's footprints follow the field: it applies as in substep()
        in_place = isinstance(weights, SinkOperator)
        rho = self.rho.copy()
        with solver.single_threaded():
            for m in range(int(substeps)):
                t = t0 + m * dt
                inj = add_sources_in_place(grid, rho, self.sources, t, t + sdt)
                if in_place:
                    rem, was = weights.apply_in_place(rho, amounts)
                else:
                    rho, rem, was = apply_sinks(grid, rho, weights, amounts)
                rho = solver.step(rho)
                clip = _clip_negative(grid, rho)
                removed += rem
                wasted += was
                injected += inj
                clipped += clip
                ledger.record_injection(inj)
                ledger.record_sinks(rem, was)
                ledger.record_clip(clip)
                samples[m] = (t0 + (m + 1) * dt, grid.mass(rho))
        self.t = t0 + float(duration_s)
        self._set_rho(rho)
        i = int(np.argmax(samples[:, 1]))
        return StepReport(removed, wasted, injected, clipped, float(samples[i, 1]), float(samples[i, 0]), samples)

    def advance_to(self, t_end_s: float, sink_xy=None, sink_rate=None) -> StepReport:
        """Advance to ``t_end_s`` with the fewest equal sub-steps no longer than ``dt``."""
        span = float(t_end_s) - self.t
        if not math.isfinite(span) or span <= 0:
            raise PlumeInputError(f"t_end_s: expected a finite time after t={self.t}, got {t_end_s!r}")
        substeps = max(1, math.ceil(span / self.dt * (1 - 1e-12)))
        return self.advance(span, sink_xy, sink_rate, substeps)
