"""Voronoi cells from the sensor mesh (paper Sections 2-3).

``partition`` assigns each sensor to its nearest UAV (the discrete Voronoi cell ``V_i``).
``cell_stats`` sums the valid readings over ``V̄_i = V_i ∩ C_i``, where ``C_i`` is the closed
disc of radius ``r_s`` around ``p_i``, giving the cell mass, ``P_total_i``, the mean
concentration used by the spray law (3.5), and the mass centroid ``p̄_i``.

Determinism: the per-sensor arithmetic is elementwise and the per-cell sums are
``np.bincount`` accumulations in sensor order, so an agent that holds a subset of the
sensors (in the same global order) and the positions of every UAV that could be nearer than
itself (``comm_range_m >= 2 r_s`` suffices) gets bit-identical floats for its own row.
Pass ``ids`` so that distance ties go to the lowest vehicle id whatever the row order.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .params import ControlInputError

__all__ = ["CellStats", "partition", "nearest_agent", "cell_stats"]

log = logging.getLogger(__name__)

# Largest (sensors x agents) block evaluated at once. Keeps temporaries ~128 KB, which
# avoids allocator/page-fault churn on large arrays and stays in cache.
_BLOCK_ELEMS = 16384


@dataclass(frozen=True)
class CellStats:
    """Per-UAV statistics over ``V̄_i = V_i ∩ C_i`` (all arrays have ``n`` rows)."""

    mass: np.ndarray
    """(n,) ``Σ ρ_q`` over the valid sensors of ``V̄_i`` (concentration units)."""
    p_total: np.ndarray
    """(n,) ``P_total_i = Σ ρ_q · A_q`` (pollutant units; ``A_q`` = area per sensor, m²)."""
    mean_rho: np.ndarray
    """(n,) ``Σ ρ_q / count`` (0 for an empty cell): the mean of (3.5)."""
    count: np.ndarray
    """(n,) number of valid sensors in ``V̄_i``."""
    centroid: np.ndarray
    """(n, 2) mass centroid ``p̄_i = Σ q ρ_q / Σ ρ_q`` (m); ``p_i`` itself when the mass is <= 0."""

    def take(self, rows: np.ndarray | list[int] | slice) -> "CellStats":
        """The statistics of the selected rows, in that order (e.g. to build a sub-problem); a
        slice gives views, with no copy (one agent's own row: ``take(slice(i, i + 1))``)."""
        idx = rows if isinstance(rows, slice) else np.asarray(rows, dtype=np.intp)
        return CellStats(
            mass=self.mass[idx],
            p_total=self.p_total[idx],
            mean_rho=self.mean_rho[idx],
            count=self.count[idx],
            centroid=self.centroid[idx],
        )

    def __len__(self) -> int:
        return int(self.mass.shape[0])


def _as_xy(name: str, xy: np.ndarray) -> np.ndarray:
    a = np.asarray(xy, dtype=float)
    if a.ndim != 2 or a.shape[1] != 2:
        raise ControlInputError(f"{name}: expected shape (k, 2) of (east_m, north_m), got {a.shape}")
    return a


def _tie_order(ids: np.ndarray | None, n: int) -> np.ndarray | None:
    """Column permutation putting agents in increasing id order (None = keep row order)."""
    if ids is None:
        return None
    ids = np.asarray(ids)
    if ids.shape != (n,):
        raise ControlInputError(f"ids: expected shape ({n},), got {ids.shape}")
    order = np.argsort(ids, kind="stable")
    if np.all(order == np.arange(n)):
        return None
    return order


def nearest_agent(
    sensor_xy: np.ndarray, agents_xy: np.ndarray, ids: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest agent of each sensor and the squared distance to it (m²).

    Brute-force squared-distance argmin in blocks (faster than a k-d tree for the sizes we
    fly and exact about ties). Ties go to the lowest ``ids`` entry, or the lower row index
    when ``ids`` is None. Returns ``labels (S,)`` (row indices) and ``d2 (S,)``.
    """
    s = _as_xy("sensor_xy", sensor_xy)
    a = _as_xy("agents_xy", agents_xy)
    n_s, n = s.shape[0], a.shape[0]
    if n == 0:
        raise ControlInputError("agents_xy: expected at least one agent, got 0")
    order = _tie_order(ids, n)
    if order is not None:
        a = a[order]
    ax = np.ascontiguousarray(a[:, 0])
    ay = np.ascontiguousarray(a[:, 1])
    sx = s[:, 0]
    sy = s[:, 1]
    labels = np.empty(n_s, dtype=np.intp)
    d2min = np.empty(n_s)
    step = max(1, _BLOCK_ELEMS // n)
    for i0 in range(0, n_s, step):
        i1 = min(n_s, i0 + step)
        d2 = np.subtract.outer(sx[i0:i1], ax)
        d2 *= d2
        dy = np.subtract.outer(sy[i0:i1], ay)
        dy *= dy
        d2 += dy
        lab = d2.argmin(axis=1)  # first minimum = lowest id
        labels[i0:i1] = lab
        d2min[i0:i1] = d2[np.arange(i1 - i0), lab]
    if order is not None:
        labels = order[labels]
    return labels, d2min


def partition(sensor_xy: np.ndarray, agents_xy: np.ndarray, ids: np.ndarray | None = None) -> np.ndarray:
    """Discrete Voronoi partition: the row index of the nearest agent of each sensor, ``(S,)``.

    Ties go to the lower index (or to the lowest id when ``ids`` is given).
    """
    return nearest_agent(sensor_xy, agents_xy, ids)[0]


def cell_stats(
    sensor_xy: np.ndarray,
    values: np.ndarray,
    agents_xy: np.ndarray,
    r_s: float,
    sensor_area_m2: float | np.ndarray,
    ids: np.ndarray | None = None,
) -> CellStats:
    """Statistics of each UAV's sensed cell ``V̄_i = V_i ∩ C_i``, ``C_i = {q : |q - p_i| <= r_s}``.

    ``values (S,)`` are the readings (concentration, units/m²); NaN/inf readings (failed,
    missing, stale sensors) are excluded. ``sensor_area_m2`` is the area each sensor stands
    for (scalar or ``(S,)``), so ``P_total_i = Σ ρ_q A_q``. ``ids`` (optional, ``(n,)``) make
    distance ties go to the lowest id independently of the row order.
    """
    s = _as_xy("sensor_xy", sensor_xy)
    a = _as_xy("agents_xy", agents_xy)
    v = np.asarray(values, dtype=float)
    n_s, n = s.shape[0], a.shape[0]
    if v.shape != (n_s,):
        raise ControlInputError(f"values: expected shape ({n_s},) to match sensor_xy, got {v.shape}")
    r = float(r_s)
    if not r > 0:
        raise ControlInputError(f"r_s: expected a sensing radius > 0 m, got {r_s!r}")
    area = np.asarray(sensor_area_m2, dtype=float)
    if area.shape not in ((), (n_s,)) or not np.all(np.isfinite(area)) or np.any(area <= 0):
        raise ControlInputError(
            f"sensor_area_m2: expected a finite area > 0 m² (scalar or shape ({n_s},)), got {sensor_area_m2!r}"
        )
    if n == 0:
        raise ControlInputError("agents_xy: expected at least one agent, got 0")

    labels, d2 = nearest_agent(s, a, ids)
    use = np.isfinite(v) & (d2 <= r * r)
    bins = np.where(use, labels, n)  # bin n collects everything excluded
    w = np.where(use, v, 0.0)
    nb = n + 1
    mass = np.bincount(bins, weights=w, minlength=nb)[:n]
    p_total = np.bincount(bins, weights=w * area, minlength=nb)[:n]
    count = np.bincount(bins, minlength=nb)[:n]
    mx = np.bincount(bins, weights=w * s[:, 0], minlength=nb)[:n]
    my = np.bincount(bins, weights=w * s[:, 1], minlength=nb)[:n]

    pos = mass > 0
    centroid = a.copy()
    np.divide(mx, mass, out=centroid[:, 0], where=pos)
    np.divide(my, mass, out=centroid[:, 1], where=pos)
    mean_rho = np.zeros(n)
    np.divide(mass, count, out=mean_rho, where=count > 0)
    return CellStats(mass=mass, p_total=p_total, mean_rho=mean_rho, count=count, centroid=centroid)
