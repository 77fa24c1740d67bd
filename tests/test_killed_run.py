"""A ``run`` killed at any moment (SIGKILL of the ground-station process: no clean-up runs)
leaves a run directory that is valid up to the kill: summary.json (partial), timeseries.csv and
mass.csv with whole rows, a traffic log of whole lines, tlogs that parse; ``report`` reads it.
Its children (mock autopilots, agents) see it gone and stop by themselves."""

import csv
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink import mavutil

REPO = Path(__file__).resolve().parent.parent


def _children_of_run(out: Path) -> list[str]:
    r = subprocess.run(["pgrep", "-f", str(out)], capture_output=True, text=True)
    return r.stdout.split()


@pytest.mark.parametrize("seed", [1, 2])
def test_run_killed_at_a_random_moment_leaves_a_readable_run_directory(tmp_path, seed):
    out = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-m", "ground_station", "run", str(REPO / "config/paper/consensus.toml"),
                          "--out", str(out), "--auto-ports", "--quiet", "--set", "run.duration_s=600"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=REPO)
    try:
        deadline = time.monotonic() + 150
        while time.monotonic() < deadline:  # until the mission flies, then a random moment later
            ts = out / "timeseries.csv"
            if ts.exists() and len(ts.read_text().splitlines()) > 1:
                break
            assert p.poll() is None, "run exited early"
            time.sleep(0.2)
        else:
            raise AssertionError("the mission never started")
        time.sleep(random.Random(seed).uniform(0.0, 3.0))
        os.kill(p.pid, signal.SIGKILL)
        p.wait(timeout=10)
        # its children see their parent gone and stop by themselves (lockstep: the run is
        # over without its clock; in real time the link-loss test shows the failsafe first)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and _children_of_run(out):
            time.sleep(0.2)
        assert not _children_of_run(out), "children of the killed run still running"
        summary = json.loads((out / "summary.json").read_text())
        assert summary["partial"] is True and summary["vehicle_ids"] == [1, 2, 3, 4]
        rows = list(csv.reader((out / "timeseries.csv").open()))
        assert len(rows) >= 2 and all(len(r) == len(rows[0]) for r in rows)
        assert abs(float(rows[-1][0]) - (summary["t_final"] - 0.1)) < 1.01  # flushed every second of mission
        mass = (out / "mass.csv").read_text().splitlines()
        assert len(mass) > 1 and all(len(line.split(",")) == 2 for line in mass)
        traffic = (out / "zenoh_traffic.csv").read_text()
        assert traffic.endswith("\n") and all(line.count(",") == 5 for line in traffic.splitlines())
        for tlog in sorted((out / "tlogs").rglob("*.tlog")):
            m = mavutil.mavlink_connection(str(tlog))
            types = set()
            while (msg := m.recv_msg()) is not None:
                types.add(msg.get_type())
            assert "HEARTBEAT" in types, tlog
        r = subprocess.run([sys.executable, "-m", "ground_station", "report", str(out)], capture_output=True,
                           text=True, cwd=REPO, timeout=120)
        assert r.returncode == 0, r.stderr
        assert (out / "report.html").stat().st_size > 1000
    finally:
        if p.poll() is None:
            p.kill()
        for pid in _children_of_run(out):
            os.kill(int(pid), signal.SIGKILL)
