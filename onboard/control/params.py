"""Controller parameters (:class:`ControlParams`) and the typed errors of ``onboard.control``.

``ControlParams`` is a frozen dataclass built from the mission config. Every field is
validated on construction; a bad value raises :class:`ControlParamsError` naming the field
and what was expected. Paper symbols (Sections 3-5) are given in the field docs.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from sprayswarm.config import Mission

__all__ = [
    "ControlError",
    "ControlParamsError",
    "ControlInputError",
    "TopologyEntry",
    "ControlParams",
    "ALGORITHMS",
    "DYNAMICS_NAMES",
    "BUDGET_MODES",
]

log = logging.getLogger(__name__)

ALGORITHMS = ("cvt", "consensus")
DYNAMICS_NAMES = ("first_order", "second_order")
BUDGET_MODES = ("none", "per_uav", "swarm")
SPRAY_LAWS = ("mean", "mass")


class ControlError(ValueError):
    """Base class of the errors raised by ``onboard.control``."""


class ControlParamsError(ControlError):
    """A :class:`ControlParams` field has a bad value."""


class ControlInputError(ControlError):
    """An array passed to a controller function has a bad shape or value."""


def _bad(name: str, expected: str, got: object) -> ControlParamsError:
    return ControlParamsError(f"ControlParams.{name}: expected {expected}, got {got!r}")


@dataclass(frozen=True, eq=False)
class TopologyEntry:
    """One explicit switching topology of the paper's (5.1): ``U = k_p (L1 P - L2 P̄)``.

    ``inside`` is the set of vehicle ids in the affected area for which this entry applies;
    ``L1`` and ``L2`` are ``(N, N)`` matrices indexed by ``ControlParams.vehicle_order``.
    The matrices are copied and made read-only.
    """

    inside: frozenset[int]
    L1: np.ndarray
    L2: np.ndarray

    def __post_init__(self) -> None:
        try:
            inside = frozenset(int(v) for v in self.inside)
        except (TypeError, ValueError):
            raise ControlParamsError(
                f"TopologyEntry.inside: expected a set of integer vehicle ids, got {self.inside!r}"
            ) from None
        object.__setattr__(self, "inside", inside)
        for name in ("L1", "L2"):
            try:
                m = np.array(getattr(self, name), dtype=float)
            except (TypeError, ValueError):
                raise ControlParamsError(
                    f"TopologyEntry.{name}: expected a square numeric matrix, got {getattr(self, name)!r}"
                ) from None
            if m.ndim != 2 or m.shape[0] != m.shape[1] or m.shape[0] == 0:
                raise ControlParamsError(
                    f"TopologyEntry.{name}: expected a non-empty square (N, N) matrix, got shape {m.shape}"
                )
            if not np.all(np.isfinite(m)):
                raise ControlParamsError(f"TopologyEntry.{name}: expected finite entries")
            m.setflags(write=False)
            object.__setattr__(self, name, m)
        if self.L1.shape != self.L2.shape:
            raise ControlParamsError(
                f"TopologyEntry: expected L1 and L2 of the same shape, got {self.L1.shape} and {self.L2.shape}"
            )


def _number(name: str, value: object, *, lo: float, lo_open: bool = False, allow_inf: bool = False) -> float:
    """Validate a real number ``>= lo`` (``> lo`` if ``lo_open``); inf only if allowed."""
    rel = ">" if lo_open else ">="
    expected = f"a {'finite ' if not allow_inf else ''}number {rel} {lo:g}" + (" (inf allowed)" if allow_inf else "")
    if isinstance(value, bool):
        raise _bad(name, expected, value)
    try:
        x = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise _bad(name, expected, value) from None
    if math.isnan(x) or (math.isinf(x) and not (allow_inf and x > 0)):
        raise _bad(name, expected, value)
    if x < lo or (lo_open and x == lo):
        raise _bad(name, expected, value)
    return x


@dataclass(frozen=True)
class ControlParams:
    """Parameters of one swarm's controller; shared by ``sim`` and every onboard agent."""

    algorithm: str = "consensus"
    """Controller name, a key of ``CONTROLLERS``: ``"cvt"`` (Section 3) or ``"consensus"`` (4.3)."""
    dynamics: str = "first_order"
    """``"first_order"`` (3.1)/(3.2) or ``"second_order"`` (3.3)/(3.4)."""
    dt_s: float = 0.1
    """Control period in seconds."""
    k_p: float = 1.0
    """CVT gain ``k_p`` (1/s for first order, 1/s² for second order)."""
    k_d: float = 1.0
    """Viscous friction ``k_d`` of (3.4), 1/s."""
    k_c: float = 1.0
    """Consensus weight ``k_ij`` of (4.2)/(4.4)/(4.6), the same for every edge."""
    k_a: float = 0.0
    """Affected-area threshold ``k_a`` on ``P_total_i`` (pollutant units): in area iff ``P_total_i > k_a``."""
    r_s: float = 0.3
    """Sensing radius ``r_s`` (m) of ``C_i``."""
    comm_range_m: float = math.inf
    """Communication range (m); neighbours are the UAVs within it."""
    max_speed_mps: float = 1.0
    """Speed bound ``k_v`` (m/s)."""
    max_accel_mps2: float = 10.0
    """Acceleration bound (m/s²; the paper reuses the symbol ``k_a``)."""
    domain: tuple[float, float] = (1.0, 1.0)
    """``(width_m, height_m)`` of the mission rectangle, south-west corner at the origin."""
    geofence_margin_m: float = 0.0
    """Setpoints stay in ``[margin, W - margin] x [margin, H - margin]``."""
    k_pr: float = 1.0
    """Spray gain ``k_pr`` of (3.5): rate = ``k_pr`` x mean concentration (units/s per units/m²),
    or with ``spray_law = "mass"`` ``k_pr`` x ``P_total_i`` (1/s)."""
    spray_law: str = "mean"
    """What (3.5) multiplies by ``k_pr``: ``"mean"`` (the mean ρ over ``V̄_i``, as printed) or
    ``"mass"`` (``P_total_i``, the pollutant over ``V̄_i``)."""
    max_spray_rate: float = math.inf
    """Spray-rate saturation (units/s); inf = none. The paper's spray-limited case uses 2."""
    budget_mode: str = "none"
    """``"none"``, ``"per_uav"`` (each UAV may release ``k_s``) or ``"swarm"`` (all together ``k_s``)."""
    k_s: float = math.inf
    """Spray budget ``k_s`` (units): a tank size for ``per_uav``, the swarm total for ``swarm``."""
    n_swarm: int = 1
    """Number of UAVs in the mission (every agent knows it from the config)."""
    spray_hold_s: float | None = None
    """Longest a spray command can stay in force (s); the budget caps spread what is left over
    it. None = ``dt_s`` (lockstep and ``sim``: each command lasts one tick exactly). A real-time
    agent sets its spray lease (the next tick may be late; then it stops the pump itself)."""
    explicit_topology: tuple[TopologyEntry, ...] = field(default=())
    """Explicit switching topologies (paper (5.1)); entries may be ``TopologyEntry`` or mappings."""
    vehicle_order: tuple[int, ...] = ()
    """Vehicle ids in the row/column order of the explicit ``L1``/``L2`` matrices."""

    def __post_init__(self) -> None:
        def put(name: str, value: object) -> None:
            object.__setattr__(self, name, value)

        if self.algorithm not in ALGORITHMS:
            raise _bad("algorithm", f"one of {ALGORITHMS}", self.algorithm)
        if self.dynamics not in DYNAMICS_NAMES:
            raise _bad("dynamics", f"one of {DYNAMICS_NAMES}", self.dynamics)
        if self.budget_mode not in BUDGET_MODES:
            raise _bad("budget_mode", f"one of {BUDGET_MODES}", self.budget_mode)
        if self.spray_law not in SPRAY_LAWS:
            raise _bad("spray_law", f"one of {SPRAY_LAWS}", self.spray_law)
        put("dt_s", _number("dt_s", self.dt_s, lo=0.0, lo_open=True))
        if self.spray_hold_s is not None:
            put("spray_hold_s", _number("spray_hold_s", self.spray_hold_s, lo=0.0, lo_open=True))
        for name in ("k_p", "k_d", "k_c", "k_a", "k_pr", "geofence_margin_m"):
            put(name, _number(name, getattr(self, name), lo=0.0))
        put("r_s", _number("r_s", self.r_s, lo=0.0, lo_open=True, allow_inf=True))
        put("comm_range_m", _number("comm_range_m", self.comm_range_m, lo=0.0, allow_inf=True))
        put("max_speed_mps", _number("max_speed_mps", self.max_speed_mps, lo=0.0, lo_open=True, allow_inf=True))
        put("max_accel_mps2", _number("max_accel_mps2", self.max_accel_mps2, lo=0.0, lo_open=True, allow_inf=True))
        put("max_spray_rate", _number("max_spray_rate", self.max_spray_rate, lo=0.0, allow_inf=True))
        put("k_s", _number("k_s", self.k_s, lo=0.0, allow_inf=True))

        try:
            w, h = self.domain
        except (TypeError, ValueError):
            raise _bad("domain", "a pair (width_m, height_m)", self.domain) from None
        w = _number("domain.width_m", w, lo=0.0, lo_open=True)
        h = _number("domain.height_m", h, lo=0.0, lo_open=True)
        put("domain", (w, h))
        if 2.0 * self.geofence_margin_m > min(w, h):
            raise _bad("geofence_margin_m", f"at most half the smaller side of the domain ({min(w, h) / 2:g} m)",
                       self.geofence_margin_m)

        if isinstance(self.n_swarm, bool) or not isinstance(self.n_swarm, (int, np.integer)) or self.n_swarm < 1:
            raise _bad("n_swarm", "an integer >= 1", self.n_swarm)
        put("n_swarm", int(self.n_swarm))

        try:
            order = tuple(int(v) for v in self.vehicle_order)
        except (TypeError, ValueError):
            raise _bad("vehicle_order", "a sequence of integer vehicle ids", self.vehicle_order) from None
        if len(set(order)) != len(order):
            raise _bad("vehicle_order", "distinct vehicle ids", self.vehicle_order)
        put("vehicle_order", order)

        entries = []
        for k, e in enumerate(tuple(self.explicit_topology)):
            if isinstance(e, Mapping):
                missing = {"inside", "L1", "L2"} - set(e)
                if missing:
                    raise _bad(f"explicit_topology[{k}]", "keys inside, L1, L2", sorted(e))
                e = TopologyEntry(inside=e["inside"], L1=e["L1"], L2=e["L2"])
            elif not isinstance(e, TopologyEntry):
                raise _bad(f"explicit_topology[{k}]", "a TopologyEntry or a mapping with inside, L1, L2", e)
            n = len(order)
            if e.L1.shape != (n, n):
                raise _bad(f"explicit_topology[{k}].L1", f"shape ({n}, {n}) to match vehicle_order", e.L1.shape)
            if not e.inside <= set(order):
                raise _bad(f"explicit_topology[{k}].inside", f"ids from vehicle_order {order}", sorted(e.inside))
            if any(e.inside == prev.inside for prev in entries):
                raise _bad(f"explicit_topology[{k}].inside", "a set not used by an earlier entry", sorted(e.inside))
            entries.append(e)
        put("explicit_topology", tuple(entries))

    @classmethod
    def from_mission(cls, m: "Mission") -> "ControlParams":
        """The controller of a mission: its ``control`` and ``spray`` sections, the domain,
        and the vehicles in mission order (the rows of explicit ``L1``/``L2``). ``sim`` and
        every agent build it this way, so they run the same controller."""
        c, s = m.control, m.spray
        explicit = tuple(
            TopologyEntry(inside=frozenset(t.inside), L1=np.asarray(t.L1, float), L2=np.asarray(t.L2, float))
            for t in c.explicit
        ) if c.topology == "explicit" else ()
        return cls(
            algorithm=c.algorithm,
            dynamics=c.dynamics,
            dt_s=c.period_s,
            k_p=c.k_p,
            k_d=c.k_d,
            k_c=c.k_c,
            k_a=c.k_a,
            r_s=c.r_s,
            comm_range_m=c.comm_range_m,
            max_speed_mps=c.max_speed_mps,
            max_accel_mps2=c.max_accel_mps2,
            domain=(m.domain.width_m, m.domain.height_m),
            geofence_margin_m=c.geofence_margin_m,
            k_pr=s.k_pr,
            spray_law=s.law,
            max_spray_rate=s.max_rate,
            budget_mode=s.budget,
            k_s=s.k_s,
            n_swarm=len(m.vehicles),
            explicit_topology=explicit,
            vehicle_order=tuple(m.vehicle_ids),
        )

    @property
    def fence_lo_m(self) -> np.ndarray:
        """South-west corner ``(east_m, north_m)`` of the fenced box."""
        m = self.geofence_margin_m
        return np.array([m, m])

    @property
    def fence_hi_m(self) -> np.ndarray:
        """North-east corner ``(east_m, north_m)`` of the fenced box."""
        m = self.geofence_margin_m
        return np.array([self.domain[0] - m, self.domain[1] - m])
