"""The spray ledger: what each UAV knows of every UAV's cumulative spray (the swarm budget).

A swarm budget ``k_s`` caps the swarm's total spray. With every UAV hearing every other, each
knows the total exactly. With a shorter communication range it does not, and a UAV that
counted only its neighbours would overspend. So each UAV keeps a ledger: for every UAV of
the mission (in mission order), the newest ``(tick, cumulative spray)`` it has heard of,
first-hand or passed on. The ledger travels in each ``UavCell``, so news spreads one hop a
tick. A UAV j last heard of at tick ``t_j`` can have sprayed at most ``per_tick`` a tick since
then, which gives an upper bound on the swarm's total:

    E_i = Σ_j  totals_j + per_tick · (k − t_j)

``E_i ≥ S`` (the true total) always, so the swarm rule "spray at most ``(k_s − E_i) / n`` this
tick" keeps ``S ≤ k_s`` on any communication graph, connected or not. With full
communication every entry is this tick's and ``E_i = S``: the rule is the plain one.

Everything here is a plain function on arrays. :func:`ledger_step` runs the whole swarm (the
in-process ``sim``); an agent runs :func:`ledger_publish` and :func:`ledger_merge` on its own
row, and gets the same numbers.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

__all__ = ["ledger_publish", "ledger_merge", "ledger_step", "swarm_bound", "per_tick_bound", "mission_per_tick_bound"]


def per_tick_bound(max_rate: float, pump_max_rate: float, dt_s: float, k_s: float, n_swarm: int) -> float:
    """The most any UAV can add to its cumulative spray in one tick under the swarm rule:
    its saturated rate over ``dt_s``, and never more than a ``1/n_swarm`` share of ``k_s``."""
    return float(min(min(max_rate, pump_max_rate) * dt_s, k_s / n_swarm))


def mission_per_tick_bound(m) -> float:
    """:func:`per_tick_bound` of a mission (a ``sprayswarm.config.Mission``): the saturated
    rate or the pump, over one control period, and at most a 1/n share of the swarm budget."""
    return per_tick_bound(m.spray.max_rate, m.vehicle_model.pump_max_rate, m.control.period_s, m.spray.k_s,
                          len(m.vehicles))


def ledger_publish(ticks: np.ndarray, totals: np.ndarray, me: int, k: int, own_sprayed: float):
    """The ledger row UAV ``me`` sends at tick ``k``: its own with its own entry made current."""
    t, v = np.array(ticks, dtype=np.int64), np.array(totals, dtype=float)
    t[me], v[me] = k, own_sprayed
    return t, v


def ledger_merge(ticks: np.ndarray, totals: np.ndarray, rows: Iterable[tuple[np.ndarray, np.ndarray]]):
    """The newest entry of every UAV among ``(ticks, totals)`` and the ``rows`` received.
    Equal ticks carry equal values (one UAV's total at one tick), so ties keep the first."""
    t, v = np.array(ticks, dtype=np.int64), np.array(totals, dtype=float)
    for rt, rv in rows:
        rt = np.asarray(rt, dtype=np.int64)
        newer = rt > t
        t = np.where(newer, rt, t)
        v = np.where(newer, np.asarray(rv, dtype=float), v)
    return t, v


def swarm_bound(ticks: np.ndarray, totals: np.ndarray, k: int, per_tick: float) -> float:
    """``E = Σ_j totals_j + per_tick · max(k − ticks_j, 0)``: at least the swarm's total at tick
    ``k`` (``inf`` with an unbounded ``per_tick`` and a stale entry). An entry newer than ``k``
    (real time: a faster neighbour) is already at least its value at ``k``: no lag."""
    lag = np.maximum(k - np.asarray(ticks, dtype=np.int64), 0)
    if not np.isfinite(per_tick):
        return float(np.sum(totals)) if not np.any(lag > 0) else float("inf")
    return float(np.sum(np.asarray(totals, dtype=float) + per_tick * lag))


def ledger_step(ticks: np.ndarray, totals: np.ndarray, k: int, sprayed: np.ndarray, adjacency: np.ndarray):
    """Every UAV's ledger after tick ``k``'s exchange: row ``i`` of ``(ticks, totals)`` (n, n) is
    UAV i's ledger after tick ``k − 1``; each sends :func:`ledger_publish` of it and merges what
    its neighbours (``adjacency[i, j]``) sent, in vehicle order, as an agent does."""
    n = len(sprayed)
    sent = [ledger_publish(ticks[j], totals[j], j, k, float(sprayed[j])) for j in range(n)]
    out_t, out_v = np.empty_like(ticks), np.empty_like(totals)
    for i in range(n):
        t, v = ledger_merge(*sent[i], (sent[j] for j in range(n) if j != i and adjacency[i, j]))
        out_t[i], out_v[i] = t, v
    return out_t, out_v
