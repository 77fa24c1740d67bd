"""The distributed stack with real processes: lockstep speed and real-time latency.

Each measurement is one ``ground_station.mission_run.run_mission`` on free loopback ports:
the ground station (Zenoh router, plume, supervisor) in this process, one ``sim_bridge``
process with every mock autopilot, and one ``onboard`` agent process per UAV.

* Lockstep speed for 4 (``config/paper/consensus.toml``), 16
  (``config/examples/sixteen_uavs.toml``) and 64 UAVs (an 8 × 8 start grid built here from the
  16-UAV mission, r_s = 0.08 m). Every figure is the run's own ``result.extra["timing_s"]``
  (:func:`ground_station.mission_run.run_timing`), the numbers ``run`` prints to its user:
  speed = ``ticks · period_s / mission``, where ``mission`` runs from the start of the first
  tick (its readings go out) to the end of the last (the plume advanced to the final time);
  start-up = ``run_mission`` called → the first tick starts (spawning, imports, Zenoh, MAVLink
  connect, pre-flight, take-off, the lockstep switch); end = last tick → every agent process
  exited. Targets: 4 UAVs ≥ 20× real time, 64 UAVs ≥ 1× with start-up ≤ 10 s. Rows vary the
  agent layout (``run.agent_hosts``: the default ``auto``, one host per core with at least 8 agents each, or
  ``per_vehicle``), the sensor transport (per-sensor keys; 8 × 8 or 2 × 2 tiles) and, at 64
  UAVs, the communication range (0.25 m: the zoned neighbour exchange). The 4-UAV rows are
  medians of 3 runs. 256 UAVs: ``config/examples/uavs_256.toml`` (4 × 4 m, 64² sensors, zone
  keys), target ≥ 0.25×. Every row says whether the run equals ``sim`` bit for bit
  (positions, spray rates, totals, mass); a row that does not never meets its target.
* End to end, as a user runs them: ``python -m ground_station run`` and ``sim`` of the paper's
  consensus case, as subprocesses, from ``exec`` to exit (imports, the mission, outputs and
  figures). Targets: ``run`` ≤ 4 s, ``sim`` ≤ 1 s.
* The 64-UAV mission on two agent hosts in network namespaces, B behind its own router
  (:mod:`benchmarks.multihost`; root only).
* Sensor-to-setpoint latency at 16 UAVs with ``run.clock = "realtime"``:
  ``result.extra["sensor_to_setpoint_ms"]`` (ground station publishing tick k's readings →
  receiving each agent's ``UavStatus`` of tick k, sent right after its MAVLink setpoint).
  Target p99 ≤ 20 ms.

* The transport floor (``benchmarks.floor``): the same processes and messages with no work
  in them, lockstep at 4, 16 and 64 UAVs and real time at 16; the best the rows above could
  do on this machine.

Rows carry a ``table`` key (lockstep speed / latency) that ``python -m benchmarks`` uses to
print them as two tables. A run that fails (``RunFailed``, a timeout) becomes a
"FAILED: reason" row; the rest go on.
"""

from __future__ import annotations

import logging
import math
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from onboard.host import auto_host_count
from sprayswarm.config import Mission, Vehicle, load_mission

from .common import REPO, failed_row, load_avg, median, percentile, usable_cores

__all__ = ["rows", "grid_mission", "lockstep_row", "latency_row", "end_to_end_row", "LockstepCase", "TILES_2X2",
           "ZONED", "PER_VEHICLE", "THREADS"]

log = logging.getLogger(__name__)

SPEED_TARGET_X = {4: 20.0, 64: 1.0, 256: 0.25}
STARTUP_TARGET_S = {64: 10.0}
END_TO_END_TARGET_S = {"run": 4.0, "sim": 1.0}
END_TO_END_TABLE = "end to end, as a user runs it (exec -> exit)"
LATENCY_P99_TARGET_MS = 20.0
SPEED_TABLE = "lockstep speed (simulated s per wall s, ticks only)"
LATENCY_TABLE = "real-time sensor-to-setpoint latency"


def grid_mission(base: Mission, side: int, r_s: float) -> Mission:
    """``base`` with ``side × side`` UAVs on an even start grid (cell centres) and sensing
    radius ``r_s`` metres; ids 1..side²."""
    w, h = base.domain.width_m, base.domain.height_m
    vehicles = [Vehicle(id=1 + j * side + i, start_east_m=(i + 0.5) * w / side, start_north_m=(j + 0.5) * h / side)
                for j in range(side) for i in range(side)]
    control = base.control.model_copy(update={"r_s": r_s})
    return base.model_copy(update={"vehicles": vehicles, "control": control,
                                   "name": f"bench-{side * side}-uavs"})


@dataclass(frozen=True)
class LockstepCase:
    n_uav: int
    duration_s: float
    start_timeout_s: float = 120.0
    transport: str = "per_sensor"
    extra: tuple[str, ...] = ()
    """More ``--set`` overrides (e.g. the tile layout or the communication range)."""
    repeats: int = 1
    """Runs of the case; the row gives the median speed and the range."""

    @property
    def label(self) -> str:
        return ", ".join([f"{self.n_uav} UAVs", self.transport, *self.extra])


def _mission_for(n: int, overrides: list[str]) -> Mission:
    if n == 4:
        return load_mission(REPO / "config/paper/consensus.toml", overrides)
    if n == 16:
        return load_mission(REPO / "config/examples/sixteen_uavs.toml", overrides)
    if n == 64:
        return grid_mission(load_mission(REPO / "config/examples/sixteen_uavs.toml", overrides), 8, 0.08)
    if n == 256:  # the swarm-scale case: 4 x 4 m, 64² sensors, zone keys
        return load_mission(REPO / "config/examples/uavs_256.toml", overrides)
    side = math.isqrt(n)
    if side * side != n:
        raise ValueError(f"n_uav: expected 4, 16, 64 or a square number, got {n}")
    return grid_mission(load_mission(REPO / "config/examples/sixteen_uavs.toml", overrides), side, 0.08)


def _run(m: Mission, start_timeout_s: float):
    """Run ``m`` on free ports; returns (result, t_call, tick wall stamps, t_return, its :func:`_outcome`)."""
    from ground_station.mission_run import RunOptions, run_mission, with_free_ports

    stamps: list[float] = []
    with tempfile.TemporaryDirectory(prefix="sprayswarm-bench-") as tmp:
        opts = RunOptions(out=Path(tmp), quiet=True, progress=lambda rec: stamps.append(time.monotonic()),
                          start_timeout_s=start_timeout_s)
        t_call = time.monotonic()
        res = run_mission(with_free_ports(m), opts)
        t_ret = time.monotonic()
        outcome = _outcome(res)
    return res, t_call, stamps, t_ret, outcome


def _outcome(res) -> tuple[np.ndarray, ...]:
    """A run's positions, spray rates, spray totals and mass (read while its directory exists)."""
    return (np.array([r.pos for r in res.ticks]), np.array([r.spray_rate for r in res.ticks]),
            np.asarray(res.spray_total), np.asarray(res.mass))


def _equals_sim(m: Mission, outcomes) -> bool:
    """Whether every run's :func:`_outcome` equals ``sim``'s, bit for bit."""
    from ground_station.simulate import simulate

    ref = _outcome(simulate(m))
    return all(a.shape == b.shape and np.array_equal(a, b) for got in outcomes for a, b in zip(got, ref))


def lockstep_row(case: LockstepCase) -> dict:
    """Lockstep speed of one swarm size (see the module docstring); the median of
    ``case.repeats`` runs."""
    name = f"lockstep speed, {case.label}"
    target = SPEED_TARGET_X.get(case.n_uav)
    base = {"table": SPEED_TABLE, "benchmark": name, "n_uav": case.n_uav, "sim_s": case.duration_s}
    runs = []
    try:
        m = _mission_for(case.n_uav, [f"run.duration_s={case.duration_s}", "run.clock=lockstep",
                                      f"sensors.transport={case.transport}", *case.extra])
        for _ in range(case.repeats):
            runs.append(_run(m, case.start_timeout_s))
    except Exception as e:  # noqa: BLE001 - RunFailed, timeouts: reported, the rest go on
        log.warning("%s failed: %s", name, e)
        return failed_row(name, e, table=SPEED_TABLE, n_uav=case.n_uav, sim_s=case.duration_s,
                          target=None if target is None else f">= {target:g}x real time")
    period = m.control.period_s
    same = _equals_sim(m, [r[4] for r in runs])
    speeds, gaps, startups, shutdowns, cpus, status = [], [], [], [], [], None
    for res, t_call, stamps, t_ret, _ in runs:
        timing = res.extra["timing_s"]  # what run prints to its user
        speeds.append(timing["x_real_time"])
        gaps += [b - a for a, b in zip(stamps, stamps[1:])]
        startups.append(timing["startup"])
        shutdowns.append(timing["end"])
        cpus.append(timing["cpu_ms_per_tick"])
        if len(res.ticks) != len(stamps):
            status = f"progress saw {len(stamps)} of {len(res.ticks)} ticks"
    speed = median(speeds)
    start_target = STARTUP_TARGET_S.get(case.n_uav)
    row = {
        **base,
        "runs": len(runs),
        "ticks": len(runs[0][2]),
        "startup_s": median(startups),
        "x_real_time": speed,
        "x_range": f"{min(speeds):.2f}-{max(speeds):.2f}",
        "tick_median_ms": median(gaps) * 1e3,
        "tick_p99_ms": percentile(gaps, 99) * 1e3,
        "shutdown_s": median(shutdowns),
        "cpu_ms_per_tick": median(cpus),
        "x_cpu_bound": (usable_cores() * period * 1e3 / median(cpus)) if median(cpus) > 0 else math.nan,
        "equals_sim": same,
        "load_avg": load_avg(),
        "target": None if target is None else f">= {target:g}x real time",
        "met": None if target is None else bool(same and speed >= target and (start_target is None
                                                                              or median(startups) <= start_target)),
    }
    if start_target is not None:
        row["target"] += f", start-up <= {start_target:g} s"
    if status:
        row["status"] = status
    return row


def latency_row(n_uav: int, duration_s: float, start_timeout_s: float = 120.0, transport: str = "per_sensor",
                extra: tuple[str, ...] = ()) -> dict:
    """Sensor-to-setpoint latency in real-time mode (see the module docstring)."""
    name = ", ".join([f"sensor-to-setpoint latency, realtime, {n_uav} UAVs, {transport}", *extra])
    target = f"p99 <= {LATENCY_P99_TARGET_MS:g} ms"
    try:
        m = _mission_for(n_uav, [f"run.duration_s={duration_s}", "run.clock=realtime",
                                 f"sensors.transport={transport}", *extra])
        res, t_call, stamps, t_ret, _ = _run(m, start_timeout_s)
    except Exception as e:  # noqa: BLE001
        log.warning("%s failed: %s", name, e)
        return failed_row(name, e, table=LATENCY_TABLE, n_uav=n_uav, sim_s=duration_s, target=target)
    lat = res.extra.get("sensor_to_setpoint_ms") or {}
    if not lat:
        return failed_row(name, "no UavStatus matched a published tick (sensor_to_setpoint_ms empty)",
                          table=LATENCY_TABLE, n_uav=n_uav, sim_s=duration_s, target=target)
    return {
        "table": LATENCY_TABLE,
        "benchmark": name,
        "n_uav": n_uav,
        "sim_s": duration_s,
        "ticks": len(stamps),
        "startup_s": stamps[0] - t_call if stamps else math.nan,
        "samples": lat.get("n"),
        "latency_median_ms": lat.get("median"),
        "latency_p99_ms": lat.get("p99"),
        "load_avg": load_avg(),
        "target": target,
        "met": bool(lat.get("p99", math.inf) <= LATENCY_P99_TARGET_MS),
    }


def end_to_end_row(command: str, repeats: int = 3) -> dict:
    """``python -m ground_station {command}`` of the paper's consensus case (``run``: free
    ports, the default layout), wall time from ``exec`` to exit, the median of ``repeats``."""
    import subprocess
    import sys

    name = f"{command} of a paper case (consensus, 10 s), end to end with figures"
    target = END_TO_END_TARGET_S[command]
    walls, cpus = [], []
    try:
        for _ in range(repeats):
            with tempfile.TemporaryDirectory(prefix="sprayswarm-bench-") as tmp:
                argv = [sys.executable, "-m", "ground_station", command, str(REPO / "config/paper/consensus.toml"),
                        "--out", tmp, "--quiet"] + (["--auto-ports"] if command == "run" else [])
                import resource

                before = resource.getrusage(resource.RUSAGE_CHILDREN)
                t0 = time.monotonic()
                r = subprocess.run(argv, capture_output=True, text=True, cwd=REPO, timeout=600)
                walls.append(time.monotonic() - t0)
                after = resource.getrusage(resource.RUSAGE_CHILDREN)
                cpus.append(after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime)
                if r.returncode != 0:
                    raise RuntimeError(f"exit {r.returncode}: {r.stderr.strip().splitlines()[-1:]}")
    except Exception as e:  # noqa: BLE001
        return failed_row(name, e, table=END_TO_END_TABLE, target=f"<= {target:g} s")
    return {"table": END_TO_END_TABLE, "benchmark": name, "runs": len(walls), "wall_s": median(walls),
            "wall_range_s": f"{min(walls):.1f}-{max(walls):.1f}", "cpu_s": median(cpus), "load_avg": load_avg(),
            "target": f"<= {target:g} s", "met": bool(median(walls) <= target)}


PER_VEHICLE = ("run.agent_hosts=per_vehicle",)
THREADS = ("run.host_loop=threads",)
"""Agent hosts whose agents each run their mission ticks on a thread of their own (the layout
before the host loop), for comparison."""
"""One agent process per UAV, as on companion computers (the layout before agent hosts)."""
TILES_2X2 = ("sensors.tiles_x=2", "sensors.tiles_y=2")
"""Four mesh gateways of ~210 readings each instead of 64 of ~13: fewer, larger messages (the
paper configs' own layout since 2026-12-21, given explicitly so that every row names its tiles)."""
TILES_8X8 = ("sensors.tiles_x=8", "sensors.tiles_y=8")
"""64 mesh gateways (the schema's default, and the 256-UAV example's 64 of 64 sensors each)."""
ZONED = ("control.comm_range_m=0.25",)
"""A communication range of 0.25 m (>= 2 r_s, so the Voronoi cells stay exact): states and
cells go on zone keys and each agent subscribes only to the zones near it."""


def rows(quick: bool = False) -> list[dict]:
    """The transport floor (:mod:`benchmarks.floor`: the same processes and messages with no
    work) for 4/16/64 UAVs, lockstep speed for 4/16/64 UAVs (each sensor on its own key, batched per tile, in 8 × 8
    or 2 × 2 tiles, each row naming its layout; 64 UAVs also with a limited communication range; the 256-UAV example), each
    checked against ``sim``, then real-time latency at 16 (``quick``: 4 UAVs, 1 s)."""
    from .budget import budget_row, work_ms
    from .floor import floor_latency_row, floor_row
    from .multihost import namespaced_row

    def work(n: int, duration_s: float) -> tuple[float, tuple[float, float] | Exception]:
        """(the mission's control period, its work_ms or the exception), measured on a quiet
        machine: before any process of the rows below runs."""
        m = _mission_for(n, [f"run.duration_s={duration_s}"])
        try:
            return m.control.period_s, work_ms(m)
        except Exception as e:  # noqa: BLE001 - becomes a failed budget row
            return m.control.period_s, e

    def budget(n: int, floor: dict, w) -> dict:
        period_s, measured = w
        return budget_row(n, SPEED_TARGET_X.get(n), floor, measured, period_s)

    if quick:
        w4 = work(4, 1.0)
        floor4 = floor_row(4, 30)
        return [floor4, budget(4, floor4, w4), lockstep_row(LockstepCase(4, 1.0)), floor_latency_row(4, 10),
                latency_row(4, 1.0)]
    works = {n: work(n, 5.0) for n in (4, 16, 64)}
    sizes = ((4, 300), (16, 100), (64, 40))
    floors = {n: floor_row(n, ticks) for n, ticks in sizes}
    hosted = {n: floor_row(n, ticks, hosts=auto_host_count(n)) for n, ticks in sizes}  # the layout of "auto"
    threaded = floor_row(64, 40, hosts=auto_host_count(64), threads=True)  # run.host_loop = "threads"
    out = [*floors.values(), *hosted.values(), threaded, *(budget(n, f, works[n]) for n, f in floors.items()),
           *(budget(n, f, works[n]) for n, f in hosted.items()),
           end_to_end_row("sim"), end_to_end_row("run"),
           lockstep_row(LockstepCase(4, 10.0, transport="tiles", extra=TILES_2X2, repeats=3)),
           lockstep_row(LockstepCase(4, 10.0, transport="tiles", extra=TILES_2X2 + PER_VEHICLE, repeats=3)),
           lockstep_row(LockstepCase(4, 5.0, extra=PER_VEHICLE, repeats=3)),
           lockstep_row(LockstepCase(4, 10.0, transport="tiles", extra=TILES_8X8 + PER_VEHICLE, repeats=3)),
           lockstep_row(LockstepCase(16, 5.0, transport="tiles", extra=TILES_2X2)),
           lockstep_row(LockstepCase(16, 5.0, transport="tiles", extra=TILES_2X2 + PER_VEHICLE)),
           lockstep_row(LockstepCase(64, 2.0, start_timeout_s=400.0, transport="tiles", extra=TILES_2X2)),
           lockstep_row(LockstepCase(64, 2.0, start_timeout_s=400.0, transport="tiles", extra=TILES_2X2 + ZONED)),
           lockstep_row(LockstepCase(64, 2.0, start_timeout_s=400.0, transport="tiles", extra=TILES_2X2 + THREADS)),
           lockstep_row(LockstepCase(64, 2.0, start_timeout_s=400.0, transport="tiles", extra=TILES_2X2 + PER_VEHICLE)),
           namespaced_row(_mission_for(64, ["run.duration_s=2.0", "sensors.transport=tiles", *TILES_2X2]),
                          "64 UAVs, tiles, sensors.tiles_x=2, sensors.tiles_y=2"),
           lockstep_row(LockstepCase(256, 2.0, start_timeout_s=900.0, transport="tiles", extra=TILES_8X8)),
           lockstep_row(LockstepCase(256, 2.0, start_timeout_s=900.0, transport="tiles", extra=TILES_8X8 + THREADS))]
    out += [floor_latency_row(16, 100), floor_latency_row(16, 100, hosts=auto_host_count(16)),
            floor_latency_row(16, 100, hosts=auto_host_count(16), threads=True),
            latency_row(16, 10.0, transport="tiles", extra=TILES_2X2),
            latency_row(16, 10.0, transport="tiles", extra=TILES_2X2 + THREADS),
            latency_row(16, 10.0, transport="tiles", extra=TILES_2X2 + PER_VEHICLE),
            latency_row(16, 10.0, transport="tiles", extra=TILES_8X8)]
    return out
