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

__all__ = ["TickRecord", "SimResult", "simulate", "Observer"]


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
        ids = [v.id for v in self.mission.vehicles]
        arrival = {}
        for j, vid in enumerate(ids):
            t_in = next((r.t_s for r in self.ticks if r.in_area[j]), None)
            arrival[str(vid)] = t_in
        spray = self.spray_total
        balance = float(np.std(spray) / np.mean(spray)) if np.mean(spray) > 0 else float("nan")
        return {
            "mission": self.mission.name,
            "algorithm": self.mission.control.algorithm,
            "vehicle_ids": ids,
            "P_max": float(self.mass[i]),
            "t_max": float(self.mass_t[i]),
            "P_final": float(self.mass[-1]),
            "t_final": float(self.t_final),
            "spray_total": [float(x) for x in spray],
            "spray_wasted": [float(x) for x in self.spray_wasted],
            "neutralized": [float(x) for x in self.neutralized],
            "spray_sum": float(spray.sum()),
            "injected": float(self.injected),
            "mass_balance_error": float(self.max_balance_error),
            "spray_balance_cv": balance,
            "arrival_time_s": arrival,
            **self.extra,
        }


class PlumeTracker:
    """The plume of a mission, its sensor mesh, and what both ``simulate`` and ``run`` record
    about it: ∫ρ at every sub-step, the field at the peak, neutralized and wasted spray per
    UAV, the ledger error. Sensor noise and failures draw from ``rng``."""

    def __init__(self, m: Mission, rng: np.random.Generator):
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
        self.mass_t = [self.plume.t]
        self.mass = [self.plume.mass()]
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
        peak = max(self.mass)
        for ts, ps in rep.mass_samples:
            self.mass_t.append(ts)
            self.mass.append(ps)
        if self.mass[-1] > peak:
            self.peak_rho = self.plume.rho.copy()
        return mass_start, rep, err

    def result(self, ticks: list, final_pos: np.ndarray, sprayed: np.ndarray) -> "SimResult":
        return SimResult(
            mission=self.m, ticks=ticks, mass_t=np.asarray(self.mass_t), mass=np.asarray(self.mass),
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
    origins = layout.vehicle_origins(m)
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
        pos_seen, vel_seen = linkmodel.observe(geo, state.pos, state.vel, origins, frame)
        adjacency = adjacency_from_range(pos_seen, params.comm_range_m)
        stats = cell_stats(sensor_xy, values, pos_seen, params.r_s, area)
        bound = None
        if ledger is not None:
            ledger = ledger_step(*ledger, k, agent_sprayed, adjacency)
            bound = np.array([swarm_bound(ledger[0][i], ledger[1][i], k, per_tick) for i in range(len(ids))])
        plan = plan_fn(params, ids, pos_seen, vel_seen, stats, adjacency, agent_sprayed, swarm_sprayed=bound)
        setpoint = linkmodel.roundtrip_setpoint(geo, plan.setpoint, origins, frame)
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
