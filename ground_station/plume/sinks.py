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
from dataclasses import dataclass

import numpy as np

from .grid import Grid, PlumeInputError

__all__ = ["FOOTPRINT_KINDS", "Footprints", "footprint_boxes", "footprint_weights", "SinkOperator", "apply_sinks"]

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


@dataclass(frozen=True)
class Footprints:
    """Spray footprints of ``n`` UAVs, each stored only on its bounding box of cells.

    ``boxes[i] = (j0, j1, i0, i1)`` and ``blocks[i]`` of shape ``(j1 - j0, i1 - i0)``: UAV
    ``i``'s weights on ``rho[j0:j1, i0:i1]``, summing to 1. A Gaussian footprint of radius
    0.05 m on a 100² grid covers ~700 of 10 000 cells, so working on boxes instead of whole
    ``(n, ny, nx)`` arrays makes a sink step many times cheaper, more so with many UAVs."""

    shape: tuple[int, int]
    boxes: tuple[tuple[int, int, int, int], ...]
    blocks: tuple[np.ndarray, ...]

    @property
    def n(self) -> int:
        return len(self.boxes)

    def dense(self) -> np.ndarray:
        """The weights as one ``(n, ny, nx)`` array."""
        w = np.zeros((self.n,) + self.shape)
        for k, ((j0, j1, i0, i1), b) in enumerate(zip(self.boxes, self.blocks)):
            w[k, j0:j1, i0:i1] = b
        return w

    @classmethod
    def from_dense(cls, w: np.ndarray) -> "Footprints":
        """Footprints from an ``(n, ny, nx)`` weight array (the box of each one's non-zeros)."""
        boxes, blocks = [], []
        for wk in w:
            rows = np.flatnonzero(wk.any(axis=1))
            cols = np.flatnonzero(wk.any(axis=0))
            if rows.size == 0:
                box = (0, 0, 0, 0)
            else:
                box = (int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1)
            boxes.append(box)
            blocks.append(np.array(wk[box[0]:box[1], box[2]:box[3]], dtype=float))
        return cls(tuple(w.shape[1:]), tuple(boxes), tuple(blocks))


def _validate_footprint(radius_m, kind) -> float:
    if kind not in FOOTPRINT_KINDS:
        raise PlumeInputError(f"footprint kind: expected one of {FOOTPRINT_KINDS}, got {kind!r}")
    if isinstance(radius_m, bool) or not isinstance(radius_m, (int, float, np.integer, np.floating)) or not math.isfinite(radius_m) or radius_m < 0:
        raise PlumeInputError(f"footprint radius_m: expected a finite number >= 0, got {radius_m!r}")
    return float(radius_m)


def footprint_boxes(grid: Grid, xy, radius_m: float, kind: str = "gaussian") -> Footprints:
    """Spray footprints of ``n`` UAVs at ``xy (n, 2)`` (metres), on bounding boxes.

    ``kind="gaussian"``: ``∝ exp(−r²/(2σ²))`` with ``σ = radius_m``, truncated at ``3σ``;
    ``kind="disc"``: uniform over the cell centres within ``radius_m``. Each footprint is
    normalised to sum to 1. A footprint that covers no cell centre (e.g. ``radius_m = 0``)
    puts all its weight in the cell containing the (clamped) position.
    """
    r = _validate_footprint(radius_m, kind)
    p = _positions(xy, "footprint xy")
    cut = GAUSSIAN_TRUNCATION_SIGMAS * r if kind == "gaussian" else r
    cut2 = cut * cut
    boxes, blocks = [], []
    for x, y in p:
        # every centre within `cut` of (x, y), with a one-cell margin against roundoff
        i0 = max(int(math.floor((x - cut) / grid.dx - 0.5)) - 1, 0)
        i1 = min(int(math.ceil((x + cut) / grid.dx - 0.5)) + 2, grid.nx)
        j0 = max(int(math.floor((y - cut) / grid.dy - 0.5)) - 1, 0)
        j1 = min(int(math.ceil((y + cut) / grid.dy - 0.5)) + 2, grid.ny)
        w = None
        if i1 > i0 and j1 > j0:
            d2 = (grid.xc[None, i0:i1] - x) ** 2 + (grid.yc[j0:j1, None] - y) ** 2
            inside = d2 <= cut2
            if kind == "gaussian" and r > 0:
                w = np.zeros_like(d2)
                w[inside] = np.exp(-d2[inside] / (2 * r * r))
            else:
                w = inside.astype(float)
            total = w.sum()
            if total > 0:
                w /= total
            else:
                w = None
        if w is None:  # no centre covered: the (clamped) cell under the UAV
            i = int(np.clip(math.floor(x / grid.dx), 0, grid.nx - 1))
            j = int(np.clip(math.floor(y / grid.dy), 0, grid.ny - 1))
            i0, i1, j0, j1 = i, i + 1, j, j + 1
            w = np.ones((1, 1))
        boxes.append((j0, j1, i0, i1))
        blocks.append(w)
    return Footprints(grid.shape, tuple(boxes), tuple(blocks))


def footprint_weights(grid: Grid, xy, radius_m: float, kind: str = "gaussian") -> np.ndarray:
    """The footprints of :func:`footprint_boxes` as one ``(n, ny, nx)`` array."""
    return footprint_boxes(grid, xy, radius_m, kind).dense()


class SinkOperator:
    """:func:`apply_sinks` for fixed footprints, prepared once and applied many times (the
    footprints stay put over the sub-steps of a control period).

    It keeps the flat indices of the cells any footprint touches and the non-zero weights as
    (uav, cell, weight) triplets, so a sub-step costs two ``bincount`` sums and a
    gather/scatter of those cells instead of work on the whole grid."""

    def __init__(self, grid: Grid, weights) -> None:
        if isinstance(weights, Footprints):
            fp = weights
            if fp.shape != grid.shape:
                raise PlumeInputError(f"sink footprints: expected a {grid.shape} grid, got {fp.shape}")
        else:
            w = np.asarray(weights, dtype=float)
            if w.ndim != 3 or w.shape[1:] != grid.shape:
                raise PlumeInputError(f"sink weights: expected shape (n, ny, nx) with (ny, nx) = {grid.shape}, got {w.shape}")
            fp = Footprints.from_dense(w)
        self.grid, self.n = grid, fp.n
        rows, flat, vals = [], [], []
        for k, ((j0, j1, i0, i1), b) in enumerate(zip(fp.boxes, fp.blocks)):
            jj, ii = np.nonzero(b)
            rows.append(np.full(jj.size, k, dtype=np.intp))
            flat.append((jj + j0) * grid.nx + (ii + i0))
            vals.append(b[jj, ii])
        flat_all = np.concatenate(flat) if flat else np.zeros(0, np.intp)
        # (rows, col, vals): the non-zero weights as triplets, col indexing `cells`, the
        # touched cells in ascending order (np.unique's answer, by marking the grid instead of
        # sorting: linear in the grid, where the sort of ~700 cells a UAV cost most of the set-up)
        touched = np.zeros(grid.nx * grid.ny, dtype=bool)
        touched[flat_all] = True
        self.cells = np.flatnonzero(touched)
        where = np.empty(touched.size, dtype=np.intp)
        where[self.cells] = np.arange(self.cells.size)
        self.col = where[flat_all]
        self.rows = np.concatenate(rows) if rows else np.zeros(0, np.intp)
        self.vals = np.concatenate(vals) if vals else np.zeros(0)
        self.wsum = np.bincount(self.rows, weights=self.vals, minlength=self.n)
        self._demand: tuple[np.ndarray, np.ndarray] | None = None  # (amounts, demand per cell) last used

    def apply(self, rho: np.ndarray, amounts) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rho = self.grid.check_field(rho)
        a = np.asarray(amounts, dtype=float).reshape(-1)
        if a.shape != (self.n,):
            raise PlumeInputError(f"sink amounts: expected {self.n} amounts (one per footprint), got {a.shape[0]}")
        if not np.all(np.isfinite(a)) or np.any(a < 0):
            raise PlumeInputError(f"sink amounts: expected finite numbers >= 0, got {a.tolist()}")
        if self.n == 0 or not np.any(a):
            return rho.copy(), np.zeros(self.n), a.copy()
        area = self.grid.cell_area_m2
        if self._demand is not None and np.array_equal(a, self._demand[0]):
            demand = self._demand[1]  # the same amounts at every sub-step of a period
        else:
            demand = np.bincount(self.col, weights=self.vals * a[self.rows], minlength=self.cells.size)
            self._demand = (a.copy(), demand)
        sub = rho.ravel()[self.cells]
        avail = np.maximum(sub, 0.0) * area
        removed_c = np.minimum(avail, demand)
        frac = np.divide(removed_c, demand, out=np.zeros_like(demand), where=demand > 0)
        got = np.bincount(self.rows, weights=self.vals * frac[self.col], minlength=self.n)
        removed = a * got
        wasted = a * (self.wsum - got)
        new_sub = sub - removed_c / area
        new_sub[(demand >= avail) & (avail > 0)] = 0.0
        new_rho = rho.copy()
        new_rho.ravel()[self.cells] = new_sub
        return new_rho, removed, wasted


def apply_sinks(grid: Grid, rho: np.ndarray, weights, amounts) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Remove neutralizer ``amounts (n,)`` (units, ≥ 0) delivered with footprints ``weights``
    (:class:`Footprints`, an ``(n, ny, nx)`` array or a prepared :class:`SinkOperator`)
    from the field ``rho``.

    Returns ``(new_rho, removed (n,), wasted (n,))``; ``removed[i] + wasted[i] == amounts[i]``
    to roundoff. Cells with negative ρ (roundoff) offer no pollutant and are left as they are.
    """
    op = weights if isinstance(weights, SinkOperator) else SinkOperator(grid, weights)
    if op.grid.shape != grid.shape:
        raise PlumeInputError(f"sink operator: expected a {grid.shape} grid, got {op.grid.shape}")
    return op.apply(rho, amounts)
