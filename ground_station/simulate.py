"""The one-process simulation: plume, sensors, controllers and vehicles in lockstep.

The loop only advances time; recording, progress bars and figures are observers
(``on_tick`` callables). Each tick follows docs/architecture.md exactly, including
the MAVLink quantization (``sprayswarm.linkmodel``) and the vehicle model
(``sprayswarm.vehicle``) that the distributed run goes through, so a lockstep
``run`` reproduces ``sim``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from onboard.control import CONTROLLERS, ControlParams, adjacency_from_range, cell_stats
from onboard.control.ledger import ledger_step, mission_per_tick_bound, swarm_bound
from sprayswarm import layout, linkmodel, vehicle
from sprayswarm.config import Mission

from . import scenario
from .plume import Plume

__all__ = ["TickRecord", "SimResult", "simulate", "Observer", "summary_of", "arrival_times", "tick_columns"]


@dataclass(frozen=True)
class TickRecord:
    """What happened during one control period ``[t, t + period]``."""

    tick: int
    t_s: float  # start of the period
    pos: np.ndarray  # (n,2) true positions at t_s
    setpoint: np.ndarray  # (n,2) setpoints sent at t_s (after the wire)
    spray_rate: np.ndarray  # (n,) actual spray rate over the period
    sprayed: np.ndarray  # (n,) cumulative actual spray at t_s + period
    in_area: np.ndarray  # (n,) bool, at t_s
    mode: np.ndarray  # (n,) controller mode codes
    p_total: np.ndarray  # (n,) P_total_i at t_s
    mass_start: float  # ∫ρ at t_s
    removed: np.ndarray  # (n,) neutralized during the period
    wasted: np.ndarray  # (n,) wasted (overdose) during the period
    balance_error: float  # ledger relative error at t_s + period


class Observer(Protocol):
    def __call__(self, rec: TickRecord) -> None: ...


@dataclass
class SimResult:
    mission: Mission
    ticks: list[TickRecord]
    mass_t: np.ndarray  # times of the ∫ρ samples (every PDE sub-step)
    mass: np.ndarray  # ∫ρ at those times
    final_pos: np.ndarray
    final_rho: np.ndarray
    peak_rho: np.ndarray  # the field when ∫ρ peaked (sampled at control ticks)
    spray_total: np.ndarray
    spray_wasted: np.ndarray
    neutralized: np.ndarray
    injected: float
    max_balance_error: float
    t_final: float
    source_track: scenario.SourceTrack
    extra: dict = field(default_factory=dict)

    def summary(self) -> dict:
        i = int(np.argmax(self.mass))
        cols = tick_columns(self.ticks, len(self.mission.vehicles), ("t_s", "in_area"))
        return summary_of(self.mission, P_max=self.mass[i], t_max=self.mass_t[i], P_final=self.mass[-1],
                          t_final=self.t_final, spray=self.spray_total, wasted=self.spray_wasted,
                          neutralized=self.neutralized, injected=self.injected,
                          max_balance_error=self.max_balance_error,
                          arrival=arrival_times(cols["t_s"], cols["in_area"]), extra=self.extra)


def tick_columns(ticks, n: int, names=("t_s", "pos", "spray_rate", "sprayed", "in_area", "mass_start")) -> dict:
    """Fields of ``ticks`` (a list of :class:`TickRecord` or a run's
    :class:`~.records.TickStore`) as arrays over the ticks: (T,) or (T, n[, 2])."""
    if hasattr(ticks, "columns"):
        cols = ticks.columns()
        return {k: cols[k] for k in names}
    per_tick = ("tick", "t_s", "mass_start", "balance_error")
    shapes = {k: (len(ticks),) if k in per_tick else (len(ticks), n, 2) if k in ("pos", "setpoint")
              else (len(ticks), n) for k in names}
    return {k: np.array([getattr(r, k) for r in ticks], bool if k == "in_area" else None).reshape(shapes[k])
            for k in names}


def arrival_times(t_s: np.ndarray, in_area: np.ndarray) -> list[float | None]:
    """When each UAV (column of ``in_area``, (T, n) bool at the ticks ``t_s``) was first in its
    area; None for one that never was."""
    first = np.argmax(in_area, axis=0) if len(t_s) else np.zeros(in_area.shape[1], int)
    return [float(t_s[first[j]]) if len(t_s) and in_area[first[j], j] else None for j in range(in_area.shape[1])]


def summary_of(m: Mission, *, P_max, t_max, P_final, t_final, spray, wasted, neutralized, injected,
               max_balance_error, arrival: list, extra: dict) -> dict:
    """``summary.json`` of a mission flown so far (the one place that writes its fields)."""
    ids = [v.id for v in m.vehicles]
    spray = np.asarray(spray)
    balance = float(np.std(spray) / np.mean(spray)) if np.mean(spray) > 0 else float("nan")
    return {
        "mission": m.name,
        "algorithm": m.control.algorithm,
        "vehicle_ids": ids,
        "P_max": float(P_max),
        "t_max": float(t_max),
        "P_final": float(P_final),
        "t_final": float(t_final),
        "spray_total": [float(x) for x in spray],
        "spray_wasted": [float(x) for x in wasted],
        "neutralized": [float(x) for x in neutralized],
        "spray_sum": float(spray.sum()),
        "injected": float(injected),
        "mass_balance_error": float(max_balance_error),
        "spray_balance_cv": balance,
        "arrival_time_s": {str(vid): t for vid, t in zip(ids, arrival)},
        **extra,
    }


class PlumeTracker:
    """The plume of a mission, its sensor mesh, and what both ``simulate`` and ``run`` record
    about it: ∫ρ at every sub-step, the field at the peak, neutralized and wasted spray per
    UAV, the ledger error. Sensor noise and failures draw from ``rng``.

    With ``history=False`` (``run``, which streams ∫ρ to ``mass.csv``) it keeps only the ∫ρ
    samples not yet taken by :meth:`take_mass`, and the running peak and last value, so its
    memory does not grow with the mission."""

    def __init__(self, m: Mission, rng: np.random.Generator, history: bool = True):
        self.m = m
        self.rng = rng
        self.mesh = scenario.build_sensor_mesh(m, rng)
        self.sources = scenario.build_sources(m)
        self.plume = Plume(
            scenario.build_grid(m),
            k=m.plume.k,
            dt=m.control.period_s / m.plume.substeps,
            sources=self.sources,
            wind_mps=(m.plume.wind_east_mps, m.plume.wind_north_mps),
            method=m.plume.solver,
            footprint_radius_m=m.spray.footprint_radius_m,
            footprint_kind=m.spray.footprint,
        )
        n = len(m.vehicles)
        self.history = history
        self.mass_t = [self.plume.t]
        self.mass = [self.plume.mass()]
        self._taken = 0  # samples of mass_t/mass already handed out by take_mass
        self.P_max, self.t_max, self.P_last = self.mass[0], self.mass_t[0], self.mass[0]
        self.peak_rho = self.plume.rho.copy()
        self.removed = np.zeros(n)
        self.wasted = np.zeros(n)
        self.max_err = 0.0

    @property
    def grid(self):
        return self.plume.grid

    def read_sensors(self) -> np.ndarray:
        """Every sensor's reading of ``ρ`` now (noise applied; NaN for a failed sensor)."""
        return self.mesh.read(self.plume.grid, self.plume.rho, self.rng)

    def advance(self, sink_xy: np.ndarray, sink_rate: np.ndarray):
        """One control period with the sinks at ``sink_xy`` spraying ``sink_rate``.
        Returns (∫ρ before, the step report, the ledger's relative error after)."""
        mass_start = self.plume.mass()
        rep = self.plume.advance(self.m.control.period_s, sink_xy, sink_rate, self.m.plume.substeps)
        self.removed += rep.removed
        self.wasted += rep.wasted
        err = self.plume.ledger.balance_error(self.plume.mass())
        self.max_err = max(self.max_err, err)
        peak = self.P_max
        for ts, ps in rep.mass_samples:
            self.mass_t.append(ts)
            self.mass.append(ps)
            if ps > self.P_max:  # the first of equal maxima, as np.argmax
                self.P_max, self.t_max = ps, ts
        self.P_last = self.mass[-1]
        if self.P_last > peak:
            self.peak_rho = self.plume.rho.copy()
        return mass_start, rep, err

    def take_mass(self) -> tuple[list, list]:
        """The ∫ρ samples (times, values) since the last call (all of them at the first);
        without ``history`` they are forgotten here."""
        mt, mv = self.mass_t[self._taken:], self.mass[self._taken:]
        if self.history:
            self._taken = len(self.mass_t)
        else:
            self.mass_t, self.mass = [], []
        return mt, mv

    def result(self, ticks, final_pos: np.ndarray, sprayed: np.ndarray, mass=None) -> "SimResult":
        """What was flown: ``ticks`` (a list or a :class:`~.records.TickStore`); ``mass``
        (times, values) of every ∫ρ sample, by default those kept here (``history``)."""
        mass_t, mass_v = mass if mass is not None else (self.mass_t, self.mass)
        return SimResult(
            mission=self.m, ticks=ticks, mass_t=np.asarray(mass_t), mass=np.asarray(mass_v),
            final_pos=np.asarray(final_pos).copy(), final_rho=self.plume.rho.copy(), peak_rho=self.peak_rho,
            spray_total=np.asarray(sprayed).copy(), spray_wasted=self.wasted.copy(), neutralized=self.removed.copy(),
            injected=float(self.plume.ledger.injected), max_balance_error=self.max_err,
            t_final=len(ticks) * self.m.control.period_s, source_track=scenario.SourceTrack(tuple(self.sources)),
        )


def simulate(
    mission: Mission,
    observers: list[Callable[[TickRecord], None]] = (),
    rng: np.random.Generator | None = None,
) -> SimResult:
    """Run ``mission`` to ``run.duration_s`` in one process and return the result."""
    rng = rng if rng is not None else np.random.default_rng(mission.run.seed)
    m = mission
    dt = m.control.period_s
    n_ticks = layout.tick_count(m)
    tracker = PlumeTracker(m, rng)
    sensor_xy = tracker.mesh.positions
    area = layout.sensor_area_m2(m)
    params = ControlParams.from_mission(m)
    vparams = layout.vehicle_params(m)
    geo = layout.geo_frame(m)
    origins = layout.vehicle_origins_e7(m)
    frame = m.run.setpoint_frame
    flavours = [v.flavour for v in m.vehicles]
    ids = np.array(m.vehicle_ids)
    plan_fn = CONTROLLERS[m.control.algorithm]
    state = vehicle.VehicleState.at_rest(layout.start_positions(m), layout.tank_capacities(m))
    agent_sprayed = np.zeros(len(ids))  # what each agent believes it has sprayed (commands sent)
    ledger = None  # swarm budget: each agent's spray ledger, as the agents keep and pass it on
    if m.spray.budget == "swarm" and m.spray.swarm_count == "ledger":
        ledger = (np.zeros((len(ids), len(ids)), np.int64), np.zeros((len(ids), len(ids))))
        per_tick = mission_per_tick_bound(m)

    ticks: list[TickRecord] = []

    for k in range(n_ticks):
        t = k * dt
        values = tracker.read_sensors()
        pos_seen, vel_seen = linkmodel.observe(geo, state.pos, state.vel, origins, frame, flavours)
        adjacency = adjacency_from_range(pos_seen, params.comm_range_m)
        stats = cell_stats(sensor_xy, values, pos_seen, params.r_s, area)
        bound = None
        if ledger is not None:
            ledger = ledger_step(*ledger, k, agent_sprayed, adjacency)
            bound = np.array([swarm_bound(ledger[0][i], ledger[1][i], k, per_tick) for i in range(len(ids))])
        plan = plan_fn(params, ids, pos_seen, vel_seen, stats, adjacency, agent_sprayed, swarm_sprayed=bound)
        setpoint = linkmodel.roundtrip_setpoint(geo, plan.setpoint, origins, frame, flavours)
        spray_cmd = np.array(
            [
                linkmodel.roundtrip_spray(r, fl, m.spray, vparams.pump_max_rate)
                for r, fl in zip(plan.spray_rate, flavours)
            ]
        )
        agent_sprayed = agent_sprayed + spray_cmd * dt
        pos_start = state.pos
        state, actual = vehicle.step(state, setpoint, spray_cmd, dt, vparams)
        mass_start, rep, err = tracker.advance(state.pos, actual)
        rec = TickRecord(
            tick=k,
            t_s=t,
            pos=pos_start,
            setpoint=setpoint,
            spray_rate=actual,
            sprayed=state.sprayed.copy(),
            in_area=np.asarray(plan.in_area, bool),
            mode=np.asarray(plan.mode),
            p_total=np.asarray(stats.p_total),
            mass_start=mass_start,
            removed=rep.removed,
            wasted=rep.wasted,
            balance_error=err,
        )
        ticks.append(rec)
        for obs in observers:
            obs(rec)

    return tracker.result(ticks, state.pos, state.sprayed)
