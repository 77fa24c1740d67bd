"""The CPU budget of one lockstep tick: what a speed target leaves for the work.

A speed of X× real time gives one tick ``period_s / X`` of wall time, and so at most
``nproc · period_s / X`` CPU seconds on this machine. Two measured costs come out of it:

* **transport**: the CPU per tick of every process of the transport floor
  (:mod:`benchmarks.floor`: the same processes and wire messages, no work), over its tick loop;
* **work**: the thread CPU per tick of the one-process simulation (``simulate``) of the same
  mission, median over its ticks. It is the plume step, the sensing, the controller of the
  whole swarm, the link model and the vehicle model: the work a distributed run shares out
  among its processes, counted once, with no transport, no MAVLink and no logging. The
  distributed run does at least this work (each agent redoes its own part of the controller
  on what it received).

Of the work, the **plume step** cannot overlap anything in lockstep: it needs every vehicle's
spray of the tick, and every agent waits for the readings it produces. So a tick also takes
at least the floor's tick plus the plume step (the critical path).

``bound_x_cpu = nproc · period / (transport + work)`` and ``bound_x_path = period / (floor
tick + plume)`` are upper bounds on the speed: they assume both cores always busy and nothing
else on the path. A target above either is out of reach of this process layout here.
"""

from __future__ import annotations

import time

import numpy as np

from .common import usable_cores, failed_row, median

__all__ = ["budget_row", "work_ms", "replay_plume"]

TABLE = "CPU budget of a lockstep tick (what the speed targets leave for the work)"


def replay_plume(mission, result):
    """Replay ``result``'s sinks (each tick's end positions and actual spray rates) on a fresh
    plume of ``mission`` with the same seed: the same computation as the run's plume steps.
    Returns (the plume tracker at the end, the thread-CPU seconds of each step)."""
    from ground_station.simulate import PlumeTracker

    tracker = PlumeTracker(mission, np.random.default_rng(mission.run.seed))
    ends = [r.pos for r in result.ticks[1:]] + [result.final_pos]
    steps: list[float] = []
    for rec, end_xy in zip(result.ticks, ends):
        tracker.read_sensors()
        t0 = time.thread_time()
        tracker.advance(end_xy, rec.spray_rate)
        steps.append(time.thread_time() - t0)
    return tracker, steps


def work_ms(mission, repeats: int = 3) -> tuple[float, float]:
    """(thread-CPU ms per tick of ``simulate(mission)``, ms of its plume step timed by
    :func:`replay_plume`): the median over ticks of each run, the least of ``repeats`` runs
    (the least is the cost of the work itself; more is the machine's noise)."""
    from ground_station.simulate import simulate

    ticks, plumes = [], []
    for _ in range(repeats):
        stamps: list[float] = []
        res = simulate(mission, observers=[lambda rec: stamps.append(time.thread_time())],
                       rng=np.random.default_rng(mission.run.seed))
        ticks.append(median([b - a for a, b in zip(stamps, stamps[1:])]) * 1e3)
        plumes.append(median(replay_plume(mission, res)[1]) * 1e3)
    return min(ticks), min(plumes)


def budget_row(n_uav: int, target_x: float | None, floor: dict, work: tuple[float, float] | Exception,
               period_s: float) -> dict:
    """The budget of ``n_uav`` UAVs at ``target_x`` from a :func:`benchmarks.floor.floor_row`
    result and the :func:`work_ms` of the mission the distributed rows run (or the exception
    that measurement raised)."""
    name = f"CPU budget, {n_uav} UAVs" + (", agent hosts" if "agent hosts" in floor.get("benchmark", "") else "")
    base = {"table": TABLE, "benchmark": name, "n_uav": n_uav}
    transport = floor.get("cpu_ms_per_tick")
    if transport is None or floor.get("status"):
        return failed_row(name, f"no floor CPU measurement ({floor.get('status', 'CPU not readable')})", **base)
    if isinstance(work, Exception):
        return failed_row(name, work, **base)
    work_cpu, plume = work
    period_ms = period_s * 1e3
    cores = usable_cores()
    row = {**base, "cores": cores, "transport_cpu_ms": transport, "work_cpu_ms": work_cpu, "plume_ms": plume,
           "floor_tick_ms": floor["tick_median_ms"],
           "bound_x_cpu": cores * period_ms / (transport + work_cpu),
           "bound_x_path": period_ms / (floor["tick_median_ms"] + plume)}
    if target_x is not None:
        budget = cores * period_ms / target_x
        row.update(cpu_budget_ms=budget, cpu_left_ms=budget - transport - work_cpu,
                   target=f"{target_x:g}x within both bounds",
                   met=bool(min(row["bound_x_cpu"], row["bound_x_path"]) >= target_x))
    return row
