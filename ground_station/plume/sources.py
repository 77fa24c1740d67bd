"""Pollution sources ``f_d`` of the plume PDE (paper eq. 2.1).

A source is a point release with a time profile ``rate(t)`` (pollutant units per second)
and a position ``position(t)`` that is either fixed or follows a piecewise-linear path
``[(t_s, east_m, north_m), ...]`` (held at the first/last vertex outside the path's time
span). ``mass_between(t0, t1)`` is the exact integral of the rate, so a simulation that
injects ``mass_between`` per step injects exactly ``∫ f_d dt``.

Profiles (all zero before ``start_s``):

* :class:`ExpSource` ``rate = amplitude·e^{−decay_per_s (t − start_s)}``: the paper's
  Section 5 source is ``ExpSource(20.0, 1.0, xy=(0.8, 0.2))`` on the unit square.
* :class:`ConstantSource` ``rate`` from ``start_s`` on.
* :class:`PulseSource` ``rate`` on ``[start_s, start_s + duration_s)``.

:func:`deposit` spreads a mass onto the grid with an exact-mass bilinear (cloud-in-cell)
stencil; :func:`add_sources` does that for several sources over one time step, at
each source's mid-step position.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Iterable, Protocol, Sequence, runtime_checkable

import numpy as np

from .grid import Grid, PlumeInputError

__all__ = [
    "Source",
    "ExpSource",
    "ConstantSource",
    "PulseSource",
    "deposit",
    "source_increment",
    "add_sources",
    "add_sources_in_place",
    "total_mass_between",
]

log = logging.getLogger(__name__)


@runtime_checkable
class Source(Protocol):
    """What the plume needs from a source."""

    def mass_between(self, t0: float, t1: float) -> float: ...

    def position(self, t: float) -> tuple[float, float]: ...


def _num(owner: str, name: str, value: object, *, lo: float | None = None, allow_inf: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise PlumeInputError(f"{owner}.{name}: expected a number, got {value!r}")
    v = float(value)
    if math.isnan(v) or (math.isinf(v) and not allow_inf):
        raise PlumeInputError(f"{owner}.{name}: expected a finite number, got {value!r}")
    if lo is not None and v < lo:
        raise PlumeInputError(f"{owner}.{name}: expected a number >= {lo}, got {value!r}")
    return v


def _parse_path(owner: str, xy, path) -> tuple[tuple[float, float] | None, tuple | None]:
    if (xy is None) == (path is None):
        raise PlumeInputError(f"{owner}: give exactly one of xy=(east_m, north_m) or path=[(t_s, east_m, north_m), ...]")
    if xy is not None:
        arr = np.asarray(xy, dtype=float)
        if arr.shape != (2,) or not np.all(np.isfinite(arr)):
            raise PlumeInputError(f"{owner}.xy: expected finite (east_m, north_m), got {xy!r}")
        return (float(arr[0]), float(arr[1])), None
    arr = np.asarray(path, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] < 1 or not np.all(np.isfinite(arr)):
        raise PlumeInputError(f"{owner}.path: expected a non-empty list of finite (t_s, east_m, north_m), got shape {arr.shape}")
    if np.any(np.diff(arr[:, 0]) <= 0):
        raise PlumeInputError(f"{owner}.path: expected strictly increasing times t_s")
    return None, tuple(tuple(float(v) for v in row) for row in arr)


@dataclass(frozen=True)
class _PointSource:
    xy: tuple[float, float] | None = field(default=None, kw_only=True)
    """Fixed position ``(east_m, north_m)``."""
    path: tuple[tuple[float, float, float], ...] | None = field(default=None, kw_only=True)
    """Moving position: vertices ``(t_s, east_m, north_m)``, linear in between, clamped at the ends."""
    start_s: float = field(default=0.0, kw_only=True)
    """Time the release starts, s."""

    def __post_init__(self) -> None:
        name = type(self).__name__
        xy, path = _parse_path(name, self.xy, self.path)
        object.__setattr__(self, "xy", xy)
        object.__setattr__(self, "path", path)
        object.__setattr__(self, "start_s", _num(name, "start_s", self.start_s))

    def position(self, t: float) -> tuple[float, float]:
        """Position ``(east_m, north_m)`` at time ``t`` (s)."""
        if self.xy is not None:
            return self.xy
        p = np.asarray(self.path)
        return (float(np.interp(t, p[:, 0], p[:, 1])), float(np.interp(t, p[:, 0], p[:, 2])))

    def _check_interval(self, t0: float, t1: float) -> None:
        if not (math.isfinite(t0) and math.isfinite(t1)) or t1 < t0:
            raise PlumeInputError(f"{type(self).__name__}.mass_between: expected finite t0 <= t1, got ({t0!r}, {t1!r})")


@dataclass(frozen=True)
class ExpSource(_PointSource):
    """``rate(t) = amplitude·e^{−decay_per_s·(t − start_s)}`` for ``t ≥ start_s`` (units/s).

    The total release is ``amplitude / decay_per_s`` (20 for the paper's ``20·e^{−t}``).
    """

    amplitude: float
    decay_per_s: float

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "amplitude", _num("ExpSource", "amplitude", self.amplitude, lo=0.0))
        object.__setattr__(self, "decay_per_s", _num("ExpSource", "decay_per_s", self.decay_per_s, lo=0.0))

    def rate(self, t: float) -> float:
        """Release rate at ``t`` (units/s)."""
        if t < self.start_s:
            return 0.0
        return self.amplitude * math.exp(-self.decay_per_s * (t - self.start_s))

    def mass_between(self, t0: float, t1: float) -> float:
        """Exact ``∫_{t0}^{t1} rate dt`` (units)."""
        self._check_interval(t0, t1)
        a = max(t0, self.start_s) - self.start_s
        b = max(t1, self.start_s) - self.start_s
        if b <= a:
            return 0.0
        d = self.decay_per_s
        if d == 0.0:
            return self.amplitude * (b - a)
        # A/d (e^{-da} - e^{-db}) = A e^{-da} (1 - e^{-d(b-a)})/d, accurate for small steps;
        # for a tiny d·(b-a) the series (b-a)(1 - d(b-a)/2), as A/d alone may overflow
        x = d * (b - a)
        span = (b - a) * (1.0 - 0.5 * x) if x < 1e-8 else -math.expm1(-x) / d
        return self.amplitude * math.exp(-d * a) * span


@dataclass(frozen=True)
class ConstantSource(_PointSource):
    """``rate(t) = rate`` for ``t ≥ start_s`` (units/s)."""

    rate_per_s: float

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "rate_per_s", _num("ConstantSource", "rate_per_s", self.rate_per_s, lo=0.0))

    def rate(self, t: float) -> float:
        """Release rate at ``t`` (units/s)."""
        return self.rate_per_s if t >= self.start_s else 0.0

    def mass_between(self, t0: float, t1: float) -> float:
        """Exact ``∫_{t0}^{t1} rate dt`` (units)."""
        self._check_interval(t0, t1)
        return self.rate_per_s * max(0.0, max(t1, self.start_s) - max(t0, self.start_s))


@dataclass(frozen=True)
class PulseSource(_PointSource):
    """``rate(t) = rate`` on ``[start_s, start_s + duration_s)``, else 0 (units/s)."""

    rate_per_s: float
    duration_s: float

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "rate_per_s", _num("PulseSource", "rate_per_s", self.rate_per_s, lo=0.0))
        object.__setattr__(self, "duration_s", _num("PulseSource", "duration_s", self.duration_s, lo=0.0))

    def rate(self, t: float) -> float:
        """Release rate at ``t`` (units/s)."""
        return self.rate_per_s if self.start_s <= t < self.start_s + self.duration_s else 0.0

    def mass_between(self, t0: float, t1: float) -> float:
        """Exact ``∫_{t0}^{t1} rate dt`` (units)."""
        self._check_interval(t0, t1)
        end = self.start_s + self.duration_s
        return self.rate_per_s * max(0.0, min(t1, end) - max(t0, self.start_s))


def deposit(grid: Grid, xy, mass: float) -> np.ndarray:
    """Density field ``(ny, nx)`` holding ``mass`` at point ``xy = (east_m, north_m)``.

    Bilinear (cloud-in-cell) weights on the four nearest cell centres (the stencil of
    :meth:`Grid.bilinear_stencil`); the point is clamped into the domain (and between the
    outermost centres), so ``field.sum() * cell_area_m2 == mass`` to roundoff.
    """
    out = grid.zeros()
    x, y = np.asarray(xy, dtype=float).reshape(2)
    _deposit_point(grid, out, float(x), float(y), float(mass))
    return out


def _deposit_point(grid: Grid, out: np.ndarray, x: float, y: float, mass: float) -> None:
    """Add ``mass`` at ``(x, y)`` to ``out`` in place (scalar arithmetic: one point is far
    cheaper this way than through array operations)."""
    if not (math.isfinite(x) and math.isfinite(y)):
        raise PlumeInputError(f"deposit: expected finite positions (east_m, north_m), got {[x, y]}")
    if not math.isfinite(mass):
        raise PlumeInputError(f"deposit: expected finite masses, got {[mass]}")
    fx = min(max(x / grid.dx - 0.5, 0.0), grid.nx - 1)
    fy = min(max(y / grid.dy - 0.5, 0.0), grid.ny - 1)
    i0 = min(int(math.floor(fx)), max(grid.nx - 2, 0))
    j0 = min(int(math.floor(fy)), max(grid.ny - 2, 0))
    i1, j1 = min(i0 + 1, grid.nx - 1), min(j0 + 1, grid.ny - 1)
    wx, wy = fx - i0, fy - j0
    dens = mass / grid.cell_area_m2
    out[j0, i0] += (1 - wx) * (1 - wy) * dens
    out[j0, i1] += wx * (1 - wy) * dens
    out[j1, i0] += (1 - wx) * wy * dens
    out[j1, i1] += wx * wy * dens


def total_mass_between(sources: Iterable[Source], t0: float, t1: float) -> float:
    """Sum of ``mass_between(t0, t1)`` over ``sources`` (units)."""
    return float(sum(s.mass_between(t0, t1) for s in sources))


def add_sources(grid: Grid, rho: np.ndarray, sources: Sequence[Source], t0: float, t1: float) -> tuple[np.ndarray, float]:
    """``rho`` plus what ``sources`` release over ``[t0, t1]``, each deposited (cloud-in-cell,
    see :func:`deposit`) at its position at the mid-step ``(t0 + t1)/2``. Returns
    ``(new field, mass released)``; ``rho`` itself when nothing was released."""
    if not sources:
        return rho, 0.0
    masses = [s.mass_between(t0, t1) for s in sources]
    if not any(masses):
        return rho, 0.0
    out = np.array(rho, dtype=float)
    return out, _deposit_released(grid, out, sources, masses, t0, t1)


def add_sources_in_place(grid: Grid, rho: np.ndarray, sources: Sequence[Source], t0: float, t1: float) -> float:
    """:func:`add_sources` into ``rho`` itself (a writable float field the caller owns); returns
    the mass released. The same arithmetic, so the same field to the last bit."""
    if not sources:
        return 0.0
    masses = [s.mass_between(t0, t1) for s in sources]
    if not any(masses):
        return 0.0
    return _deposit_released(grid, rho, sources, masses, t0, t1)


def _deposit_released(grid: Grid, out: np.ndarray, sources: Sequence[Source], masses: list, t0: float, t1: float) -> float:
    tm = 0.5 * (t0 + t1)
    for s, mass in zip(sources, masses):
        if not mass:
            continue
        x, y = s.position(tm)
        _deposit_point(grid, out, float(x), float(y), float(mass))
    return float(sum(masses))


def source_increment(grid: Grid, sources: Sequence[Source], t0: float, t1: float) -> tuple[np.ndarray | None, float]:
    """Density added by ``sources`` over ``[t0, t1]`` (see :func:`add_sources`). Returns
    ``(field (ny, nx) or None if nothing was released, mass)``."""
    zero = grid.zeros()
    out, mass = add_sources(grid, zero, sources, t0, t1)
    return (None, 0.0) if out is zero else (out, mass)
