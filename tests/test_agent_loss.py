"""An agent dies mid-mission (SIGKILL), and a companion computer reboots: real subprocesses,
real Zenoh liveliness, the mocks' companion-loss failsafes (sim_bridge/failsafe.py).

The mission must go on with the rest of the swarm, end with every output written, drop the
dead vehicle from every other agent's partition, and fly the lost vehicle by its autopilot's
failsafe with the pump stopped. A restarted agent rejoins when its vehicle is still flying,
healthy and in a mode it may take back, and stays out (saying why) otherwise.
"""

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from ground_station.mission_run import RunOptions, run_mission, with_free_ports
from ground_station.outputs import from_sim_result, load_run, write_run
from sprayswarm.config import load_mission

REPO = Path(__file__).resolve().parent.parent
CONSENSUS = REPO / "config/paper/consensus.toml"


def _agent_pid(m, vid: int) -> int:
    out = subprocess.run(["pgrep", "-f", f"onboard --mission {m.name} --router {m.run.router_listen[0]} "
                                         f"--vehicle {vid} "], capture_output=True, text=True).stdout.split()
    assert out, f"agent {vid} not found"
    return int(out[0])


def _kill_agent(m, vid: int) -> tuple[float, list[str]]:
    """SIGKILL agent ``vid``; returns the wall time and its command line (to restart it)."""
    pid = _agent_pid(m, vid)
    argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[:-1]
    os.kill(pid, signal.SIGKILL)
    return time.time(), [a.decode() for a in argv]


def _plans_without(log_dir: Path, lost: int, vids) -> dict[int, float]:
    """Wall time at which each agent first planned without vehicle ``lost`` (from its log)."""
    out = {}
    for v in vids:
        text = (log_dir / f"agent{v}.log").read_text()
        m = re.search(rf"plans without vehicle {lost} \(.*?wall ([0-9.]+)\)", text)
        assert m, f"agent {v} never planned without vehicle {lost}"
        out[v] = float(m.group(1))
    return out


def _heartbeats(tlog: Path, sysid: int):
    """(wall time, custom_mode, armed) of every HEARTBEAT from ``sysid`` in a tlog."""
    mlog = mavutil.mavlink_connection(str(tlog))
    out = []
    while (msg := mlog.recv_match(type="HEARTBEAT")) is not None:
        if msg.get_srcSystem() == sysid:
            out.append((msg._timestamp, msg.custom_mode, bool(msg.base_mode & 128)))
    return out


PX4_LAND = (4 << 16) | (6 << 24)
ARDUPILOT_RTL = 6


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_agent_killed_mid_mission_lockstep_the_swarm_flies_on(tmp_path, flavour):
    """Lockstep: agent 2 is SIGKILLed at t = 3 s of 6. The run does not fail: every other agent
    drops vehicle 2 (liveliness) and plans without it, the ground station records the loss,
    vehicle 2's mock steps on the ground station's clock under its autopilot's failsafe (PX4:
    offboard lost → Land; ArduPilot: GCS failsafe → RTL) with the pump off, the plume keeps its
    true position, and summary, time series and figures are written."""
    m = load_mission(CONSENSUS, ["run.duration_s=6.0"])
    vehicles = list(m.vehicles)
    params = {"FS_GCS_TIMEOUT": 1.0} if flavour == "ardupilot" else {}  # the lockstep run is ~5x real time
    vehicles[1] = vehicles[1].model_copy(update={"flavour": flavour, "autopilot_params": params})
    m = with_free_ports(m.model_copy(update={"vehicles": vehicles}))
    killed = {}

    def progress(rec):
        if rec.tick == 30 and not killed:
            killed["wall"], _ = _kill_agent(m, 2)

    res = run_mission(m, RunOptions(out=tmp_path, progress=progress, tick_timeout_s=20))
    assert len(res.ticks) == 60 and res.summary()["mass_balance_error"] < 1e-10
    write_run(from_sim_result(res), tmp_path)
    data = load_run(tmp_path)
    assert len(data.t) == 60 and (tmp_path / "trajectories.png").stat().st_size > 0
    lost = [e for e in res.extra["events"] if e["kind"] == "vehicle_lost"]
    assert [e["vehicle_id"] for e in lost] == [2] and 2.9 <= lost[0]["t_s"] <= 3.5, lost
    assert res.extra["lost_vehicles"] == [2]
    when = _plans_without(tmp_path / "logs", 2, (1, 3, 4))
    assert all(t > killed["wall"] for t in when.values())
    print(f"\nkill -> every other agent plans without vehicle 2 ({flavour}, lockstep): "
          f"{max(when.values()) - killed['wall']:.3f} s")
    # the autopilot's failsafe, in its own tlog: PX4 lands, ArduPilot returns to launch
    hb = [h for h in _heartbeats(tmp_path / "tlogs" / "mock" / "vehicle2.tlog", 2) if h[0] > killed["wall"]]
    want = PX4_LAND if flavour == "px4" else ARDUPILOT_RTL
    assert any(mode == want for _, mode, _ in hb), hb[-3:]
    # the pump stopped: vehicle 2's true spray rate is zero by the end, and the plume saw it
    rate2 = np.array([r.spray_rate[1] for r in res.ticks])
    assert rate2[-5:].max() == 0.0 and rate2[25:30].max() > 0.0
    # the plume took vehicle 2's true position from its mock after the kill (RTL moves it home)
    pos2 = np.array([r.pos[1] for r in res.ticks])
    if flavour == "ardupilot":
        home = np.array([m.vehicles[1].start_east_m, m.vehicles[1].start_north_m])
        assert np.linalg.norm(pos2[-1] - home) < np.linalg.norm(pos2[35] - home)
    # the other agents did not stop: they finished the mission normally
    for v in (1, 3, 4):
        assert "mission_end" in " ".join(e["kind"] for e in res.extra["events"] if e["vehicle_id"] == v)


def test_agent_killed_realtime_measures_the_swarm_dropping_it(tmp_path):
    """Real time: agent 2 is SIGKILLed at t ≈ 2 s; report how long until every other agent plans
    without it (the target is ≤ 1 s: liveliness tells in milliseconds, the next tick plans)."""
    m = with_free_ports(load_mission(CONSENSUS, ["run.clock=realtime", "run.duration_s=5.0"]))
    killed = {}

    def progress(rec):
        if rec.tick == 20 and not killed:
            killed["wall"], _ = _kill_agent(m, 2)

    res = run_mission(m, RunOptions(out=tmp_path, progress=progress))
    assert len(res.ticks) == 50
    when = _plans_without(tmp_path / "logs", 2, (1, 3, 4))
    latency = max(when.values()) - killed["wall"]
    assert latency > 0
    res.extra["loss_latency_s"] = latency
    print(f"\nkill -> every other agent plans without vehicle 2 (real time): {latency:.3f} s (target <= 1 s)")
    assert [e["vehicle_id"] for e in res.extra["events"] if e["kind"] == "vehicle_lost"] == [2]
