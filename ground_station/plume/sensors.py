"""Static pollution sensors read from the plume field.

The paper's Section 5 uses a 29x29 mesh evenly spaced in the open unit square
(:func:`sprayswarm.layout.grid_positions`: every process knows where the sensors are). A
sensor reads the field by bilinear interpolation between cell centres (clamped at the
walls), plus optional seeded Gaussian noise (readings are clipped at 0); a failed sensor
reads NaN.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from .grid import Grid, PlumeInputError

__all__ = ["Sampler", "sample", "SensorMesh"]

log = logging.getLogger(__name__)


class Sampler:
    """Precomputed bilinear interpolation of fields on ``grid`` at fixed points ``(S, 2)``."""

    def __init__(self, grid: Grid, points_xy) -> None:
        pts = np.asarray(points_xy, dtype=float)
        if pts.ndim == 1 and pts.shape == (2,):
            pts = pts.reshape(1, 2)
        if pts.ndim != 2 or pts.shape[1] != 2:
            raise PlumeInputError(f"sample points: expected shape (S, 2) (east_m, north_m), got {pts.shape}")
        if not np.all(np.isfinite(pts)):
            raise PlumeInputError("sample points: expected finite coordinates")
        self.grid = grid
        self.points_xy = pts
        rows, cols, w = grid.bilinear_stencil(pts)
        self._flat = rows * grid.nx + cols  # (S, 4)
        self._w = w

    def __call__(self, rho: np.ndarray) -> np.ndarray:
        """Field values at the points, shape ``(S,)``."""
        rho = self.grid.check_field(rho)
        return np.einsum("sk,sk->s", rho.ravel()[self._flat], self._w)


def sample(grid: Grid, rho: np.ndarray, points_xy) -> np.ndarray:
    """Bilinear interpolation of ``rho`` at ``points_xy (S, 2)`` on cell centres, clamped at
    the walls. For repeated reads at fixed points, build a :class:`Sampler` once."""
    return Sampler(grid, points_xy)(rho)


class SensorMesh:
    """Sensors at fixed ``positions (S, 2)`` with Gaussian noise ``noise_std`` (density units)
    and a failure mask ``failed`` (bool mask of length S, or a list of indices).

    A reading below ``detection_limit`` (density units, a sensor's limit of detection) or below
    ``roundoff_floor`` times the field's largest value reads 0. The second is not physics: far
    from the plume the solver's field is its roundoff (about 1e-17 of the peak) until the real
    tail outgrows it, and a controller that steers by readings of that size steers by the last
    bits of the arithmetic, which differ between CPUs and libraries (README, *Paper fidelity*,
    *Numerics*). Zero for both reads everything as it is."""

    def __init__(self, positions, noise_std: float = 0.0, failed=None, detection_limit: float = 0.0,
                 roundoff_floor: float = 0.0) -> None:
        pos = np.asarray(positions, dtype=float)
        if pos.ndim != 2 or pos.shape[1] != 2 or not np.all(np.isfinite(pos)):
            raise PlumeInputError(f"sensor positions: expected finite array of shape (S, 2), got shape {pos.shape}")
        for name, v in (("noise_std", noise_std), ("detection_limit", detection_limit), ("roundoff_floor", roundoff_floor)):
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v) or v < 0:
                raise PlumeInputError(f"sensor {name}: expected a finite number >= 0, got {v!r}")
        S = pos.shape[0]
        mask = np.zeros(S, dtype=bool)
        if failed is not None:
            f = np.asarray(failed)
            if f.dtype == bool:
                if f.shape != (S,):
                    raise PlumeInputError(f"sensor failed mask: expected {S} booleans, got shape {f.shape}")
                mask = f.copy()
            else:
                idx = f.astype(np.intp).reshape(-1) if f.size else np.zeros(0, np.intp)
                if f.size and (not np.issubdtype(f.dtype, np.integer) or idx.min() < 0 or idx.max() >= S):
                    raise PlumeInputError(f"sensor failed indices: expected integers in [0, {S}), got {f.tolist()}")
                mask[idx] = True
        self.positions = pos
        self.noise_std = float(noise_std)
        self.detection_limit = float(detection_limit)
        self.roundoff_floor = float(roundoff_floor)
        self.failed = mask
        self._samplers: dict[Grid, Sampler] = {}

    def __len__(self) -> int:
        return self.positions.shape[0]

    @staticmethod
    def random_failures(S: int, fraction: float, rng: np.random.Generator) -> np.ndarray:
        """Bool mask of length ``S`` with ``round(fraction·S)`` failed sensors drawn by ``rng``."""
        if not (0.0 <= fraction <= 1.0):
            raise PlumeInputError(f"sensor failure fraction: expected a number in [0, 1], got {fraction!r}")
        mask = np.zeros(S, dtype=bool)
        mask[rng.choice(S, size=int(round(fraction * S)), replace=False)] = True
        return mask

    def true_values(self, grid: Grid, rho: np.ndarray) -> np.ndarray:
        """Noise-free field values at all sensors (failures ignored), shape ``(S,)``."""
        s = self._samplers.get(grid)
        if s is None:
            s = self._samplers[grid] = Sampler(grid, self.positions)
        return s(rho)

    def read(self, grid: Grid, rho: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """Readings ``(S,)``: bilinear value plus ``N(0, noise_std²)`` noise drawn from ``rng``,
        clipped at 0, and 0 below the detection limit or the roundoff floor; NaN for failed
        sensors. ``rng`` may be None only when ``noise_std == 0``."""
        v = self.true_values(grid, rho)
        if self.noise_std > 0:
            if rng is None:
                raise PlumeInputError("SensorMesh.read: noise_std > 0 needs a seeded numpy Generator rng")
            v = np.maximum(v + rng.normal(0.0, self.noise_std, size=v.shape), 0.0)
        v = v.copy()
        floor = self.detection_limit
        if self.roundoff_floor > 0:
            floor = max(floor, self.roundoff_floor * float(np.max(rho)))
        if floor > 0:
            v[v < floor] = 0.0
        v[self.failed] = np.nan
        return v
