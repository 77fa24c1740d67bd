"""One lockstep mission across three hosts, for real: Linux network namespaces.

The ground-station host runs ``python -m ground_station run`` (its router, the plume, the
clock) and starts no agent or mock itself (``--external``). Agent host A runs two agents in
one process and their mock autopilots, as clients of the ground station's router across
its veth link. Agent host B runs a router of its own (``python -m ground_station router``,
linked upstream to the ground station's), and its agents and mocks are clients of that
one. Every address lives only inside these namespaces (tests/netns.py). The mission still
equals ``sim`` bit for bit, read back from the files ``run`` wrote.
"""

import subprocess
import sys
from pathlib import Path

import numpy as np

from ground_station.outputs import from_sim_result, load_run
from ground_station.simulate import simulate
from sprayswarm.config import load_mission, mission_to_toml

REPO = Path(__file__).resolve().parent.parent
PORT = 7447

WAIT_FOR_PORT = """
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


def _wait_port(net, host, addr, port, timeout_s=60.0):
    r = net.run(host, [sys.executable, "-c", WAIT_FOR_PORT, addr, str(port), str(timeout_s)], timeout=timeout_s + 30)
    assert r.returncode == 0, f"{addr}:{port} not reachable from {host.label}"


def test_lockstep_mission_over_three_namespaced_hosts_equals_sim(netns, tmp_path):
    gs, a, b = netns.host("gs"), netns.host("a"), netns.host("b")
    la, lb = netns.link(gs, a), netns.link(gs, b)
    ep_a, ep_b = f"tcp/{gs.addr(la)}:{PORT}", f"tcp/{gs.addr(lb)}:{PORT}"
    m = load_mission(REPO / "config/paper/consensus.toml",
                     ["run.duration_s=2.0", f'run.router_listen=["{ep_a}", "{ep_b}"]'])
    cfg = tmp_path / "mission.toml"
    cfg.write_text(mission_to_toml(m))
    out = tmp_path / "gs"
    logs = {name: (tmp_path / f"{name}.log").open("w") for name in ("gs", "a-bridge", "a-agents", "b-router",
                                                                       "b-bridge", "b-agents")}
    py = [sys.executable]

    def start(host, name, argv):
        return netns.popen(host, [*py, *argv], stdout=logs[name], stderr=subprocess.STDOUT, cwd=REPO)

    ground = start(gs, "gs", ["-m", "ground_station", "run", str(cfg), "--out", str(out), "--quiet",
                              "--external", "1-4"])
    _wait_port(netns, a, gs.addr(la), PORT)
    # host A: straight to the ground station's router
    start(a, "a-bridge", ["-m", "sim_bridge", "--config", str(cfg), "--router", ep_a, "--vehicles", "1-2"])
    start(a, "a-agents", ["-m", "onboard", "--mission", m.name, "--router", ep_a, "--vehicles", "1-2"])
    # host B: behind a router of its own, linked upstream
    local = f"tcp/127.0.0.1:{PORT + 1}"
    start(b, "b-router", ["-m", "ground_station", "router", "--listen", local, "--connect", ep_b])
    _wait_port(netns, b, "127.0.0.1", PORT + 1)
    start(b, "b-bridge", ["-m", "sim_bridge", "--config", str(cfg), "--router", local, "--vehicles", "3-4"])
    agents_b = start(b, "b-agents", ["-m", "onboard", "--mission", m.name, "--router", local, "--vehicles", "3-4"])
    try:
        rc = ground.wait(timeout=300)
    finally:
        for f in logs.values():
            f.flush()
    text = {name: (tmp_path / f"{name}.log").read_text() for name in logs}
    assert rc == 0, text["gs"][-2000:] + text["a-agents"][-1500:] + text["b-agents"][-1500:]
    assert agents_b.wait(timeout=60) == 0, text["b-agents"][-2000:]
    assert "start-up of vehicle 3" in text["b-agents"] and "start-up of vehicle 1" in text["a-agents"]
    run = load_run(out)
    ref = from_sim_result(simulate(m))
    np.testing.assert_array_equal(run.t, ref.t)
    np.testing.assert_array_equal(run.P, ref.P)
    np.testing.assert_array_equal(run.mass, ref.mass)
    for arr in ("east_m", "north_m", "spray_rate", "spray_cum"):
        np.testing.assert_array_equal(getattr(run, arr), getattr(ref, arr), err_msg=arr)
    # the traffic crossed both links: every vehicle's truth reached the ground station
    traffic = (out / "zenoh_traffic.csv").read_text()
    assert all(f"/uav/{v}/truth" in traffic for v in m.vehicle_ids)
