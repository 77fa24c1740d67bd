"""The distributed stack with real processes: lockstep speed and real-time latency.

Each measurement is one ``ground_station.mission_run.run_mission`` on free loopback ports:
the ground station (Zenoh router, plume, supervisor) in this process, one ``sim_bridge``
process with every mock autopilot, and one ``onboard`` agent process per UAV.

* Lockstep speed for 4 (``config/paper/consensus.toml``), 16
  (``config/examples/sixteen_uavs.toml``) and 64 UAVs (an 8 × 8 start grid built here from the
  16-UAV mission, r_s = 0.08 m). The progress callback stamps each completed tick with
  ``time.monotonic()``; speed = ``(ticks − 1) · period_s / (t_last − t_first)`` simulated
  seconds per wall second, ticks only. Start-up (call → first tick done: spawning, Zenoh,
  MAVLink connect, pre-flight, take-off) and shutdown (last tick → return) are reported
  separately. Targets: 4 UAVs ≥ 20× real time, 64 UAVs ≥ 1×. Rows vary the sensor
  transport (per-sensor keys; 8 × 8 or 2 × 2 tiles) and, at 64 UAVs, the communication
  range (0.25 m: the zoned neighbour exchange). The 4-UAV rows are medians of 3 runs.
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

from sprayswarm.config import Mission, Vehicle, load_mission

from .common import REPO, failed_row, load_avg, median, percentile

__all__ = ["rows", "grid_mission", "lockstep_row", "latency_row", "LockstepCase", "TILES_2X2", "ZONED"]

log = logging.getLogger(__name__)

SPEED_TARGET_X = {4: 20.0, 64: 1.0}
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
    side = math.isqrt(n)
    if side * side != n:
        raise ValueError(f"n_uav: expected 4, 16, 64 or a square number, got {n}")
    return grid_mission(load_mission(REPO / "config/examples/sixteen_uavs.toml", overrides), side, 0.08)


def _run(m: Mission, start_timeout_s: float):
    """Run ``m`` on free ports; returns (result, t_call, tick wall stamps, t_return)."""
    from ground_station.mission_run import RunOptions, run_mission, with_free_ports

    stamps: list[float] = []
    with tempfile.TemporaryDirectory(prefix="sprayswarm-bench-") as tmp:
        opts = RunOptions(out=Path(tmp), quiet=True, progress=lambda rec: stamps.append(time.monotonic()),
                          start_timeout_s=start_timeout_s)
        t_call = time.monotonic()
        res = run_mission(with_free_ports(m), opts)
        t_ret = time.monotonic()
    return res, t_call, stamps, t_ret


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
    speeds, gaps, startups, shutdowns, status = [], [], [], [], None
    for res, t_call, stamps, t_ret in runs:
        span = stamps[-1] - stamps[0] if len(stamps) >= 2 else math.nan
        speeds.append((len(stamps) - 1) * period / span if span and span > 0 else math.nan)
        gaps += [b - a for a, b in zip(stamps, stamps[1:])]
        startups.append(stamps[0] - t_call if stamps else math.nan)
        shutdowns.append(t_ret - stamps[-1] if stamps else math.nan)
        if len(res.ticks) != len(stamps):
            status = f"progress saw {len(stamps)} of {len(res.ticks)} ticks"
    speed = median(speeds)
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
        "load_avg": load_avg(),
        "target": None if target is None else f">= {target:g}x real time",
        "met": None if target is None else bool(speed >= target),
    }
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
        res, t_call, stamps, t_ret = _run(m, start_timeout_s)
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


TILES_2X2 = ("sensors.tiles_x=2", "sensors.tiles_y=2")
"""Four mesh gateways of ~210 readings each instead of 64 of ~13: fewer, larger messages."""
ZONED = ("control.comm_range_m=0.25",)
"""A communication range of 0.25 m (>= 2 r_s, so the Voronoi cells stay exact): states and
cells go on zone keys and each agent subscribes only to the zones near it."""


def rows(quick: bool = False) -> list[dict]:
    """The transport floor (:mod:`benchmarks.floor`: the same processes and messages with no
    work) for 4/16/64 UAVs, lockstep speed for 4/16/64 UAVs (each sensor on its own key, batched per tile, in 8 × 8
    or 2 × 2 tiles; 64 UAVs also with a limited communication range), then real-time latency
    at 16 (``quick``: 4 UAVs, 1 s)."""
    from .budget import budget_row, work_ms
    from .floor import floor_latency_row, floor_row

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
    floors = {n: floor_row(n, ticks) for n, ticks in ((4, 300), (16, 100), (64, 40))}
    out = [*floors.values(), *(budget(n, f, works[n]) for n, f in floors.items()),
           lockstep_row(LockstepCase(4, 5.0, repeats=3)),
           lockstep_row(LockstepCase(4, 10.0, transport="tiles", repeats=3)),
           lockstep_row(LockstepCase(4, 10.0, transport="tiles", extra=TILES_2X2, repeats=3)),
           lockstep_row(LockstepCase(16, 5.0)),
           lockstep_row(LockstepCase(16, 5.0, transport="tiles")),
           lockstep_row(LockstepCase(16, 5.0, transport="tiles", extra=TILES_2X2)),
           lockstep_row(LockstepCase(64, 2.0, start_timeout_s=400.0, transport="tiles")),
           lockstep_row(LockstepCase(64, 2.0, start_timeout_s=400.0, transport="tiles", extra=ZONED))]
    out += [floor_latency_row(16, 100), latency_row(16, 10.0), latency_row(16, 10.0, transport="tiles"),
            latency_row(16, 10.0, transport="tiles", extra=TILES_2X2)]
    return out
