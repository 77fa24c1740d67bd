"""One lockstep mission across three hosts, for real: Linux network namespaces.

(benchmarks/multihost.py ``fly`` lays it out.) The ground-station host runs ``python -m
ground_station run`` (its router, the plume, the clock) and starts no agent or mock itself
(``--external``). Agent host A runs two agents in
one process and their mock autopilots, as clients of the ground station's router across
its veth link. Agent host B runs a router of its own (``python -m ground_station router``,
linked upstream to the ground station's), and its agents and mocks are clients of that
one. Every address lives only inside these namespaces (tests/netns.py). The mission still
equals ``sim`` bit for bit, read back from the files ``run`` wrote.
"""

from pathlib import Path

import numpy as np

from benchmarks.multihost import fly
from ground_station.outputs import from_sim_result, load_run
from ground_station.simulate import simulate
from sprayswarm.config import load_mission

REPO = Path(__file__).resolve().parent.parent


def test_lockstep_mission_over_three_namespaced_hosts_equals_sim(netns, tmp_path):
    m = load_mission(REPO / "config/paper/consensus.toml", ["run.duration_s=2.0"])
    flight = fly(netns, m, tmp_path, timeout_s=300)
    text = flight.logs
    assert flight.rc == 0, text["gs"][-2000:] + text["a-agents"][-1500:] + text["b-agents"][-1500:]
    assert "start-up of vehicle 3" in text["b-agents"] and "start-up of vehicle 1" in text["a-agents"]
    assert "host[3-4]" in text["b-agents"] and "host[1-2]" in text["a-agents"]
    m, out = flight.mission, flight.out
    assert all(ep.startswith("tcp/198.1") for ep in m.run.router_listen)  # addresses inside the namespaces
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
