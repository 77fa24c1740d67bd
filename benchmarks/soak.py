"""``python -m benchmarks.soak`` (``make soak``): hours of running, and nothing lost.

  python -m benchmarks.soak [--duration-s 3600] [--every-s 5] [--out DIR]

A 16-UAV real-time ``run`` (``config/examples/sixteen_uavs.toml``, 2 × 2 tiles) for the given
duration. Every ``--every-s`` it records, for each process (ground station, sim_bridge, each
agent), its resident memory (``VmRSS``) and CPU time (``/proc/<pid>/stat``), and the message
rate by kind from the run's ``zenoh_traffic.csv``. It writes ``soak.csv``, ``soak.png`` (RSS and
CPU over time per process, messages per second) and ``soak.json`` with the verdicts:

- RSS growth after the first minute, per process: (RSS at the end − RSS at 60 s) / RSS at 60 s
  (target < 5 %);
- nothing lost: the run finished, the traffic log holds every clock tick (start, one per tick,
  end), every agent's log ends its mission, every tlog parses to the end without a bad frame.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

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
    """The run's processes by name: the ground station, sim_bridge and every agent."""
    out = {"ground_station": root}
    for line in subprocess.run(["ps", "-eo", "pid,ppid,args"], capture_output=True, text=True).stdout.splitlines()[1:]:
        pid, ppid, args = line.split(None, 2)
        if int(ppid) != root:
            continue
        if "-m sim_bridge" in args:
            out["sim_bridge"] = int(pid)
        elif "-m onboard" in args and "--vehicle" in args:
            out[f"agent{args.split('--vehicle')[1].split()[0]}"] = int(pid)
    return out


def soak(duration_s: float, every_s: float, out: Path, log=print) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    run_dir = out / "run"
    argv = [sys.executable, "-m", "ground_station", "run", str(CONFIG), "--out", str(run_dir), "--auto-ports",
            "--quiet", "--set", "run.clock=realtime", "--set", f"run.duration_s={duration_s}",
            "--set", "run.agent_hosts=per_vehicle",  # one process (and one memory curve) per agent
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
            if t_start is None and kinds.get("ClockTick"):
                t_start = time.monotonic()
            if t_start is None:
                continue
            t = time.monotonic() - t_start
            for name, pid in _children(proc.pid).items():
                s = _proc_sample(pid)
                if s is not None:
                    rows.append({"t_s": round(t, 2), "process": name, "rss_mb": round(s[0], 2), "cpu_s": round(s[1], 2)})
            rows.append({"t_s": round(t, 2), "process": "messages", "rss_mb": "", "cpu_s": "",
                         "msgs_per_s": round(sum(kinds.values()) / every_s, 1)})
            if len(rows) % 200 < 20:
                log(f"soak: t = {t:.0f} s of {duration_s:.0f}")
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    with (out / "soak.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, ["t_s", "process", "rss_mb", "cpu_s", "msgs_per_s"])
        w.writeheader()
        w.writerows(rows)
    report = {"duration_s": duration_s, "run_exit": proc.returncode,
              "run_error": stderr.strip().splitlines()[-1:] if proc.returncode else []}
    report.update(_verdicts(rows, run_dir, duration_s))
    _plot(rows, out / "soak.png")
    (out / "soak.json").write_text(json.dumps(report, indent=2) + "\n")
    return report


def _verdicts(rows: list[dict], run_dir: Path, duration_s: float) -> dict:
    from pymavlink import mavutil

    growth = {}
    for name in sorted({r["process"] for r in rows} - {"messages"}):
        series = [(r["t_s"], r["rss_mb"]) for r in rows if r["process"] == name]
        after = [rss for t, rss in series if t >= 60.0]
        if len(after) >= 2:
            growth[name] = (after[-1] - after[0]) / after[0]
    out = {"rss_growth_after_1_min": {k: round(v, 4) for k, v in growth.items()},
           "rss_growth_max": round(max(growth.values()), 4) if growth else None}
    out["rss_target_met"] = None if not growth else bool(max(growth.values()) < 0.05)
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
    for log in sorted((run_dir / "logs").glob("agent*.log")):
        if "mission_end" not in log.read_text() and "dropped at exit" not in log.read_text():
            lost.append(f"{log.name}: no end of mission")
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


def _plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2, ax3) = plt.subplots(3, 1, figsize=(8, 9), sharex=True)
    names = sorted({r["process"] for r in rows} - {"messages"}, key=lambda n: (not n.startswith("g"), n))
    for name in names:
        series = [(r["t_s"], r["rss_mb"], r["cpu_s"]) for r in rows if r["process"] == name]
        if not series:
            continue
        t, rss, cpu = zip(*series)
        kw = {"lw": 2, "label": name} if not name.startswith("agent") else {"lw": 0.7, "alpha": 0.6,
                                                                            "label": "agents" if name == "agent1" else None}
        ax1.plot(t, rss, **kw)
        ax2.plot(t, cpu, **kw)
    msgs = [(r["t_s"], r["msgs_per_s"]) for r in rows if r["process"] == "messages"]
    if msgs:
        ax3.plot(*zip(*msgs), color="k", lw=1)
    ax1.set_ylabel("RSS, MB")
    ax2.set_ylabel("CPU time, s")
    ax3.set_ylabel("Zenoh messages / s")
    ax3.set_xlabel("mission time, s")
    ax1.legend(fontsize=8, loc="upper left")
    ax1.set_title("soak: 16 UAVs, real time")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.soak", description=__doc__.splitlines()[0])
    p.add_argument("--duration-s", type=float, default=3600.0)
    p.add_argument("--every-s", type=float, default=5.0)
    p.add_argument("--out", type=Path, default=Path("out/soak"))
    a = p.parse_args(argv)
    if not (a.duration_s > 0 and a.every_s > 0):
        print("error: --duration-s and --every-s: expected > 0", file=sys.stderr)
        return 2
    report = soak(a.duration_s, a.every_s, a.out)
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
