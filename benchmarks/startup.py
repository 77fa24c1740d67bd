"""An onboard agent's start-up: from ``exec`` of ``python -m onboard`` to its first heartbeat
sent to the autopilot.

The ground station's router (``ground_station.router.Router``) and the vehicle's mock
autopilot (``sim_bridge.MockAutopilot``, realtime clock) run in this process and are up
before the agent starts. The agent then does what it does on a companion computer: Python
and its imports, loading and validating the mission, its Zenoh session (a client of the
router) and subscriptions, the MAVLink link, waiting for the autopilot's heartbeat, and then
sending its own (the GCS heartbeat ArduPilot's failsafe needs). The clock stops when the mock
has received that heartbeat (polled every millisecond); the agent is then stopped.

An agent cannot send before it hears the autopilot (``udpin``: it learns the peer's address
from it), so the wait for the autopilot's heartbeat is part of the start-up. The first row
asks the mock (with a MAVLink ``SET_MESSAGE_INTERVAL``, before the agent starts) for a
heartbeat every 20 ms, so that wait costs at most 20 ms and the row measures the agent; the
second row keeps the autopilots' usual 1 Hz, which adds up to 1 s (0.5 s on average). Each
row is the median of ``REPEATS`` runs, each with a fresh mock; ``agent_cpu_s`` is the agent's
user + system CPU up to that moment. Target (reported, never asserted): median ≤ 1 s.
"""

from __future__ import annotations

import logging
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from .common import REPO, failed_row, median, proc_cpu_s

__all__ = ["rows", "startup_s", "TARGET_S"]

log = logging.getLogger(__name__)

TARGET_S = 1.0
REPEATS = 5
FAST_HEARTBEAT_S = 0.02
CONFIG = REPO / "config" / "paper" / "consensus.toml"


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _ask_heartbeat_interval(port: int, sysid: int, compid: int, interval_s: float) -> None:
    """Over MAVLink, as a GCS would: hear the mock on ``port``, ask it for HEARTBEAT every
    ``interval_s`` and wait for its ACK. The port is free again afterwards, for the agent."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    link = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=254)
    try:
        if link.recv_match(type="HEARTBEAT", blocking=True, timeout=5) is None:
            raise TimeoutError(f"no heartbeat from the mock on udp {port}")
        link.mav.command_long_send(sysid, compid, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                   0, interval_s * 1e6, 0, 0, 0, 0, 0)
        ack = link.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
        if ack is None or ack.result != mavutil.mavlink.MAV_RESULT_ACCEPTED:
            raise RuntimeError(f"the mock did not accept SET_MESSAGE_INTERVAL: {ack}")
    finally:
        link.close()


def startup_s(fast_heartbeat: bool, workdir: Path) -> tuple[float, float | None]:
    """One start: (wall s from exec to the first heartbeat received by the mock, agent CPU s)."""
    from ground_station.mission_run import with_free_ports
    from ground_station.router import Router
    from sim_bridge import MockAutopilot
    from sprayswarm.config import load_mission, mission_to_toml

    m = with_free_ports(load_mission(CONFIG))
    vid = m.vehicle_ids[0]
    v = m.vehicle(vid).model_copy(update={"mavlink_port": _free_udp_port()})
    m = m.model_copy(update={"vehicles": [v] + [x for x in m.vehicles if x.id != vid]})
    cfg = workdir / f"mission-{v.port}.toml"
    cfg.write_text(mission_to_toml(m))
    mock = MockAutopilot.from_mission(m, vid, clock="realtime").start()
    try:
        with Router(m.run.router_listen):
            if fast_heartbeat:
                _ask_heartbeat_interval(v.port, mock.sysid, mock.compid, FAST_HEARTBEAT_S)
            env = {k: val for k, val in os.environ.items() if not k.startswith("PYTHON")}
            t0 = time.perf_counter()
            agent = subprocess.Popen([sys.executable, "-m", "onboard", "--config", str(cfg), "--vehicle", str(vid)],
                                     cwd=workdir, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
            try:
                deadline = t0 + 30.0
                while mock.last_gcs_heartbeat is None:
                    if agent.poll() is not None:
                        raise RuntimeError(f"the agent exited with {agent.returncode}: "
                                           f"{agent.stderr.read().decode(errors='replace')[-300:]}")
                    if time.perf_counter() > deadline:
                        raise TimeoutError("no heartbeat from the agent within 30 s")
                    time.sleep(0.001)
                wall = time.perf_counter() - t0
                cpu = proc_cpu_s(agent.pid)
            finally:
                agent.terminate()
                try:
                    agent.communicate(timeout=15)
                except subprocess.TimeoutExpired:
                    agent.kill()
                    agent.communicate()
    finally:
        mock.stop()
    return wall, cpu


def _row(fast_heartbeat: bool, repeats: int) -> dict:
    label = (f"agent start-up, autopilot heartbeat every {FAST_HEARTBEAT_S * 1e3:g} ms" if fast_heartbeat
             else "agent start-up, autopilot heartbeat at 1 Hz")
    try:
        with tempfile.TemporaryDirectory(prefix="sw-startup-") as tmp:
            runs = [startup_s(fast_heartbeat, Path(tmp)) for _ in range(repeats)]
    except Exception as e:  # noqa: BLE001 - reported as a failed row, the other rows still run
        log.exception("start-up benchmark failed")
        return failed_row(label, e)
    walls = [w for w, _ in runs]
    cpus = [c for _, c in runs if c is not None]
    med = median(walls)
    return {
        "benchmark": label,
        "runs": repeats,
        "median_s": med,
        "min_s": min(walls),
        "max_s": max(walls),
        "agent_cpu_s": median(cpus) if cpus else None,
        "target": f"median <= {TARGET_S:g} s" if fast_heartbeat else None,
        "met": (med <= TARGET_S) if fast_heartbeat else None,
    }


def rows(quick: bool = False) -> list[dict]:
    """The start-up with a fast autopilot heartbeat (the agent's own cost) and with the usual
    1 Hz. ``quick``: the first row only, 2 runs."""
    if quick:
        return [_row(True, 2)]
    return [_row(True, REPEATS), _row(False, REPEATS)]


if __name__ == "__main__":
    for r in rows():
        print(r)
