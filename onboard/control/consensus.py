"""Information graph and consensus terms (paper Section 4).

``adjacency[i, j]`` is True when UAV ``i`` receives UAV ``j``'s data (``g_ij`` of (4.2)); the
diagonal is ignored. ``K_i = {i} ∪ N(i)``. Every function here computes row ``i`` from row
``i`` of the adjacency and the rows it selects only (the locality contract of
``onboard.control``). Sums over neighbours are accumulated sequentially in row order, so a
sub-problem that keeps the neighbours in the same relative order gives bit-identical rows.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from .params import ControlParams

__all__ = [
    "adjacency_from_range",
    "in_range_of",
    "neighbour_sum",
    "consensus_command",
    "in_area",
    "rendezvous_command",
    "strongest_in_reach",
    "leader_command",
    "explicit_command",
]

log = logging.getLogger(__name__)


def _within(dx: np.ndarray, dy: np.ndarray, r: float) -> np.ndarray:
    """``dx² + dy² <= r²`` (``dx`` and ``dy`` are overwritten): the one distance test of
    :func:`adjacency_from_range` and :func:`in_range_of`, so both give the same bits."""
    dx *= dx
    dy *= dy
    dx += dy
    return dx <= r * r


def adjacency_from_range(pos: np.ndarray, comm_range_m: float) -> np.ndarray:
    """``(n, n)`` bool: ``|p_i - p_j| <= comm_range_m`` for ``i != j`` (symmetric, no self loops)."""
    p = np.asarray(pos, dtype=float)
    r = float(comm_range_m)
    if math.isinf(r) and r > 0:
        return ~np.eye(p.shape[0], dtype=bool)
    adj = _within(np.subtract.outer(p[:, 0], p[:, 0]), np.subtract.outer(p[:, 1], p[:, 1]), r)
    np.fill_diagonal(adj, False)
    return adj


def in_range_of(pos: np.ndarray, i: int, comm_range_m: float) -> np.ndarray:
    """Row ``i`` of :func:`adjacency_from_range`, without the other rows: ``(n,)`` bool,
    ``False`` at ``i``."""
    p = np.asarray(pos, dtype=float)
    r = float(comm_range_m)
    if math.isinf(r) and r > 0:
        row = np.ones(p.shape[0], dtype=bool)
    else:
        row = _within(p[i, 0] - p[:, 0], p[i, 1] - p[:, 1], r)
    row[i] = False
    return row


def _off_diagonal(mask: np.ndarray) -> np.ndarray:
    m = np.array(mask, dtype=bool)
    np.fill_diagonal(m, False)
    return m


def neighbour_sum(mask: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``Σ_{j: mask[i, j]} values[j]`` per row ``i`` (diagonal ignored), summed in row order.

    ``values`` is ``(n,)`` or ``(n, k)``. The sum runs sequentially over ``j`` (an axis-0
    reduction), so exact zeros for the rows a sub-problem leaves out do not change it.
    """
    m = _off_diagonal(mask)
    v = np.asarray(values, dtype=float)
    mt = np.ascontiguousarray(m.T)  # (j, i)
    if v.ndim == 1:
        return np.where(mt, v[:, None], 0.0).sum(axis=0)
    return np.where(mt[:, :, None], v[:, None, :], 0.0).sum(axis=0)


def consensus_command(pos: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Law (4.2)/(4.4): ``u_i = -Σ_j w_ij (p_i - p_j)`` for a weight matrix ``w = g_ij k_ij`` ``(n, n)``.

    The diagonal is ignored. Rows use differences ``p_j - p_i`` accumulated in row order.
    """
    p = np.asarray(pos, dtype=float)
    w = np.array(weights, dtype=float)
    np.fill_diagonal(w, 0.0)
    rows, cols = np.nonzero(w)  # row-major: for each i, j increasing
    n = p.shape[0]
    ww = w[rows, cols]
    ux = np.bincount(rows, weights=ww * (p[cols, 0] - p[rows, 0]), minlength=n)
    uy = np.bincount(rows, weights=ww * (p[cols, 1] - p[rows, 1]), minlength=n)
    return np.column_stack([ux, uy])


def in_area(p_total: np.ndarray, k_a: float) -> np.ndarray:
    """Affected-area flag of Section 4.3: ``P_total_i > k_a``."""
    return np.asarray(p_total, dtype=float) > k_a


def rendezvous_command(
    pos: np.ndarray, adjacency: np.ndarray, inside: np.ndarray, k_c: float
) -> tuple[np.ndarray, np.ndarray]:
    """Multi-leader rendezvous (4.4): ``u_i = -Σ_{j ∈ N(i), inside_j} k_c (p_i - p_j)``.

    Returns ``(u (n, 2), has_leader (n,))``; ``has_leader[i]`` says some neighbour is inside.
    """
    lead = _off_diagonal(adjacency) & np.asarray(inside, dtype=bool)[None, :]
    return consensus_command(pos, lead * float(k_c)), lead.any(axis=1)


def strongest_in_reach(ids: np.ndarray, p_total: np.ndarray, adjacency: np.ndarray) -> np.ndarray:
    """Row of the UAV with the highest ``P_total`` in ``K_i = {i} ∪ N(i)``, ties to the lowest id, ``(n,)``."""
    n = p_total.shape[0]
    reach = np.array(adjacency, dtype=bool)
    np.fill_diagonal(reach, True)
    q = np.where(reach, np.asarray(p_total, dtype=float)[None, :], -np.inf)
    best = q.max(axis=1)
    rank = np.empty(n, dtype=np.intp)
    rank[np.argsort(np.asarray(ids), kind="stable")] = np.arange(n)
    cand = reach & (q == best[:, None])
    return np.where(cand, rank[None, :], n).argmin(axis=1)


def leader_command(
    pos: np.ndarray, centroid: np.ndarray, best: np.ndarray, k_p: float, k_c: float
) -> np.ndarray:
    """Law (4.6) with ``g_ij = 1`` only for ``j = best[i]``: ``u_i = -k_p (p_i - p̄_i) - k_c (p_i - p_best)``.

    When ``best[i] == i`` the pull is zero and this is plain CVT (3.2).
    """
    p = np.asarray(pos, dtype=float)
    u = -k_p * (p - np.asarray(centroid, dtype=float))
    pull = k_c * (p[best] - p)  # exactly zero where best[i] == i
    return u + pull


def explicit_command(
    params: ControlParams,
    ids: np.ndarray,
    pos: np.ndarray,
    centroid: np.ndarray,
    adjacency: np.ndarray,
    inside: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """The paper's explicit switching topologies (5.1): ``U = k_p (L1 P - L2 P̄)``, run as printed.

    A row uses an entry of ``params.explicit_topology`` when ``K_i`` holds every vehicle of
    ``params.vehicle_order`` and the set of in-area vehicles in ``K_i`` equals the entry's
    ``inside``; other rows get ``use = False`` (the caller falls back to the derived graph).
    Returns ``(u (n, 2), use (n,))``; rows of ``u`` with ``use = False`` are zero.
    """
    n = pos.shape[0]
    u = np.zeros((n, 2))
    use = np.zeros(n, dtype=bool)
    order = params.vehicle_order
    if not params.explicit_topology or not order:
        return u, use
    ids = np.asarray(ids)
    row_of = {int(v): r for r, v in enumerate(ids.tolist())}
    if any(v not in row_of for v in order):
        return u, use
    rows_ord = np.array([row_of[v] for v in order], dtype=np.intp)  # (N,)
    col_of_row = np.full(n, -1, dtype=np.intp)
    col_of_row[rows_ord] = np.arange(len(order))

    reach = np.array(adjacency, dtype=bool)
    np.fill_diagonal(reach, True)
    inside = np.asarray(inside, dtype=bool)
    covered = reach[:, rows_ord].all(axis=1) & (col_of_row >= 0)
    extra_inside = inside & (col_of_row < 0)
    covered &= ~(reach & extra_inside[None, :]).any(axis=1)
    if not covered.any():
        return u, use

    inside_ord = inside[rows_ord]
    for entry in params.explicit_topology:
        want = np.array([v in entry.inside for v in order], dtype=bool)
        if np.array_equal(inside_ord, want):
            break
    else:
        return u, use

    r = np.nonzero(covered)[0]
    a = col_of_row[r]
    p_ord = np.asarray(pos, dtype=float)[rows_ord]  # (N, 2)
    c_ord = np.asarray(centroid, dtype=float)[rows_ord]
    # Σ_b L[a, b] x_b, accumulated sequentially over b (axis-0 reduction of (N, r, 2)).
    l1 = np.ascontiguousarray(entry.L1[a].T)[:, :, None]
    l2 = np.ascontiguousarray(entry.L2[a].T)[:, :, None]
    term1 = (l1 * p_ord[:, None, :]).sum(axis=0)
    term2 = (l2 * c_ord[:, None, :]).sum(axis=0)
    u[r] = params.k_p * (term1 - term2)
    use[r] = True
    return u, use
