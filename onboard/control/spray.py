"""Neutralizer spraying (paper (3.5)) with saturation and spray budgets.

Rates are **positive** neutralizer units per second (the paper writes them negative).

1. Proportional law (3.5): ``rate_i = k_pr · mean ρ over V̄_i``, clipped to ``[0, max_spray_rate]``
   (with ``ControlParams.spray_law = "mass"``, ``k_pr · P_total_i``).
2. Budget (``ControlParams.budget_mode``, the paper's ``k_s``), looked up in :data:`BUDGETS`:

   - ``"none"``: no cap.
   - ``"per_uav"``: ``rate_i <= max(k_s - sprayed_i, 0) / dt``: UAV ``i`` never releases more
     than ``k_s`` in total (``k_s`` is a tank size).
   - ``"swarm"``: with ``seen_i = Σ_{j ∈ {i} ∪ N(i)} sprayed_j``,
     ``rate_i <= max(k_s - seen_i, 0) / (n_swarm dt)``. This is a conservative equal share:
     when every UAV sees every other's cumulative spray, each tick the swarm releases at most
     what is left, so the swarm total never exceeds ``k_s`` (it approaches it
     geometrically). Limitation: with a partial graph a UAV underestimates what was sprayed,
     so the swarm total may then exceed ``k_s``; a per-UAV tank is the hard limit.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import numpy as np

from .cells import CellStats
from .consensus import neighbour_sum, row_indices
from .params import ControlParams

__all__ = ["proportional_rate", "no_budget", "per_uav_budget", "swarm_budget", "BUDGETS", "spray_rates"]

log = logging.getLogger(__name__)


def proportional_rate(mean_rho: np.ndarray, k_pr: float, max_spray_rate: float) -> np.ndarray:
    """Law (3.5) with saturation: ``clip(k_pr · mean_rho, 0, max_spray_rate)`` (units/s)."""
    return np.clip(k_pr * np.asarray(mean_rho, dtype=float), 0.0, max_spray_rate)


def _mine(values, rows) -> np.ndarray:
    """``values (n,)`` of the rows asked for (all of them when ``rows`` is None)."""
    v = np.asarray(values, dtype=float)
    return v if rows is None else v[row_indices(rows, v.shape[0])]


def no_budget(params: ControlParams, sprayed: np.ndarray, adjacency: np.ndarray,
              swarm_sprayed: np.ndarray | None = None, rows=None) -> np.ndarray:
    """No spray budget: an infinite cap (units/s)."""
    return np.full(np.shape(sprayed) if rows is None else (len(rows),), np.inf)


def per_uav_budget(params: ControlParams, sprayed: np.ndarray, adjacency: np.ndarray,
                   swarm_sprayed: np.ndarray | None = None, rows=None) -> np.ndarray:
    """Per-UAV budget cap ``max(k_s - sprayed_i, 0) / hold`` (units/s); ``hold`` is how long a
    command may last (``spray_hold_s``, by default ``dt``)."""
    return np.maximum(params.k_s - _mine(sprayed, rows), 0.0) / _hold_s(params)


def _hold_s(params: ControlParams) -> float:
    return params.dt_s if params.spray_hold_s is None else params.spray_hold_s


def swarm_budget(params: ControlParams, sprayed: np.ndarray, adjacency: np.ndarray,
                 swarm_sprayed: np.ndarray | None = None, rows=None) -> np.ndarray:
    """Swarm budget cap ``max(k_s - E_i, 0) / (n_swarm hold)`` (units/s; ``hold`` as in
    :func:`per_uav_budget`). ``E_i`` is row ``i``'s
    upper bound on the swarm's total (``swarm_sprayed``, from :mod:`onboard.control.ledger`),
    or when not given what it sees, ``Σ_{K_i} sprayed_j``: exact only if it sees everyone."""
    if swarm_sprayed is not None:
        seen = _mine(swarm_sprayed, rows)
    else:
        s = np.asarray(sprayed, dtype=float)
        seen = _mine(s, rows) + neighbour_sum(adjacency, s, rows)
    return np.maximum(params.k_s - seen, 0.0) / (params.n_swarm * _hold_s(params))


BUDGETS: dict[str, Callable[..., np.ndarray]] = {
    "none": no_budget,
    "per_uav": per_uav_budget,
    "swarm": swarm_budget,
}
"""Budget cap by ``ControlParams.budget_mode``:
``f(params, sprayed (n,), adjacency (n,n), swarm_sprayed (n,) | None, rows=None) -> cap (n,)``
(for the ``rows`` asked for, ``adjacency`` is ``(len(rows), n)`` and the cap ``(len(rows),)``:
:mod:`onboard.control.consensus`)."""


def spray_rates(
    params: ControlParams, stats: CellStats, sprayed: np.ndarray, adjacency: np.ndarray,
    swarm_sprayed: np.ndarray | None = None, rows=None,
) -> np.ndarray:
    """Spray command of each UAV (units/s): (3.5) on what it senses over V̄_i (``stats``: the mean
    ρ, or ``P_total_i`` with ``params.spray_law = "mass"``), saturated, then within the budget.
    For the ``rows`` asked for, ``stats`` holds those rows only (``sprayed`` and
    ``swarm_sprayed`` stay ``(n,)``, ``adjacency`` is ``(len(rows), n)``)."""
    sensed = stats.p_total if params.spray_law == "mass" else stats.mean_rho
    rate = proportional_rate(sensed, params.k_pr, params.max_spray_rate)
    return np.minimum(rate, BUDGETS[params.budget_mode](params, sprayed, adjacency, swarm_sprayed, rows))
