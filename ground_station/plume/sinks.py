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

__all__ = ["FOOTPRINT_KINDS", "Footprints", "CellSinkOperator", "cell_footprints", "footprint_boxes",
           "footprint_weights", "SinkOperator", "apply_sinks"]

log = logging.getLogger(__name__)

FOOTPRINT_KINDS = ("gaussian", "disc", "cell")
"""``gaussian`` and ``disc`` sit under the UAV; ``cell`` spreads the spray over the UAV's sensed
cell in proportion to the pollutant there (:func:`cell_footprints`): the paper's f_c as a
model, not a nozzle."""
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


def _cell_under(grid: Grid, x: float, y: float) -> tuple[int, int]:
    """(i, j) of the grid cell containing the position, clamped to the grid."""
    return (int(np.clip(math.floor(x / grid.dx), 0, grid.nx - 1)), int(np.clip(math.floor(y / grid.dy), 0, grid.ny - 1)))


def _sensed_cells(grid: Grid, p: np.ndarray, r: float) -> np.ndarray:
    """Flat ``(ny·nx,)`` labels: the UAV whose sensed cell holds each grid centre (the nearest
    UAV, ties to the lower index, if within ``r`` of it), −1 for none."""
    d2 = (grid.xc[None, None, :] - p[:, 0, None, None]) ** 2 + (grid.yc[None, :, None] - p[:, 1, None, None]) ** 2
    owner = np.argmin(d2, axis=0)
    inside = np.take_along_axis(d2, owner[None], axis=0)[0] <= r * r
    return np.where(inside, owner, -1).ravel()


def cell_footprints(grid: Grid, rho: np.ndarray, xy, radius_m: float) -> Footprints:
    """The ``cell`` footprints: UAV ``i``'s spray spread over ``V̄_i = V_i ∩ C_i`` (the grid
    centres nearer to it than to any other UAV, ties to the lower index, and within
    ``radius_m`` of it) in proportion to ``max(ρ, 0)`` there.

    With these weights a spray of ``a ≤ M_i = ∫_{V̄_i} ρ`` removes the same fraction ``a / M_i``
    of every cell of ``V̄_i``, so nothing is wasted until the spray exceeds what the cell holds:
    a linear sink on the sensed cell, the reading of the paper's ``f_c(ρ̃, x, y, t)`` that
    matches its ledger (README, *Paper fidelity*, constraint 2). The weights follow ρ, so they are
    rebuilt at every sub-step. A ``V̄_i`` with no pollutant is weighted uniformly (its spray is
    all wasted); one that covers no centre falls back to the cell under the UAV."""
    r = _validate_footprint(radius_m, "cell")
    p = _positions(xy, "footprint xy")
    rho = grid.check_field(rho)
    n = p.shape[0]
    if n == 0:
        return Footprints(grid.shape, (), ())
    label = _sensed_cells(grid, p, r).reshape(grid.shape)
    mass = np.maximum(rho, 0.0)
    boxes, blocks = [], []
    for k in range(n):
        mine = label == k
        rows, cols = np.flatnonzero(mine.any(axis=1)), np.flatnonzero(mine.any(axis=0))
        if rows.size == 0:
            i, j = _cell_under(grid, p[k, 0], p[k, 1])
            boxes.append((j, j + 1, i, i + 1))
            blocks.append(np.ones((1, 1)))
            continue
        j0, j1, i0, i1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
        m = mine[j0:j1, i0:i1]
        w = np.where(m, mass[j0:j1, i0:i1], 0.0)
        total = w.sum()
        if not total > 0:
            w, total = m.astype(float), float(m.sum())
        boxes.append((j0, j1, i0, i1))
        blocks.append(w / total)
    return Footprints(grid.shape, tuple(boxes), tuple(blocks))


class CellSinkOperator:
    """:func:`apply_sinks` with the ``cell`` footprints of UAVs held at ``xy`` over a control
    period, without building them: the sensed cells are labelled once, and each sub-step removes
    ``min(1, a_i / M_i)`` of every cell of ``V̄_i`` (what :func:`cell_footprints`' weights do, to
    roundoff: a test compares the two). Where some UAV's sensed cell covers no centre it falls
    back to building the footprints at every sub-step."""

    def __init__(self, grid: Grid, xy, radius_m: float) -> None:
        self.grid, self.r = grid, _validate_footprint(radius_m, "cell")
        self.xy = _positions(xy, "footprint xy")
        self.n = self.xy.shape[0]
        self.label = _sensed_cells(grid, self.xy, self.r) if self.n else np.full(grid.nx * grid.ny, -1)
        self.cells = np.flatnonzero(self.label >= 0)
        self.owner = self.label[self.cells]
        self.general = self.n > 0 and np.bincount(self.owner, minlength=self.n).min() == 0

    def apply(self, rho: np.ndarray, amounts) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rho = self.grid.check_field(rho)
        a = _check_amounts(amounts, self.n)
        if self.n == 0 or not np.any(a):
            return rho.copy(), np.zeros(self.n), a.copy()
        if self.general:
            return SinkOperator(self.grid, cell_footprints(self.grid, rho, self.xy, self.r)).apply(rho, a)
        area = self.grid.cell_area_m2
        sub = rho.ravel()[self.cells]
        avail = np.maximum(sub, 0.0)
        held = np.bincount(self.owner, weights=avail, minlength=self.n) * area  # M_i
        removed = np.minimum(a, held)
        keep = 1.0 - np.divide(removed, held, out=np.zeros(self.n), where=held > 0)
        new_sub = np.where(sub > 0, sub * keep[self.owner], sub)
        new_sub[(sub > 0) & (a >= held)[self.owner]] = 0.0
        new_rho = rho.copy()
        new_rho.ravel()[self.cells] = new_sub
        return new_rho, removed, a - removed


def _check_amounts(amounts, n: int) -> np.ndarray:
    a = np.asarray(amounts, dtype=float).reshape(-1)
    if a.shape != (n,):
        raise PlumeInputError(f"sink amounts: expected {n} amounts (one per footprint), got {a.shape[0]}")
    if not np.all(np.isfinite(a)) or np.any(a < 0):
        raise PlumeInputError(f"sink amounts: expected finite numbers >= 0, got {a.tolist()}")
    return a


def footprint_boxes(grid: Grid, xy, radius_m: float, kind: str = "gaussian") -> Footprints:
    """Spray footprints of ``n`` UAVs at ``xy (n, 2)`` (metres), on bounding boxes.

    ``kind="gaussian"``: ``∝ exp(−r²/(2σ²))`` with ``σ = radius_m``, truncated at ``3σ``;
    ``kind="disc"``: uniform over the cell centres within ``radius_m``. Each footprint is
    normalised to sum to 1. A footprint that covers no cell centre (e.g. ``radius_m = 0``)
    puts all its weight in the cell containing the (clamped) position. ``kind="cell"`` depends on
    the field: :func:`cell_footprints`.
    """
    r = _validate_footprint(radius_m, kind)
    if kind == "cell":
        raise PlumeInputError("footprint kind 'cell': its weights follow the field, use cell_footprints(grid, rho, xy, radius_m)")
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
            i, j = _cell_under(grid, x, y)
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
        # the amounts last applied, checked: (their bytes, the array, demand per cell or None
        # when they are all zero). The same amounts come at every sub-step of a period, and
        # checking them again cost a tenth of the sub-step
        self._last: tuple[bytes, np.ndarray, np.ndarray | None] | None = None

    def _amounts(self, amounts) -> tuple[np.ndarray, np.ndarray | None]:
        """(the checked amounts, the demand they put on each touched cell, None if all zero)."""
        if (self._last is not None and isinstance(amounts, np.ndarray) and amounts.dtype == np.float64
                and amounts.shape == (self.n,) and amounts.tobytes() == self._last[0]):
            return self._last[1], self._last[2]
        a = _check_amounts(amounts, self.n).copy()
        demand = None
        if self.n and np.any(a):
            demand = np.bincount(self.col, weights=self.vals * a[self.rows], minlength=self.cells.size)
        self._last = (a.tobytes(), a, demand)
        return a, demand

    def apply(self, rho: np.ndarray, amounts) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rho = self.grid.check_field(rho)
        new_rho = rho.copy()
        removed, wasted = self.apply_in_place(new_rho, amounts)
        return new_rho, removed, wasted

    def apply_in_place(self, rho: np.ndarray, amounts) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`apply` on ``rho`` itself (a C-contiguous float ``(ny, nx)`` field the caller
        owns and may see changed); returns ``(removed, wasted)``. The same arithmetic as
        :meth:`apply`, which calls it on a copy."""
        if rho.shape != self.grid.shape or rho.dtype != np.float64 or not rho.flags.c_contiguous or not rho.flags.writeable:
            raise PlumeInputError(f"sink field: expected a writable C-contiguous float64 {self.grid.shape} array, "
                                  f"got {rho.dtype} {rho.shape}")
        a, demand = self._amounts(amounts)
        if demand is None:
            return np.zeros(self.n), a.copy()
        area = self.grid.cell_area_m2
        flat = rho.reshape(-1)
        sub = flat[self.cells]
        avail = np.maximum(sub, 0.0) * area
        removed_c = np.minimum(avail, demand)
        frac = np.divide(removed_c, demand, out=np.zeros_like(demand), where=demand > 0)
        got = np.bincount(self.rows, weights=self.vals * frac[self.col], minlength=self.n)
        removed = a * got
        wasted = a * (self.wsum - got)
        new_sub = sub - removed_c / area
        new_sub[(demand >= avail) & (avail > 0)] = 0.0
        flat[self.cells] = new_sub
        return removed, wasted


def apply_sinks(grid: Grid, rho: np.ndarray, weights, amounts) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Remove neutralizer ``amounts (n,)`` (units, ≥ 0) delivered with footprints ``weights``
    (:class:`Footprints`, an ``(n, ny, nx)`` array, or a prepared :class:`SinkOperator` or
    :class:`CellSinkOperator`)
    from the field ``rho``.

    Returns ``(new_rho, removed (n,), wasted (n,))``; ``removed[i] + wasted[i] == amounts[i]``
    to roundoff. Cells with negative ρ (roundoff) offer no pollutant and are left as they are.
    """
    op = weights if isinstance(weights, (SinkOperator, CellSinkOperator)) else SinkOperator(grid, weights)
    if op.grid.shape != grid.shape:
        raise PlumeInputError(f"sink operator: expected a {grid.shape} grid, got {op.grid.shape}")
    return op.apply(rho, amounts)
