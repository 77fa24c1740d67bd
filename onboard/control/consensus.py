"""Information graph and consensus terms (paper Section 4).

``adjacency[i, j]`` is True when UAV ``i`` receives UAV ``j``'s data (``g_ij`` of (4.2)); the
diagonal is ignored. ``K_i = {i} ∪ N(i)``. Every function here computes row ``i`` from row
``i`` of the adjacency and the rows it selects only (the locality contract of
``onboard.control``). Sums over neighbours are accumulated sequentially in row order, so a
sub-problem that keeps the neighbours in the same relative order gives bit-identical rows.

The functions that read the adjacency also take ``rows``: the row indices (of the ``n`` UAVs)
wanted, with ``adjacency`` then ``(len(rows), n)``, its row ``k`` that of UAV ``rows[k]``. An
agent asks for its own row only, and its plan costs what one row costs, not ``n`` of them: the
same arithmetic on fewer rows, so the same bits. ``rows=None`` is every row, ``adjacency``
``(n, n)``.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from .params import ControlParams

__all__ = [
    "row_indices",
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


def row_indices(rows, n: int) -> np.ndarray | None:
    """``rows`` (see the module docstring) checked: ``None`` for every row, else distinct
    indices in ``[0, n)`` as an ``intp`` array."""
    if rows is None:
        return None
    if type(rows) is np.ndarray and rows.dtype == np.intp and rows.shape == (1,):  # an agent's own row
        if not 0 <= rows[0] < n:
            raise ValueError(f"rows: expected distinct row indices in [0, {n}), got {rows.tolist()}")
        return rows
    r = np.asarray(rows)
    if r.ndim != 1 or not np.issubdtype(r.dtype, np.integer) or (r.size and (r.min() < 0 or r.max() >= n)) \
            or len(set(r.tolist())) != r.size:
        raise ValueError(f"rows: expected distinct row indices in [0, {n}), got {np.asarray(rows).tolist()}")
    return r.astype(np.intp, copy=False)


def _set_own(m: np.ndarray, rows: np.ndarray | None, value) -> np.ndarray:
    """Set, in place, the cells of ``m`` (``(r, n)``) where a row meets its own UAV: the
    diagonal of a square ``m`` when ``rows`` is None. Returns ``m``."""
    if rows is None:
        np.fill_diagonal(m, value)
    else:
        m[np.arange(rows.size), rows] = value
    return m


def _off_diagonal(mask: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
    return _set_own(np.array(mask, dtype=bool), rows, False)


def neighbour_sum(mask: np.ndarray, values: np.ndarray, rows=None) -> np.ndarray:
    """``Σ_{j: mask[i, j]} values[j]`` per row ``i`` (its own UAV ignored), summed in row order.

    ``values`` is ``(n,)`` or ``(n, k)``; ``mask`` ``(n, n)``, or ``(len(rows), n)`` for the
    ``rows`` asked for. The sum runs sequentially over ``j`` (an axis-0 reduction over several
    columns; for one column an accumulation, since numpy sums a lone column pairwise, in
    another order), so exact zeros for the rows a sub-problem leaves out do not change it.
    """
    m = _off_diagonal(mask, row_indices(rows, np.shape(mask)[1]))
    v = np.asarray(values, dtype=float)
    mt = np.ascontiguousarray(m.T)  # (j, i)
    if v.ndim == 1:
        terms = np.where(mt, v[:, None], 0.0)
    else:
        terms = np.where(mt[:, :, None], v[:, None, :], 0.0)
    if terms.shape[1] == 1:
        return np.add.accumulate(terms, axis=0)[-1]
    return terms.sum(axis=0)  # (the whole (n, n) accumulation would cost n times the memory)


def consensus_command(pos: np.ndarray, weights: np.ndarray, rows=None) -> np.ndarray:
    """Law (4.2)/(4.4): ``u_i = -Σ_j w_ij (p_i - p_j)`` for a weight matrix ``w = g_ij k_ij``
    ``(n, n)``, or ``(len(rows), n)`` for the ``rows`` asked for (then ``(len(rows), 2)``).

    A row's own UAV is ignored. Rows use differences ``p_j - p_i`` accumulated in row order.
    """
    p = np.asarray(pos, dtype=float)
    w = np.array(weights, dtype=float)
    rows = row_indices(rows, p.shape[0])
    _set_own(w, rows, 0.0)
    r, cols = np.nonzero(w)  # row-major: for each row, j increasing
    own = r if rows is None else rows[r]
    ww = w[r, cols]
    ux = np.bincount(r, weights=ww * (p[cols, 0] - p[own, 0]), minlength=w.shape[0])
    uy = np.bincount(r, weights=ww * (p[cols, 1] - p[own, 1]), minlength=w.shape[0])
    return np.column_stack([ux, uy])


def in_area(p_total: np.ndarray, k_a: float) -> np.ndarray:
    """Affected-area flag of Section 4.3: ``P_total_i > k_a``."""
    return np.asarray(p_total, dtype=float) > k_a


def rendezvous_command(
    pos: np.ndarray, adjacency: np.ndarray, inside: np.ndarray, k_c: float, rows=None
) -> tuple[np.ndarray, np.ndarray]:
    """Multi-leader rendezvous (4.4): ``u_i = -Σ_{j ∈ N(i), inside_j} k_c (p_i - p_j)``.

    Returns ``(u (n, 2), has_leader (n,))``; ``has_leader[i]`` says some neighbour is inside
    (``len(rows)`` rows for the ``rows`` asked for; ``inside`` is always ``(n,)``).
    """
    rows = row_indices(rows, np.shape(pos)[0])
    lead = _off_diagonal(adjacency, rows) & np.asarray(inside, dtype=bool)[None, :]
    return consensus_command(pos, lead * float(k_c), rows), lead.any(axis=1)


def strongest_in_reach(ids: np.ndarray, p_total: np.ndarray, adjacency: np.ndarray, rows=None) -> np.ndarray:
    """Row of the UAV with the highest ``P_total`` in ``K_i = {i} ∪ N(i)``, ties to the lowest id, ``(n,)``
    (``(len(rows),)`` for the ``rows`` asked for, each an index into the ``n`` UAVs)."""
    n = p_total.shape[0]
    rows = row_indices(rows, n)
    reach = np.array(adjacency, dtype=bool)
    _set_own(reach, rows, True)
    q = np.where(reach, np.asarray(p_total, dtype=float)[None, :], -np.inf)
    best = q.max(axis=1)
    rank = np.empty(n, dtype=np.intp)
    rank[np.argsort(np.asarray(ids), kind="stable")] = np.arange(n)
    cand = reach & (q == best[:, None])
    return np.where(cand, rank[None, :], n).argmin(axis=1)


def leader_command(
    pos: np.ndarray, centroid: np.ndarray, best: np.ndarray, k_p: float, k_c: float, rows=None
) -> np.ndarray:
    """Law (4.6) with ``g_ij = 1`` only for ``j = best[i]``: ``u_i = -k_p (p_i - p̄_i) - k_c (p_i - p_best)``.

    When ``best[i] == i`` the pull is zero and this is plain CVT (3.2). ``pos`` and
    ``centroid`` are ``(n, 2)``; for the ``rows`` asked for, ``best`` and the result have
    ``len(rows)`` rows.
    """
    p_all = np.asarray(pos, dtype=float)
    rows = row_indices(rows, p_all.shape[0])
    p = p_all if rows is None else p_all[rows]
    c = np.asarray(centroid, dtype=float)
    u = -k_p * (p - (c if rows is None else c[rows]))
    pull = k_c * (p_all[best] - p)  # exactly zero where best[i] == i
    return u + pull


def explicit_command(
    params: ControlParams,
    ids: np.ndarray,
    pos: np.ndarray,
    centroid: np.ndarray,
    adjacency: np.ndarray,
    inside: np.ndarray,
    rows=None,
) -> tuple[np.ndarray, np.ndarray]:
    """The paper's explicit switching topologies (5.1): ``U = k_p (L1 P - L2 P̄)``, run as printed.

    A row uses an entry of ``params.explicit_topology`` when ``K_i`` holds every vehicle of
    ``params.vehicle_order`` and the set of in-area vehicles in ``K_i`` equals the entry's
    ``inside``; other rows get ``use = False`` (the caller falls back to the derived graph).
    Returns ``(u (n, 2), use (n,))`` (``len(rows)`` rows for the ``rows`` asked for); rows of
    ``u`` with ``use = False`` are zero.
    """
    n = pos.shape[0]
    rows = row_indices(rows, n)
    own = np.arange(n) if rows is None else rows
    u = np.zeros((own.size, 2))
    use = np.zeros(own.size, dtype=bool)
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
    _set_own(reach, rows, True)
    inside = np.asarray(inside, dtype=bool)
    covered = reach[:, rows_ord].all(axis=1) & (col_of_row[own] >= 0)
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
    a = col_of_row[own[r]]
    p_ord = np.asarray(pos, dtype=float)[rows_ord]  # (N, 2)
    c_ord = np.asarray(centroid, dtype=float)[rows_ord]
    # Σ_b L[a, b] x_b, accumulated sequentially over b (an accumulation along axis 0 of
    # (N, r, 2): the same order for one row as for many)
    l1 = np.ascontiguousarray(entry.L1[a].T)[:, :, None]
    l2 = np.ascontiguousarray(entry.L2[a].T)[:, :, None]
    term1 = np.add.accumulate(l1 * p_ord[:, None, :], axis=0)[-1]
    term2 = np.add.accumulate(l2 * c_ord[:, None, :], axis=0)[-1]
    u[r] = params.k_p * (term1 - term2)
    use[r] = True
    return u, use
