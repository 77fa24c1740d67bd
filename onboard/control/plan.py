"""The two controllers, ``plan_cvt`` (Section 3) and ``plan_consensus`` (Section 4.3).

Both have the signature ``plan(params, ids, pos, vel, stats, adjacency, sprayed) -> Plan``:

- ``ids (n,)`` distinct integer vehicle ids; ``pos``, ``vel`` ``(n, 2)`` (m, m/s);
- ``stats`` the :class:`~onboard.control.cells.CellStats` rows of the same UAVs;
- ``adjacency (n, n)`` bool, ``adjacency[i, j]``: ``i`` holds ``j``'s data (diagonal ignored);
- ``sprayed (n,)`` cumulative neutralizer released (units);
- ``swarm_sprayed (n,)``, keyword, optional: each row's upper bound on the swarm's total so
  far, from its spray ledger (:mod:`onboard.control.ledger`), for the swarm budget;
- ``rows``, keyword, optional: the row indices to plan (``None``: all). ``adjacency`` is then
  ``(len(rows), n)``, its row ``k`` that of UAV ``rows[k]``, and the :class:`Plan` has those
  rows only, in that order, bit for bit the rows of the whole plan. An agent plans its own row
  alone: the other rows of its sub-problem it would throw away (at 64 neighbours they were
  most of its plan's cost).

Locality contract: row ``i`` of every output depends only on row ``i``'s data and the rows
``j`` with ``adjacency[i, j]``. Row ``i`` reads of its neighbours only ``ids``, ``pos``,
``stats.p_total``, ``sprayed`` (swarm budget) and, for an explicit topology, ``stats.centroid``.
An agent calling ``plan`` with itself as row 0 and its neighbours as the other rows gets the
row ``sim`` computes for it: to rounding in general, bit for bit when its neighbours keep the
relative order they have in ``sim``'s arrays.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from .cells import CellStats
from .consensus import (
    row_indices,
    explicit_command,
    in_area,
    leader_command,
    rendezvous_command,
    strongest_in_reach,
)
from .motion import DYNAMICS, cvt_command, limit_and_fence
from .params import ControlInputError, ControlParams
from .spray import spray_rates

__all__ = ["Mode", "Plan", "plan_cvt", "plan_consensus"]

log = logging.getLogger(__name__)


class Mode(IntEnum):
    """Which law drove a row (``Plan.mode``)."""

    HOLD = 0
    """Plain CVT with an empty/zero-mass cell: no pull (centroid = own position)."""
    CVT = 1
    """Plain CVT, (3.2)/(3.4)."""
    FOLLOW = 2
    """Outside the affected area, rendezvous to in-area neighbours (4.4)."""
    LEADER = 3
    """Inside the affected area, (4.6) (pulled toward the strongest UAV in reach, if not itself)."""
    EXPLICIT = 4
    """An explicit topology of ``ControlParams.explicit_topology``, (5.1)."""


@dataclass(frozen=True)
class Plan:
    """Controller output for ``n`` UAVs."""

    setpoint: np.ndarray
    """(n, 2) geofenced position setpoint (m)."""
    velocity: np.ndarray
    """(n, 2) planned velocity ``(setpoint - pos) / dt`` (m/s)."""
    spray_rate: np.ndarray
    """(n,) spray command (units/s, positive), saturated and within budget."""
    in_area: np.ndarray
    """(n,) bool ``P_total_i > k_a``."""
    mode: np.ndarray
    """(n,) int :class:`Mode` codes."""


def _inputs(
    params: ControlParams,
    ids: np.ndarray,
    pos: np.ndarray,
    vel: np.ndarray,
    stats: CellStats,
    adjacency: np.ndarray,
    sprayed: np.ndarray,
    rows=None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    if not isinstance(params, ControlParams):
        raise ControlInputError(f"params: expected ControlParams, got {type(params).__name__}")
    pos = np.asarray(pos, dtype=float)
    if pos.ndim != 2 or pos.shape[1] != 2 or pos.shape[0] == 0:
        raise ControlInputError(f"pos: expected shape (n, 2) with n >= 1, got {pos.shape}")
    n = pos.shape[0]
    ids = np.asarray(ids)
    if ids.shape != (n,) or not np.issubdtype(ids.dtype, np.integer):
        raise ControlInputError(f"ids: expected ({n},) integer vehicle ids, got shape {ids.shape} dtype {ids.dtype}")
    if n > 1 and len(set(ids.tolist())) != n:  # (np.unique costs ten times as much at 64 rows)
        raise ControlInputError(f"ids: expected distinct vehicle ids, got {ids.tolist()}")
    vel = np.asarray(vel, dtype=float)
    if vel.shape != (n, 2):
        raise ControlInputError(f"vel: expected shape ({n}, 2), got {vel.shape}")
    try:
        rows = row_indices(rows, n)
    except ValueError as e:
        raise ControlInputError(str(e)) from None
    adjacency = np.asarray(adjacency)
    r = n if rows is None else rows.size
    if adjacency.shape != (r, n) or adjacency.dtype != bool:
        raise ControlInputError(f"adjacency: expected ({r}, {n}) bool, got shape {adjacency.shape} dtype {adjacency.dtype}")
    sprayed = np.asarray(sprayed, dtype=float)
    if sprayed.shape != (n,):
        raise ControlInputError(f"sprayed: expected shape ({n},), got {sprayed.shape}")
    if not isinstance(stats, CellStats):
        raise ControlInputError(f"stats: expected CellStats, got {type(stats).__name__}")
    if stats.centroid.shape != (n, 2) or any(
        getattr(stats, f).shape != (n,) for f in ("mass", "p_total", "mean_rho", "count")
    ):
        raise ControlInputError(f"stats: expected CellStats with {n} rows, got centroid shape {stats.centroid.shape}")
    if params.budget_mode == "swarm" and n > params.n_swarm:
        raise ControlInputError(f"pos: {n} UAVs but ControlParams.n_swarm is {params.n_swarm} (swarm budget share)")
    return ids, pos, vel, adjacency, sprayed, rows


def _rows_of(stats: CellStats, pos: np.ndarray, vel: np.ndarray, rows: np.ndarray | None):
    """The statistics, positions and velocities of the rows planned (all when ``rows`` is None)."""
    if rows is None:
        return stats, pos, vel
    return stats.take(rows), pos[rows], vel[rows]


def _finish(
    params: ControlParams,
    u: np.ndarray,
    pos: np.ndarray,
    vel: np.ndarray,
    stats: CellStats,
    adjacency: np.ndarray,
    sprayed: np.ndarray,
    inside: np.ndarray,
    mode: np.ndarray,
    swarm_sprayed: np.ndarray | None = None,
    rows: np.ndarray | None = None,
) -> Plan:
    """The rest of a plan, row by row: ``u``, ``pos``, ``vel``, ``stats``, ``inside`` and
    ``mode`` are of the rows planned; ``sprayed`` and ``swarm_sprayed`` of all ``n``."""
    v_des = DYNAMICS[params.dynamics](u, vel, params.k_d, params.dt_s)
    setpoint, velocity = limit_and_fence(
        v_des, pos, vel, params.dt_s, params.max_speed_mps, params.max_accel_mps2,
        params.fence_lo_m, params.fence_hi_m,
    )
    if swarm_sprayed is not None:
        swarm_sprayed = np.asarray(swarm_sprayed, dtype=float)
        if swarm_sprayed.shape != np.shape(sprayed):
            raise ControlInputError(f"swarm_sprayed: expected shape {np.shape(sprayed)}, got {swarm_sprayed.shape}")
    rate = spray_rates(params, stats, sprayed, adjacency, swarm_sprayed, rows)
    return Plan(setpoint=setpoint, velocity=velocity, spray_rate=rate, in_area=inside, mode=mode)


def _cvt_modes(stats: CellStats) -> np.ndarray:
    return np.where(np.asarray(stats.mass) > 0, int(Mode.CVT), int(Mode.HOLD)).astype(np.int8)


def plan_cvt(
    params: ControlParams,
    ids: np.ndarray,
    pos: np.ndarray,
    vel: np.ndarray,
    stats: CellStats,
    adjacency: np.ndarray,
    sprayed: np.ndarray,
    *,
    swarm_sprayed: np.ndarray | None = None,
    rows=None,
) -> Plan:
    """Plain CVT: ``u_i = -k_p (p_i - p̄_i)`` (3.2) or as an acceleration with ``-k_d v`` (3.4); spray (3.5)."""
    ids, pos, vel, adjacency, sprayed, rows = _inputs(params, ids, pos, vel, stats, adjacency, sprayed, rows)
    mine, my_pos, my_vel = _rows_of(stats, pos, vel, rows)
    u = cvt_command(my_pos, mine.centroid, params.k_p)
    inside = in_area(mine.p_total, params.k_a)
    return _finish(params, u, my_pos, my_vel, mine, adjacency, sprayed, inside, _cvt_modes(mine), swarm_sprayed, rows)


def plan_consensus(
    params: ControlParams,
    ids: np.ndarray,
    pos: np.ndarray,
    vel: np.ndarray,
    stats: CellStats,
    adjacency: np.ndarray,
    sprayed: np.ndarray,
    *,
    swarm_sprayed: np.ndarray | None = None,
    rows=None,
) -> Plan:
    """Consensus-based CVT (Section 4.3).

    With ``in_area_i = P_total_i > k_a`` and ``K_i = {i} ∪ N(i)``:

    - ``i`` inside (leader): (4.6) ``u_i = -k_p (p_i - p̄_i) - k_c (p_i - p_j)`` with ``j`` the
      UAV of highest ``P_total`` in ``K_i`` (ties to the lowest id); pure CVT if that is ``i``;
    - ``i`` outside with in-area neighbours (follower): rendezvous (4.4)
      ``u_i = -Σ_{j ∈ N(i) inside} k_c (p_i - p_j)``;
    - otherwise plain CVT (3.2), which holds still where the cell is empty.

    An explicit topology entry (5.1) replaces this for the rows that see the whole swarm
    with exactly that entry's in-area set. Second order: ``u`` is the acceleration, with
    ``-k_d v``. Spraying as in :func:`plan_cvt`.
    """
    ids, pos, vel, adjacency, sprayed, rows = _inputs(params, ids, pos, vel, stats, adjacency, sprayed, rows)
    every_inside = in_area(stats.p_total, params.k_a)  # (n,): whom a row may follow
    mine, my_pos, my_vel = _rows_of(stats, pos, vel, rows)
    inside = every_inside if rows is None else every_inside[rows]
    u_cvt = cvt_command(my_pos, mine.centroid, params.k_p)
    u_follow, has_leader = rendezvous_command(pos, adjacency, every_inside, params.k_c, rows)
    best = strongest_in_reach(ids, stats.p_total, adjacency, rows)
    u_lead = leader_command(pos, stats.centroid, best, params.k_p, params.k_c, rows)

    follow = ~inside & has_leader
    u = np.where(inside[:, None], u_lead, np.where(follow[:, None], u_follow, u_cvt))
    mode = np.where(inside, int(Mode.LEADER), np.where(follow, int(Mode.FOLLOW), _cvt_modes(mine))).astype(np.int8)

    if params.explicit_topology:
        u_exp, use = explicit_command(params, ids, pos, stats.centroid, adjacency, every_inside, rows)
        u = np.where(use[:, None], u_exp, u)
        mode = np.where(use, int(Mode.EXPLICIT), mode).astype(np.int8)
    return _finish(params, u, my_pos, my_vel, mine, adjacency, sprayed, inside, mode, swarm_sprayed, rows)
