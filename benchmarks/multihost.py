"""One lockstep mission over three hosts: Linux network namespaces (``tests/netns.py``).

The ground-station host runs ``python -m ground_station run --external ...`` (router, plume,
clock; no agent or mock of its own). Agent host A runs the first half of the vehicles
(``sim_bridge`` and one ``onboard --vehicles`` process) as clients of the ground station's
router across its veth link; agent host B runs the second half behind a router of its own
(``python -m ground_station router --connect``). :func:`fly` is shared by the test that
checks the mission equals ``sim`` and by the benchmark row (:func:`namespaced_row`), which
reports the ground station's own ``timing_s`` (what ``run`` prints). Needs root.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path

from sprayswarm.config import Mission, mission_to_toml
from sprayswarm.vehicle_ids import format_ids

from .common import REPO, failed_row, load_avg

__all__ = ["fly", "Flight", "namespaced_row"]

PORT = 7447

_WAIT_FOR_PORT = """
import socket, sys, time
end = time.monotonic() + float(sys.argv[3])
while time.monotonic() < end:
    try:
        socket.create_connection((sys.argv[1], int(sys.argv[2])), timeout=0.5).close()
        sys.exit(0)
    except OSError:
        time.sleep(0.1)
sys.exit(1)
"""


@dataclass
class Flight:
    out: Path  # the ground station's run directory
    mission: Mission
    rc: int
    logs: dict[str, str]  # process name -> its output


def _wait_port(net, host, addr: str, port: int, timeout_s: float = 60.0) -> None:
    r = net.run(host, [sys.executable, "-c", _WAIT_FOR_PORT, addr, str(port), str(timeout_s)],
                timeout=timeout_s + 30)
    if r.returncode != 0:
        raise RuntimeError(f"{addr}:{port} not reachable from {host.label}")


def fly(net, mission: Mission, work: Path, timeout_s: float = 600.0, *, clock: str = "lockstep",
        split: tuple[list[int], list[int]] | None = None, during=None, tlogs: bool = False,
        agent_args: tuple[str, ...] = ()) -> Flight:
    """Fly ``mission`` over three new hosts of ``net``; its router endpoints are replaced by the
    ground station's veth addresses and its clock by ``clock``. ``split`` gives the vehicles of
    agent hosts A and B (default: the first half, the rest). ``during(net, links, run_dir)`` runs
    in a thread once every process has started (``links`` maps "a" and "b" to the ground
    station's link with each host), to cut links mid-mission. ``tlogs`` keeps the mocks' tlogs in
    ``work/mock-tlogs`` and the agents' in ``work/agent-tlogs``. Returns when the ground station
    exits."""
    gs, a, b = net.host("gs"), net.host("a"), net.host("b")
    la, lb = net.link(gs, a), net.link(gs, b)
    ep_a, ep_b = f"tcp/{gs.addr(la)}:{PORT}", f"tcp/{gs.addr(lb)}:{PORT}"
    m = mission.model_copy(update={"run": mission.run.model_copy(update={"router_listen": [ep_a, ep_b],
                                                                         "clock": clock})})
    ids = m.vehicle_ids
    ids_a, ids_b = split or (ids[:len(ids) // 2], ids[len(ids) // 2:])
    half_a, half_b = format_ids(sorted(ids_a)), format_ids(sorted(ids_b))
    cfg = work / "mission.toml"
    cfg.write_text(mission_to_toml(m))
    names = ("gs", "a-bridge", "a-agents", "b-router", "b-bridge", "b-agents")
    files = {n: (work / f"{n}.log").open("w") for n in names}

    def start(host, name, argv):
        if name.endswith("agents"):
            argv = [*argv, *agent_args]
        if tlogs and name.endswith(("bridge", "agents")):
            argv = [*argv, "--tlog-dir", str(work / ("mock-tlogs" if name.endswith("bridge") else "agent-tlogs"))]
        return net.popen(host, [sys.executable, *argv], stdout=files[name], stderr=subprocess.STDOUT, cwd=REPO)

    worker = None
    try:
        ground = start(gs, "gs", ["-m", "ground_station", "run", str(cfg), "--out", str(work / "gs-run"), "--quiet",
                                  "--external", format_ids(ids)])
        _wait_port(net, a, gs.addr(la), PORT)
        start(a, "a-bridge", ["-m", "sim_bridge", "--config", str(cfg), "--router", ep_a, "--vehicles", half_a])
        agents = [start(a, "a-agents", ["-m", "onboard", "--mission", m.name, "--router", ep_a, "--vehicles", half_a])]
        local = f"tcp/127.0.0.1:{PORT + 1}"
        start(b, "b-router", ["-m", "ground_station", "router", "--listen", local, "--connect", ep_b])
        _wait_port(net, b, "127.0.0.1", PORT + 1)
        start(b, "b-bridge", ["-m", "sim_bridge", "--config", str(cfg), "--router", local, "--vehicles", half_b])
        agents.append(start(b, "b-agents", ["-m", "onboard", "--mission", m.name, "--router", local,
                                            "--vehicles", half_b]))
        if during is not None:
            worker = threading.Thread(target=during, args=(net, {"a": la, "b": lb}, work / "gs-run"), daemon=True)
            worker.start()
        rc = ground.wait(timeout=timeout_s)
        if worker is not None:
            worker.join(timeout=30)
        # the agents end their missions after the ground station's end: let them finish their logs
        for p in agents:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                pass
    finally:
        for f in files.values():
            f.close()
    return Flight(work / "gs-run", m, rc, {n: (work / f"{n}.log").read_text() for n in names})


def namespaced_row(mission: Mission, label: str) -> dict:
    """Lockstep speed of ``mission`` on two agent hosts in namespaces (``run``'s timing_s)."""
    name = f"lockstep speed, {label}, two agent hosts in network namespaces (B behind its own router)"
    table = "lockstep speed (simulated s per wall s, ticks only)"
    sys.path.insert(0, str(REPO))
    from tests.netns import Net, unavailable

    reason = unavailable()
    if reason:
        return failed_row(name, f"skipped: {reason}", table=table, n_uav=len(mission.vehicles))
    try:
        with Net() as net, tempfile.TemporaryDirectory(prefix="sprayswarm-bench-") as tmp:
            flight = fly(net, mission, Path(tmp))
            if flight.rc != 0:
                raise RuntimeError(f"ground station exit {flight.rc}: {flight.logs['gs'].strip().splitlines()[-1:]}")
            timing = json.loads((flight.out / "summary.json").read_text())["timing_s"]
    except Exception as e:  # noqa: BLE001
        return failed_row(name, e, table=table, n_uav=len(mission.vehicles))
    return {"table": table, "benchmark": name, "n_uav": len(mission.vehicles), "sim_s": mission.run.duration_s,
            "runs": 1, "startup_s": timing["startup"], "x_real_time": timing["x_real_time"],
            "shutdown_s": timing["end"], "load_avg": load_avg()}
