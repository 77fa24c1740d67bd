"""Neutralizer sinks ``f_c`` of the plume PDE (paper eq. 2.1): one per UAV.

UAV ``i`` sprays ``amounts[i]`` units of neutralizer in a step (its positive spray rate
times ``dt``; the paper writes rates negative), spread over the grid with a footprint
``w_i`` (weights summing to 1). One unit of neutralizer removes one unit of pollutant
(the paper's Table 2: ``ΣS ≈ 20 − P_final``).

Per cell ``c`` the demand is ``d_c = Σ_i amounts[i]·w_i(c)``; the cell loses
``min(mass_c, d_c)`` and each UAV is credited in proportion to its share of the demand.
Neutralizer that finds no pollutant is *wasted* (an overdose). ρ never goes negative and
``removed + wasted == amounts`` to roundoff.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from .grid import Grid, PlumeInputError

__all__ = ["FOOTPRINT_KINDS", "footprint_weights", "apply_sinks"]

log = logging.getLogger(__name__)

FOOTPRINT_KINDS = ("gaussian", "disc")
GAUSSIAN_TRUNCATION_SIGMAS = 3.0


def _positions(xy, what: str) -> np.ndarray:
    arr = np.asarray(xy, dtype=float)
    if arr.ndim == 1 and arr.shape == (2,):
        arr = arr.reshape(1, 2)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise PlumeInputError(f"{what}: expected positions of shape (n, 2) (east_m, north_m), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise PlumeInputError(f"{what}: expected finite positions, got {arr.tolist()}")
    return arr


def footprint_weights(grid: Grid, xy, radius_m: float, kind: str = "gaussian") -> np.ndarray:
    """Spray footprints of ``n`` UAVs at ``xy (n, 2)`` (metres): weights ``(n, ny, nx)``.

    ``kind="gaussian"``: ``∝ exp(−r²/(2σ²))`` with ``σ = radius_m``, truncated at ``3σ``;
    ``kind="disc"``: uniform over the cell centres within ``radius_m``. Each footprint is
    normalised to sum to 1. A footprint that covers no cell centre (e.g. ``radius_m = 0``)
    puts all its weight in the cell containing the (clamped) position.
    """
    if kind not in FOOTPRINT_KINDS:
        raise PlumeInputError(f"footprint kind: expected one of {FOOTPRINT_KINDS}, got {kind!r}")
    if isinstance(radius_m, bool) or not isinstance(radius_m, (int, float, np.integer, np.floating)) or not math.isfinite(radius_m) or radius_m < 0:
        raise PlumeInputError(f"footprint radius_m: expected a finite number >= 0, got {radius_m!r}")
    p = _positions(xy, "footprint xy")
    n = p.shape[0]
    r = float(radius_m)
    cut2 = (GAUSSIAN_TRUNCATION_SIGMAS * r) ** 2 if kind == "gaussian" else r * r
    d2 = (grid.xc[None, None, :] - p[:, 0, None, None]) ** 2 + (grid.yc[None, :, None] - p[:, 1, None, None]) ** 2
    inside = d2 <= cut2
    if kind == "gaussian" and r > 0:
        w = np.zeros_like(d2)
        w[inside] = np.exp(-d2[inside] / (2 * r * r))
    else:
        w = inside.astype(float)
    total = w.sum(axis=(1, 2))
    empty = total <= 0
    if np.any(empty):
        ii = np.clip(np.floor(p[empty, 0] / grid.dx), 0, grid.nx - 1).astype(np.intp)
        jj = np.clip(np.floor(p[empty, 1] / grid.dy), 0, grid.ny - 1).astype(np.intp)
        w[empty] = 0.0
        w[np.flatnonzero(empty), jj, ii] = 1.0
        total[empty] = 1.0
    w /= total[:, None, None]
    assert w.shape == (n, grid.ny, grid.nx)
    return w


def apply_sinks(grid: Grid, rho: np.ndarray, weights: np.ndarray, amounts) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Remove neutralizer ``amounts (n,)`` (units, ≥ 0) delivered with footprints
    ``weights (n, ny, nx)`` from the field ``rho``.

    Returns ``(new_rho, removed (n,), wasted (n,))``; ``removed[i] + wasted[i] == amounts[i]``
    to roundoff. Cells with negative ρ (roundoff) offer no pollutant and are left as they are.
    """
    rho = grid.check_field(rho)
    a = np.asarray(amounts, dtype=float).reshape(-1)
    w = np.asarray(weights, dtype=float)
    n = a.shape[0]
    if w.shape != (n, grid.ny, grid.nx):
        raise PlumeInputError(f"sink weights: expected shape (n, ny, nx) = {(n, grid.ny, grid.nx)}, got {w.shape}")
    if not np.all(np.isfinite(a)) or np.any(a < 0):
        raise PlumeInputError(f"sink amounts: expected finite numbers >= 0, got {a.tolist()}")
    if n == 0 or not np.any(a):
        return rho.copy(), np.zeros(n), a.copy()
    area = grid.cell_area_m2
    demand = np.tensordot(a, w, axes=1)  # (ny, nx) units per cell
    avail = np.maximum(rho, 0.0) * area
    removed_c = np.minimum(avail, demand)
    frac = np.divide(removed_c, demand, out=np.zeros_like(demand), where=demand > 0)
    removed = a * np.tensordot(w, frac, axes=2)
    wasted = a * np.tensordot(w, 1.0 - frac, axes=2)
    new_rho = rho - removed_c / area
    new_rho[(demand >= avail) & (avail > 0)] = 0.0
    return new_rho, removed, wasted
