"""The dashboard's heatmap stencil: linear interpolation from the scattered sensors onto its
coarse grid (pure numpy and scipy; :class:`.state.DashboardState` applies it to every snapshot)."""

from __future__ import annotations

import numpy as np

__all__ = ["heat_weights"]


def heat_weights(points_xy: np.ndarray, grid_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation stencil from scattered ``points_xy (S,2)`` to ``grid_xy (G,2)``.

    Returns ``(idx (G,3), w (G,3))`` so that ``f(grid) = Σ_k w[:,k]·v[idx[:,k]]``: barycentric
    weights inside the Delaunay hull, the nearest point outside it (or for < 3 points).
    """
    pts = np.asarray(points_xy, float).reshape(-1, 2)
    g = np.asarray(grid_xy, float).reshape(-1, 2)
    if len(pts) == 0:
        raise ValueError("heat_weights: expected at least one point")
    from scipy.spatial import cKDTree

    nearest = cKDTree(pts).query(g)[1]
    idx = np.repeat(nearest[:, None], 3, axis=1)
    w = np.zeros((len(g), 3))
    w[:, 0] = 1.0
    if len(pts) >= 3:
        from scipy.spatial import Delaunay, QhullError

        try:
            tri = Delaunay(pts)
        except QhullError:  # collinear points: nearest only
            return idx, w
        simplex = tri.find_simplex(g)
        inside = simplex >= 0
        T = tri.transform[simplex[inside]]  # (k, 3, 2)
        b = np.einsum("kij,kj->ki", T[:, :2, :], g[inside] - T[:, 2, :])
        bary = np.column_stack([b, 1.0 - b.sum(1)])
        idx[inside] = tri.simplices[simplex[inside]]
        w[inside] = np.clip(bary, 0.0, 1.0)
        w[inside] /= w[inside].sum(1, keepdims=True)
    return idx, w
