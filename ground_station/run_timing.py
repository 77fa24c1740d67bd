"""Where a run's wall and CPU time went: the start-up phases, the mission, the end."""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

from sprayswarm.process import proc_cpu_s

if TYPE_CHECKING:
    from .supervisor import Supervisor


def _cpu_s(sup: Supervisor) -> dict[str, float]:
    """CPU seconds used so far by this process (every thread) and by every live child."""
    return {"ground_station": time.process_time(), **{c.name: proc_cpu_s(c.proc.pid) or 0.0 for c in sup.children}}


def run_timing(marks: dict, n_ticks: int, period_s: float) -> dict:
    """Where a run's wall time went, from its monotonic ``marks``:

    * ``startup``: ``run_mission`` called → the first tick starts. Of it, ``spawn`` (until
      every child is started), ``connect`` (→ every agent connected to its autopilot:
      interpreter, imports, config fetch, heartbeat, fix and home), ``takeoff`` (→ every
      vehicle airborne: checks, mode, arming, climb) and ``clock`` (→ the first tick: the
      plume set up, the mocks switched to lockstep);
    * ``mission``: the first tick starts (its readings go out) → the last tick ends (the
      plume advanced to the final time); ``x_real_time`` = simulated time / ``mission``;
    * ``end``: the last tick ends → every agent process has exited (landing confirmed);
    * ``cpu_ms_per_tick``: the CPU of the ground station and of every child (``/proc``) over
      the mission, per tick. On a quiet machine with C cores, ``x_real_time`` cannot exceed
      ``C · period / cpu_ms_per_tick``; on a shared one, compare the two."""
    t = marks
    mission = t["last_tick"] - t["first_tick"]
    cpu = {k: (t["cpu_last_tick"][k] - v) * 1e3 / max(n_ticks, 1) for k, v in t["cpu_first_tick"].items()}
    return {
        "startup": t["first_tick"] - t["call"],
        "spawn": t["spawned"] - t["call"],
        "connect": t["connected"] - t["spawned"],
        "takeoff": t["airborne"] - t["connected"],
        "clock": t["first_tick"] - t["airborne"],
        "mission": mission,
        "x_real_time": n_ticks * period_s / mission if mission > 0 else math.nan,
        "end": t["end"] - t["last_tick"],
        "cpu_ms_per_tick": sum(cpu.values()),
        "cpu_ms_per_tick_of": cpu,
        "total": t["end"] - t["call"],
    }


def timing_line(timing: dict[str, float]) -> str:
    """The one line ``run`` prints about its time (the benchmark reports the same numbers)."""
    return (f"start-up {timing['startup']:.1f} s (spawn {timing['spawn']:.1f}, connect {timing['connect']:.1f}, "
            f"take-off {timing['takeoff']:.1f}, clock {timing['clock']:.1f}); mission {timing['mission']:.1f} s "
            f"({timing['x_real_time']:.1f}x real time, CPU {timing['cpu_ms_per_tick']:.1f} ms a tick over all "
            f"processes); end {timing['end']:.1f} s")
