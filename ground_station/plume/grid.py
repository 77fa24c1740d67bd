"""Cell-centred finite-volume grid on the mission rectangle ``[0, W] x [0, H]`` (metres).

Density fields live on this grid as arrays of shape ``(ny, nx)``: the row index is
north, the column index is east. Cell ``(j, i)`` has its centre at
``(xc[i], yc[j]) = ((i + 0.5) dx, (j + 0.5) dy)``. The grid resolution is
independent of the sensor mesh.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

__all__ = ["Grid", "PlumeInputError"]

log = logging.getLogger(__name__)


class PlumeInputError(ValueError):
    """Bad input to the plume simulator; the message names the field and what was expected."""


@dataclass(frozen=True)
class Grid:
    """Uniform cell-centred grid with ``nx`` cells east and ``ny`` cells north."""

    width_m: float
    height_m: float
    nx: int
    ny: int

    def __post_init__(self) -> None:
        for name in ("width_m", "height_m"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise TypeError(f"Grid.{name}: expected a positive number, got {v!r}")
            if not math.isfinite(v) or v <= 0:
                raise PlumeInputError(f"Grid.{name}: expected a finite number > 0, got {v!r}")
            object.__setattr__(self, name, float(v))
        for name in ("nx", "ny"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise TypeError(f"Grid.{name}: expected an integer >= 1, got {v!r}")
            if v < 1:
                raise PlumeInputError(f"Grid.{name}: expected an integer >= 1, got {v!r}")
            object.__setattr__(self, name, int(v))

    @property
    def shape(self) -> tuple[int, int]:
        """Array shape of a field, ``(ny, nx)``."""
        return (self.ny, self.nx)

    @property
    def dx(self) -> float:
        """Cell width east, metres."""
        return self.width_m / self.nx

    @property
    def dy(self) -> float:
        """Cell height north, metres."""
        return self.height_m / self.ny

    @property
    def cell_area_m2(self) -> float:
        """Area of one cell, m²; the mass in a cell is ``rho * cell_area_m2``."""
        return self.dx * self.dy

    @cached_property
    def xc(self) -> np.ndarray:
        """Cell-centre east coordinates, shape ``(nx,)``, metres."""
        out = (np.arange(self.nx) + 0.5) * self.dx
        out.setflags(write=False)
        return out

    @cached_property
    def yc(self) -> np.ndarray:
        """Cell-centre north coordinates, shape ``(ny,)``, metres."""
        out = (np.arange(self.ny) + 0.5) * self.dy
        out.setflags(write=False)
        return out

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """``(X, Y)`` cell-centre coordinates, each of shape ``(ny, nx)``."""
        return np.meshgrid(self.xc, self.yc, indexing="xy")

    def zeros(self) -> np.ndarray:
        """A zero density field of shape ``(ny, nx)``."""
        return np.zeros(self.shape)

    def mass(self, rho: np.ndarray) -> float:
        """Total mass ``P = ∫_Ω ρ`` of a field (sum times cell area)."""
        return float(np.sum(rho) * self.cell_area_m2)

    def check_field(self, rho: np.ndarray, name: str = "rho") -> np.ndarray:
        """Return ``rho`` as a float array, raising PlumeInputError if its shape is not ``(ny, nx)``."""
        arr = np.asarray(rho, dtype=float)
        if arr.shape != self.shape:
            raise PlumeInputError(f"{name}: expected shape (ny, nx) = {self.shape}, got {arr.shape}")
        return arr

    def fractional_index(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Fractional cell-centre indices ``(fx, fy)`` of points ``(n, 2)``, clamped to the
        centre range ``[0, nx-1] x [0, ny-1]`` (so points between a wall and the first
        centre take that centre's value)."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        fx = np.clip(xy[:, 0] / self.dx - 0.5, 0.0, self.nx - 1)
        fy = np.clip(xy[:, 1] / self.dy - 0.5, 0.0, self.ny - 1)
        return fx, fy

    def bilinear_stencil(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cloud-in-cell stencil of points ``(n, 2)`` on cell centres, clamped at the walls.

        Returns ``(rows (n, 4), cols (n, 4), weights (n, 4))``; each row of weights is
        non-negative and sums to 1 (to roundoff).
        """
        fx, fy = self.fractional_index(xy)
        i0 = np.minimum(np.floor(fx).astype(np.intp), max(self.nx - 2, 0))
        j0 = np.minimum(np.floor(fy).astype(np.intp), max(self.ny - 2, 0))
        i1 = np.minimum(i0 + 1, self.nx - 1)
        j1 = np.minimum(j0 + 1, self.ny - 1)
        wx = fx - i0
        wy = fy - j0
        rows = np.stack([j0, j0, j1, j1], axis=1)
        cols = np.stack([i0, i1, i0, i1], axis=1)
        w = np.stack([(1 - wx) * (1 - wy), wx * (1 - wy), (1 - wx) * wy, wx * wy], axis=1)
        return rows, cols, w
