"""``python -m benchmarks.soak`` (``make soak``): hours of running, and nothing lost.

  python -m benchmarks.soak [--duration-s 3600] [--every-s 5] [--out DIR]

A 16-UAV real-time ``run`` (``config/examples/sixteen_uavs.toml``, 2 × 2 tiles) for the given
duration, in ``--agent-hosts`` layout (default ``auto``, what ``run`` does: one agent host a core,
here two of eight agents; ``per_vehicle`` is one process per agent, as on companion computers).
Every ``--every-s`` it records, for each process (ground station, sim_bridge, each agent host or
agent), its resident memory (``VmRSS``) and CPU time (``/proc/<pid>/stat``); the message rate by
kind from the run's ``zenoh_traffic.csv``; the mission time reached (the last row of
``timeseries.csv``, written every second of mission) and the machine's load average. It writes
``soak.csv``, ``soak.png`` (RSS, CPU, messages per second, mission lag and load over time) and
``soak.json`` with the verdicts:

- RSS growth after the first minute, per process, while the mission flies: (RSS at the last
  sample before the mission's end − RSS at the first sample past 60 s of mission) / the latter
  (target < 5 %). The end-of-run outputs (figures from the whole record) come after the
  mission; their peak is reported apart (``rss_after_mission_peak_mb``);
- CPU: each process's share of a core over the mission; the mean message rate;
- real time: mission time reached against wall time (``x_real_time``; < 1 when the machine
  cannot keep up) and the load average (mean, max);
- nothing lost: the run finished, the traffic log holds every clock tick (start, one per tick,
  end), every agent's log ends its mission, every tlog parses to the end without a bad frame.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import re
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

from ground_station.live import mission_time_reached

from .common import REPO

CONFIG = REPO / "config/examples/sixteen_uavs.toml"
PAGE = os.sysconf("SC_PAGE_SIZE")
TICKS_S = os.sysconf("SC_CLK_TCK")


def _proc_sample(pid: int) -> tuple[float, float] | None:
    """(RSS MB, CPU s) of ``pid``, or None once it is gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        rss_pages = int(Path(f"/proc/{pid}/statm").read_text().split()[1])
    except (OSError, IndexError, ValueError):
        return None
    fields = stat.rsplit(")", 1)[1].split()
    if rss_pages == 0 or fields[0] == "Z":  # exiting: no longer the process that ran
        return None
    return rss_pages * PAGE / 1e6, (int(fields[11]) + int(fields[12])) / TICKS_S


def _children(root: int) -> dict[str, int]:
    """The run's processes by name: the ground station, sim_bridge, every agent host
    (``host[1-8]``, its vehicles) or agent (``agent3``)."""
    out = {"ground_station": root}
    for line in subprocess.run(["ps", "-eo", "pid,ppid,args"], capture_output=True, text=True).stdout.splitlines()[1:]:
        pid, ppid, args = line.split(None, 2)
        if int(ppid) != root:
            continue
        argv = args.split()
        if "sim_bridge" in argv:
            out["sim_bridge"] = int(pid)
        elif "onboard" in argv and "--vehicles" in argv:
            out[f"host[{argv[argv.index('--vehicles') + 1]}]"] = int(pid)
        elif "onboard" in argv and "--vehicle" in argv:
            out[f"agent{argv[argv.index('--vehicle') + 1]}"] = int(pid)
    return out


def soak(duration_s: float, every_s: float, out: Path, log=print, agent_hosts: str = "auto") -> dict:
    out.mkdir(parents=True, exist_ok=True)
    run_dir = out / "run"
    argv = [sys.executable, "-m", "ground_station", "run", str(CONFIG), "--out", str(run_dir), "--auto-ports",
            "--quiet", "--set", "run.clock=realtime", "--set", f"run.duration_s={duration_s}",
            "--set", f"run.agent_hosts={agent_hosts}",
            # the mocks' batteries last the soak (60 % of a charge over it): at the default
            # 0.05 %/s every vehicle hit the 20 % failsafe and went home after 1,600 s
            "--set", f"vehicle_model.battery_drain_pct_per_s={min(0.05, 60.0 / duration_s):.6g}",
            "--set", "sensors.transport=tiles", "--set", "sensors.tiles_x=2", "--set", "sensors.tiles_y=2"]
    proc = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    rows, traffic_pos, t_start = [], 0, None
    traffic = run_dir / "zenoh_traffic.csv"
    try:
        while proc.poll() is None:
            time.sleep(every_s)
            if not traffic.exists():
                continue
            with traffic.open() as f:  # the messages logged since the last sample, by kind
                f.seek(traffic_pos)
                chunk = f.read()
            cut = chunk.rfind("\n") + 1
            traffic_pos += len(chunk[:cut].encode())
            kinds = Counter(line.split(",")[3] for line in chunk[:cut].splitlines() if line.count(",") >= 4
                            and not line.startswith("wall_s"))
            if t_start is None and kinds.get("ClockTick"):  # wall time since the mission's start
                t_start = time.monotonic() - (mission_time_reached(run_dir) or 0.0)
            if t_start is None:
                continue
            t = time.monotonic() - t_start
            mt = mission_time_reached(run_dir)
            common = {"t_s": round(t, 2), "mission_t_s": "" if mt is None else mt}
            for name, pid in _children(proc.pid).items():
                s = _proc_sample(pid)
                if s is not None:
                    rows.append({**common, "process": name, "rss_mb": round(s[0], 2), "cpu_s": round(s[1], 2)})
            rows.append({**common, "process": "messages", "msgs_per_s": round(sum(kinds.values()) / every_s, 1),
                         "load_1m": round(os.getloadavg()[0], 2)})
            if len(rows) % 200 < 20:
                log(f"soak: t = {t:.0f} s (mission {mt or 0:.0f} s of {duration_s:.0f}), load {os.getloadavg()[0]:.1f}")
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    with (out / "soak.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, ["t_s", "mission_t_s", "process", "rss_mb", "cpu_s", "msgs_per_s", "load_1m"])
        w.writeheader()
        w.writerows(rows)
    report = {"duration_s": duration_s, "agent_hosts": agent_hosts, "run_exit": proc.returncode,
              "run_error": stderr.strip().splitlines()[-1:] if proc.returncode else []}
    report.update(_verdicts(rows, run_dir, duration_s))
    _plot(rows, out / "soak.png", duration_s, f"agent_hosts={agent_hosts}")
    (out / "soak.json").write_text(json.dumps(report, indent=2) + "\n")
    return report


def _flying_rows(rows: list[dict], duration_s: float) -> list[dict]:
    """The samples taken while the mission flew: up to its last second (its last row, at
    duration − one period, not yet written), and before the end-of-run outputs rewrite
    ``timeseries.csv`` (then its tail reads as an earlier time)."""
    out, reached = [], -1.0
    for r in rows:
        mt = r["mission_t_s"]
        if mt == "":
            continue
        if mt >= duration_s - 0.15 or mt < reached - 1.0:
            break
        reached = max(reached, mt)
        out.append(r)
    return out


def _verdicts(rows: list[dict], run_dir: Path, duration_s: float) -> dict:
    from pymavlink import mavutil

    growth, table = {}, {}
    flying = _flying_rows(rows, duration_s)
    span = (flying[0]["t_s"], flying[-1]["t_s"]) if flying else (0.0, 0.0)
    for name in sorted({r["process"] for r in rows} - {"messages"}):
        series = [r for r in flying if r["process"] == name]
        after = [r for r in series if r["mission_t_s"] >= 60.0]
        later = [r["rss_mb"] for r in rows if r["process"] == name and r["t_s"] > span[1]]
        if len(after) >= 2:
            growth[name] = (after[-1]["rss_mb"] - after[0]["rss_mb"]) / after[0]["rss_mb"]
            wall = series[-1]["t_s"] - series[0]["t_s"]
            table[name] = {"rss_first_min_mb": after[0]["rss_mb"], "rss_end_mb": after[-1]["rss_mb"],
                           "growth": round(growth[name], 4),
                           "cpu_core_pct": round(100 * (series[-1]["cpu_s"] - series[0]["cpu_s"]) / wall, 1)
                           if wall > 0 else None,
                           "rss_after_mission_peak_mb": max(later) if later else None}
    out = {"rss_growth_after_1_min": {k: round(v, 4) for k, v in growth.items()},
           "rss_growth_max": round(max(growth.values()), 4) if growth else None, "processes": table}
    out["rss_target_met"] = None if not growth else bool(max(growth.values()) < 0.05)
    msgs = [r for r in flying if r["process"] == "messages"]
    if msgs:
        out["msgs_per_s_mean"] = round(sum(r["msgs_per_s"] for r in msgs) / len(msgs), 1)
        loads = [r["load_1m"] for r in msgs]
        out["load_1m_mean"], out["load_1m_max"] = round(sum(loads) / len(loads), 2), max(loads)
        first, last = msgs[0], msgs[-1]
        if last["t_s"] > first["t_s"]:  # mission seconds flown per wall second
            out["x_real_time"] = round((last["mission_t_s"] - first["mission_t_s"]) / (last["t_s"] - first["t_s"]), 3)
        # how much further behind the wall clock the mission fell (timeseries.csv: ±1 s)
        out["mission_lag_growth_s"] = round((last["t_s"] - last["mission_t_s"]) - (first["t_s"] - first["mission_t_s"]), 1)
    lost = []
    summary = run_dir / "summary.json"
    n_ticks = json.loads(summary.read_text())["t_final"] if summary.exists() else None
    clock = sum(1 for line in (run_dir / "zenoh_traffic.csv").read_text().splitlines() if ",ClockTick," in line)
    if summary.exists():
        period = 0.1
        want = int(round(n_ticks / period)) + 2
        if clock != want:
            lost.append(f"traffic log: {clock} ClockTick lines, expected {want}")
    else:
        lost.append("no summary.json")
    logs = "\n".join(p.read_text(errors="replace") for p in sorted((run_dir / "logs").glob("*.log")))
    mission = json.loads(summary.read_text()) if summary.exists() else {}
    for vid in mission.get("vehicle_ids", []):  # an agent's exit line (its own log, or its host's)
        if not re.search(rf"\bagent{vid} .*(mission_end|dropped at exit)", logs):
            lost.append(f"agent {vid}: no end of mission in the logs")
    for tlog in sorted((run_dir / "tlogs").rglob("*.tlog")):
        m = mavutil.mavlink_connection(str(tlog))
        bad = n = 0
        while (msg := m.recv_msg()) is not None:
            n += 1
            bad += msg.get_type() == "BAD_DATA"
        if bad or n == 0:
            lost.append(f"{tlog.name}: {n} frames, {bad} bad")
    out["lost"] = lost
    out["nothing_lost"] = not lost
    return out


def _plot(rows: list[dict], path: Path, duration_s: float, layout: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2, ax3, ax4) = plt.subplots(4, 1, figsize=(8, 11), sharex=True)
    names = sorted({r["process"] for r in rows} - {"messages"}, key=lambda n: (not n.startswith("g"), n))
    for name in names:
        series = [(r["t_s"], r["rss_mb"], r["cpu_s"]) for r in rows if r["process"] == name]
        if not series:
            continue
        t, rss, cpu = zip(*series)
        many = name.startswith("agent")  # one curve per agent: thin, one legend entry
        kw = {"lw": 0.7, "alpha": 0.6, "label": "agents" if name == "agent1" else None} if many else {"lw": 2, "label": name}
        ax1.plot(t, rss, **kw)
        ax2.plot(t, cpu, **kw)
    msgs = [r for r in rows if r["process"] == "messages"]
    if msgs:
        ax3.plot([r["t_s"] for r in msgs], [r["msgs_per_s"] for r in msgs], color="k", lw=1)
        lag = [(r["t_s"], r["t_s"] - r["mission_t_s"]) for r in _flying_rows(msgs, duration_s)]
        if lag:
            ax4.plot(*zip(*lag), color="C3", lw=1.5, label="wall − mission time")
        ax4b = ax4.twinx()
        ax4b.plot([r["t_s"] for r in msgs], [r["load_1m"] for r in msgs], color="0.5", lw=1, label="load (1 min)")
        ax4b.set_ylabel("load average (1 min)")
        ax4.legend(fontsize=8, loc="upper left")
        ax4b.legend(fontsize=8, loc="upper right")
    ax1.set_ylabel("RSS, MB")
    ax2.set_ylabel("CPU time, s")
    ax3.set_ylabel("Zenoh messages / s")
    ax4.set_ylabel("mission behind wall clock, s")
    ax4.set_xlabel("wall time since the first tick, s")
    ax1.legend(fontsize=8, loc="upper left")
    ax1.set_title(f"soak: 16 UAVs, real time ({layout})")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.soak", description=__doc__.splitlines()[0])
    p.add_argument("--duration-s", type=float, default=3600.0)
    p.add_argument("--every-s", type=float, default=5.0)
    p.add_argument("--out", type=Path, default=Path("out/soak"))
    p.add_argument("--agent-hosts", default="auto", help="run.agent_hosts: auto (default), per_vehicle or a count")
    a = p.parse_args(argv)
    if not (a.duration_s > 0 and a.every_s > 0):
        print("error: --duration-s and --every-s: expected > 0", file=sys.stderr)
        return 2
    report = soak(a.duration_s, a.every_s, a.out, agent_hosts=a.agent_hosts)
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
