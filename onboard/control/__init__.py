"""Onboard controllers: Voronoi cells, CVT motion, spraying, consensus-CVT (pure functions).

``CONTROLLERS[name](params, ids, pos, vel, stats, adjacency, sprayed, *, swarm_sprayed=None,
rows=None) -> Plan`` with ``name`` = ``ControlParams.algorithm`` (``rows``: plan only those rows,
as an agent plans its own). See ``docs/architecture.md`` for the contract and
:mod:`onboard.control.plan` for the locality guarantee the distributed agent relies on.
"""

from __future__ import annotations

from collections.abc import Callable

from .cells import CellStats, cell_stats, nearest_agent, partition
from .consensus import (
    adjacency_from_range,
    consensus_command,
    explicit_command,
    in_area,
    in_range_of,
    leader_command,
    neighbour_sum,
    rendezvous_command,
    strongest_in_reach,
)
from .motion import DYNAMICS, cvt_command, limit_and_fence, stopping_speed, velocity_bounds
from .params import (
    ControlError,
    ControlInputError,
    ControlParams,
    ControlParamsError,
    TopologyEntry,
)
from .plan import Mode, Plan, plan_consensus, plan_cvt
from .spray import BUDGETS, proportional_rate, spray_rates

Controller = Callable[..., Plan]

CONTROLLERS: dict[str, Controller] = {
    "cvt": plan_cvt,
    "consensus": plan_consensus,
}
"""Controllers by ``ControlParams.algorithm``."""

__all__ = [
    "CONTROLLERS",
    "Controller",
    "CellStats",
    "cell_stats",
    "nearest_agent",
    "partition",
    "adjacency_from_range",
    "consensus_command",
    "explicit_command",
    "in_area",
    "in_range_of",
    "leader_command",
    "neighbour_sum",
    "rendezvous_command",
    "strongest_in_reach",
    "DYNAMICS",
    "cvt_command",
    "limit_and_fence",
    "stopping_speed",
    "velocity_bounds",
    "ControlError",
    "ControlInputError",
    "ControlParams",
    "ControlParamsError",
    "TopologyEntry",
    "Mode",
    "Plan",
    "plan_consensus",
    "plan_cvt",
    "BUDGETS",
    "proportional_rate",
    "spray_rates",
]
