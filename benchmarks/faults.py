"""Faults a field trial meets, measured (part ``faults`` of ``python -m benchmarks``).

- **A lost agent.** A real-time run of the consensus paper case; agent 2 is SIGKILLed at
  t = 2 s. Measured: the wall time from the kill until every other agent has planned without
  it (each agent logs the moment, ``plans without vehicle 2 … wall T``). Target ≤ 1 s.
- **Lossy links.** The same case in real time with ``[link_faults]``: each agent drops the given
  fraction of the Zenoh samples it receives, and the same fraction of MAVLink frames is lost
  in each direction between every mock and its agent. P_final and the spray totals against
  the loss rate, several seeds each. Target: at 20 % loss, P_final within 10 % of lossless.

The helpers (:func:`kill_agent`, :func:`plans_without`) are shared with the tests.
"""

from __future__ import annotations

import os
import re
import shlex
import signal
import subprocess
import tempfile
import time
from pathlib import Path

from .common import REPO, median

__all__ = ["rows", "kill_agent", "plans_without", "loss_run", "LOSS_RATES"]

CONSENSUS = REPO / "config/paper/consensus.toml"
LOSS_RATES = (0.0, 0.05, 0.10, 0.20, 0.40)
PER_VEHICLE = ("run.agent_hosts=per_vehicle",)
"""A lost agent is one process per vehicle here (a companion computer), killed by its vehicle id."""


def agent_pid(m, vid: int) -> int:
    """The pid of the process that flies vehicle ``vid`` of the running mission ``m``: its
    agent (``--vehicle ID``) or the agent host that holds it (``--vehicles 1-2,5``)."""
    from sprayswarm.vehicle_ids import parse_ids

    pattern = f"onboard --mission {m.name} --router {m.run.router_listen[0]} --vehicle"
    for line in subprocess.run(["pgrep", "-af", pattern], capture_output=True, text=True).stdout.splitlines():
        pid, cmd = line.split(" ", 1)
        words = shlex.split(cmd)
        for flag, parse in (("--vehicle", lambda spec: [int(spec)]), ("--vehicles", parse_ids)):
            if flag in words[:-1] and vid in parse(words[words.index(flag) + 1]):
                return int(pid)
    raise RuntimeError(f"agent {vid} of {m.name} not found")


def kill_agent(m, vid: int) -> tuple[float, list[str]]:
    """SIGKILL the process that flies vehicle ``vid`` of the running mission ``m`` (its agent,
    or the agent host with every agent it holds); returns the wall time and its command line
    (to start it again, as a service manager would)."""
    pid = agent_pid(m, vid)
    argv = [a.decode() for a in Path(f"/proc/{pid}/cmdline").read_bytes().rstrip(b"\0").split(b"\0")]
    if len(argv) == 1:  # a warm child of `run` (its title, set by setproctitle, is one string)
        argv = shlex.split(argv[0])
    os.kill(pid, signal.SIGKILL)
    return time.time(), argv


def plans_without(log_dir: Path, lost: int, vids) -> dict[int, float]:
    """The wall time at which each agent in ``vids`` first planned without vehicle ``lost``."""
    out = {}
    for v in vids:
        text = (Path(log_dir) / f"agent{v}.log").read_text()
        found = re.search(rf"plans without vehicle {lost} \(.*?wall ([0-9.]+)\)", text)
        if not found:
            raise AssertionError(f"agent {v} never planned without vehicle {lost}")
        out[v] = float(found.group(1))
    return out


def _mission(overrides):
    from ground_station.mission_run import with_free_ports
    from sprayswarm.config import load_mission

    return with_free_ports(load_mission(CONSENSUS, ["run.clock=realtime", *PER_VEHICLE, *overrides]))


def loss_latency(transport: str, duration_s: float = 5.0) -> float:
    """One real-time run: seconds from agent 2's SIGKILL to every other agent planning without it."""
    from ground_station.mission_run import RunOptions, run_mission

    m = _mission([f"run.duration_s={duration_s}", f"sensors.transport={transport}"])
    killed = {}

    def progress(rec):
        if rec.tick == 20 and not killed:
            killed["wall"], _ = kill_agent(m, 2)

    with tempfile.TemporaryDirectory(prefix="bench-loss-") as d:
        run_mission(m, RunOptions(out=Path(d), quiet=True, progress=progress))
        when = plans_without(Path(d) / "logs", 2, [v for v in m.vehicle_ids if v != 2])
    return max(when.values()) - killed["wall"]


def loss_run(rate: float, seed: int, duration_s: float, extra=()) -> dict:
    """One real-time run with ``rate`` of the Zenoh samples and MAVLink frames lost."""
    from ground_station.mission_run import RunOptions, run_mission

    m = _mission([f"run.duration_s={duration_s}", f"run.seed={seed}", "sensors.transport=tiles",
                  f"link_faults.zenoh_drop={rate}", f"link_faults.mavlink_drop={rate}", *extra])
    with tempfile.TemporaryDirectory(prefix="bench-lossy-") as d:
        res = run_mission(m, RunOptions(out=Path(d), quiet=True))
        s = res.summary()  # (its ticks are read from the run directory: while it exists)
    return {"P_final": s["P_final"], "spray_sum": s["spray_sum"], "spray": s["spray_total"]}


def rows(quick: bool = False) -> list[dict]:
    out = []
    repeats = 1 if quick else 3
    for transport in ("tiles",) if quick else ("per_sensor", "tiles"):
        lat = [loss_latency(transport, 3.0 if quick else 5.0) for _ in range(repeats)]
        out.append({"table": "a lost agent: SIGKILL to every other agent planning without it (real time, 4 UAVs)",
                    "name": f"agent 2 killed, sensors.transport = {transport}", "runs": len(lat),
                    "median_s": median(lat), "max_s": max(lat), "target": "<= 1 s", "met": max(lat) <= 1.0})
    rates = (0.0, 0.20) if quick else LOSS_RATES
    seeds = (0,) if quick else (0, 1, 2)
    duration = 2.0 if quick else 10.0
    runs = {r: [loss_run(r, s, duration) for s in seeds] for r in rates}
    base = median([x["P_final"] for x in runs[0.0]])
    for r in rates:
        p = [x["P_final"] for x in runs[r]]
        sp = [x["spray_sum"] for x in runs[r]]
        row = {"table": f"lossy links: P_final and spray against the loss rate (real time, {duration:g} s, "
                        f"{len(seeds)} seeds, tiles)",
               "name": f"{100 * r:.0f} % lost", "P_final_median": median(p), "P_final_range": f"{min(p):.3f}-{max(p):.3f}",
               "vs_lossless": median(p) / base if base > 0 else float("nan"),
               "spray_sum_median": median(sp), "spray_sum_range": f"{min(sp):.2f}-{max(sp):.2f}"}
        if r == 0.20:
            row["target"] = "P_final within 10 % of lossless"
            row["met"] = bool(abs(median(p) / base - 1.0) <= 0.10) if base > 0 else None
        out.append(row)
    return out
