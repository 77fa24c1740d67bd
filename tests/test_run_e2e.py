"""The distributed stack end to end: real subprocesses (mock autopilots, one agent per UAV),
real Zenoh on loopback, real MAVLink over UDP.

The central proof: in lockstep, ``run`` and ``sim`` on the same config agree on P(t) and on
every UAV's trajectory within 1e-6 relative, so the agents really run the controller on
distributed data (they have no access to the plume or to each other's internals).
"""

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

from ground_station.figures import FIGURES
from ground_station.mission_run import RunFailed, RunOptions, run_mission, with_free_ports
from ground_station.outputs import load_run
from ground_station.simulate import simulate
from sprayswarm.layout import zone_grid
from sprayswarm.config import Vehicle, load_mission

REPO = Path(__file__).resolve().parent.parent
PAPER = ["cvt", "consensus", "cvt_spray_limit", "consensus_spray_limit"]


def _assert_agree(sim_res, run_res, rel=1e-6):
    P_s, P_r = sim_res.mass, run_res.mass
    assert P_s.shape == P_r.shape
    np.testing.assert_allclose(run_res.mass_t, sim_res.mass_t, rtol=0, atol=1e-12)
    assert np.abs(P_r - P_s).max() <= rel * np.abs(P_s).max(), np.abs(P_r - P_s).max()
    pos_s = np.array([r.pos for r in sim_res.ticks])
    pos_r = np.array([r.pos for r in run_res.ticks])
    scale = max(sim_res.mission.domain.width_m, sim_res.mission.domain.height_m)
    assert np.abs(pos_r - pos_s).max() <= rel * scale, np.abs(pos_r - pos_s).max()
    np.testing.assert_allclose(run_res.spray_total, sim_res.spray_total, rtol=rel, atol=1e-9)


def _assert_identical(a, b):
    """Bit for bit: the same ∫ρ at every sub-step, the same final field, every UAV at the
    same position with the same spray at every tick."""
    np.testing.assert_array_equal(a.mass_t, b.mass_t)
    np.testing.assert_array_equal(a.mass, b.mass)
    np.testing.assert_array_equal(a.final_rho, b.final_rho)
    np.testing.assert_array_equal(np.array([r.pos for r in a.ticks]), np.array([r.pos for r in b.ticks]))
    np.testing.assert_array_equal(np.array([r.spray_rate for r in a.ticks]),
                                  np.array([r.spray_rate for r in b.ticks]))
    np.testing.assert_array_equal(a.spray_total, b.spray_total)


def _with_hosts(m, hosts):
    return m.model_copy(update={"run": m.run.model_copy(update={"agent_hosts": hosts})})


def _no_children_left(out: Path):
    ps = subprocess.run(["ps", "-eo", "pid,args"], capture_output=True, text=True).stdout
    assert str(out) not in ps, f"processes of {out} still running:\n{ps}"


def _premission_clock_slope(tlog: Path) -> float:
    """How fast a lockstep mock's own seconds ran against its tlog's wall clock before the
    mission (its time_boot_ms restarts at mission time 0 when the lockstep clock starts)."""
    log = mavutil.mavlink_connection(str(tlog))
    stamps = []
    while (msg := log.recv_match(type="GLOBAL_POSITION_INT")) is not None:
        if stamps and msg.time_boot_ms < stamps[-1][1] * 1000.0:
            break
        stamps.append((msg._timestamp, msg.time_boot_ms / 1000.0))
    wall, boot = np.array(stamps).T
    assert len(wall) >= 5 and wall[-1] - wall[0] > 0.2, stamps
    return float(np.polyfit(wall - wall[0], boot - boot[0], 1)[0])


@pytest.mark.parametrize("name", PAPER)
def test_lockstep_run_with_agent_hosts_equals_per_vehicle_run_and_sim(tmp_path, name):
    """The layout changes nothing: two agent hosts of two agents, one process per agent
    and the one-process sim give the same mission bit for bit. Nor does the speed-up of the
    real-time clock around the mission: the hosted run takes off with ``run.speedup = "auto"``
    (its mocks' seconds run 5 times the wall clock, checked in the tlog), and in two cases the
    per-vehicle run takes off at 1×."""
    m = with_free_ports(load_mission(REPO / "config/paper" / f"{name}.toml"))
    assert m.run.speedup == "auto" and m.speedup == 5.0
    hosted = run_mission(_with_hosts(m, 2), RunOptions(out=tmp_path / "hosts"))
    assert sorted(p.name for p in (tmp_path / "hosts" / "logs").iterdir()) == ["host1.log", "host2.log",
                                                                                "sim_bridge.log"]
    assert _premission_clock_slope(tmp_path / "hosts" / "tlogs" / "mock" / "vehicle1.tlog") == pytest.approx(5.0, rel=0.05)
    alone_m = _with_hosts(m, "per_vehicle")
    if name in ("consensus", "cvt_spray_limit"):
        alone_m = alone_m.model_copy(update={"run": alone_m.run.model_copy(update={"speedup": 1.0})})
    alone = run_mission(alone_m, RunOptions(out=tmp_path / "alone"))
    assert (tmp_path / "alone" / "logs" / "agent4.log").exists()
    sim_res = simulate(m)
    _assert_agree(sim_res, hosted)
    _assert_identical(hosted, alone)
    _assert_identical(hosted, sim_res)
    _no_children_left(tmp_path)


def test_lockstep_run_at_speedup_rides_out_a_wall_clock_stall(tmp_path):
    """``run.speedup = "auto"`` (5×) speeds up the mocks' seconds around a lockstep mission,
    not the agents' link watchdog: the ground station stalls 9 s of wall time mid-mission (more
    than a fifth of the lockstep link timeout, 40 s) and no agent holds, none is lost, and the
    run still equals ``sim`` bit for bit."""
    m = with_free_ports(load_mission(REPO / "config/paper/consensus.toml", ["run.duration_s=2.0"]))
    assert m.speedup == 5.0

    def progress(rec):
        if rec.tick == 5:
            time.sleep(9.0)

    res = run_mission(_with_hosts(m, 2), RunOptions(out=tmp_path, progress=progress))
    kinds = [e["kind"] for e in res.extra["events"]]
    assert "failsafe" not in kinds and res.extra["lost_vehicles"] == [], res.extra["events"]
    _assert_identical(res, simulate(m))


def test_mixed_flavours_and_mavsdk_backend_agree_with_sim(tmp_path):
    """ArduPilot (PWM spray on a servo, GUIDED) and PX4 through the MAVSDK 4 backend, in the
    global-int frame: the sim models the same quantization, so agreement stays this tight."""
    m = load_mission(REPO / "config/paper/consensus.toml",
                     ["run.duration_s=3.0", "run.setpoint_frame=global_int"])
    vehicles = list(m.vehicles)
    # (vehicle 1's agent sends as system 245, beside a ground station at 255: its checklist
    # reads the mock's SYSID_MYGCS, which the mission set to it)
    vehicles[0] = vehicles[0].model_copy(update={"flavour": "ardupilot", "agent_system_id": 245})
    vehicles[2] = vehicles[2].model_copy(update={"backend": "mavsdk"})
    m = with_free_ports(m.model_copy(update={"vehicles": vehicles}))
    run_res = run_mission(m, RunOptions(out=tmp_path))
    _assert_agree(simulate(m), run_res)
    alog = mavutil.mavlink_connection(str(tmp_path / "tlogs" / "uav1.tlog"))
    ours = set()
    while (msg := alog.recv_msg()) is not None:
        if msg.get_type() in ("HEARTBEAT", "COMMAND_LONG") and msg.get_srcSystem() != vehicles[0].sysid:
            ours.add(msg.get_srcSystem())
    assert ours == {245}, ours
    # every UAV has its agent's tlog, the MAVSDK one written by the tap in front of MAVSDK
    mlog = mavutil.mavlink_connection(str(tmp_path / "tlogs" / "uav3.tlog"))
    types = set()
    while (msg := mlog.recv_msg()) is not None:
        types.add(msg.get_type())
    assert {"HEARTBEAT", "GLOBAL_POSITION_INT", "SET_POSITION_TARGET_GLOBAL_INT", "COMMAND_ACK"} <= types
    assert "BAD_DATA" not in types


def test_failed_and_noisy_sensors_agree_with_sim(tmp_path):
    """Failed sensors never publish; every agent still gets exactly the readings sim uses (on
    per-sensor keys: one Zenoh key a sensor, its subscriptions following the UAV)."""
    m = with_free_ports(load_mission(REPO / "config/examples/sensor_noise.toml",
                                     ["run.duration_s=3.0", "sensors.transport=per_sensor"]))
    run_res = run_mission(m, RunOptions(out=tmp_path))
    _assert_agree(simulate(m), run_res)


def test_tile_transport_agrees_with_sim(tmp_path):
    """Readings batched per tile (a mesh gateway), with failed sensors left out of the batches."""
    m = with_free_ports(load_mission(REPO / "config/examples/sensor_noise.toml",
                                     ["run.duration_s=3.0", "sensors.transport=tiles"]))
    run_res = run_mission(m, RunOptions(out=tmp_path))
    _assert_agree(simulate(m), run_res)
    traffic = (tmp_path / "zenoh_traffic.csv").read_text()
    assert "SensorBatch" in traffic and "SensorReading" not in traffic


def test_limited_comm_range_zoned_exchange_agrees_with_sim(tmp_path):
    """Nine UAVs whose communication range (0.3 m) is shorter than the domain: states and
    cells travel on zone keys and each agent subscribes only to the zones near it, yet every
    tick waits for every UAV that can be in range, so the run still equals sim."""
    base = load_mission(REPO / "config/paper/consensus.toml",
                        ["run.duration_s=3.0", "control.comm_range_m=0.3", "control.r_s=0.15"])
    vehicles = [Vehicle(id=1 + 3 * j + i, start_east_m=(i + 0.5) / 3, start_north_m=(j + 0.5) / 3)
                for j in range(3) for i in range(3)]
    m = with_free_ports(base.model_copy(update={"vehicles": vehicles}))
    run_res = run_mission(_with_hosts(m, 3), RunOptions(out=tmp_path / "hosts"))
    sim_res = simulate(m)
    _assert_agree(sim_res, run_res)
    traffic = (tmp_path / "hosts" / "zenoh_traffic.csv").read_text()
    assert "/uav/1/state/z" in traffic and "/uav/9/cell/z" in traffic
    grid = zone_grid(m)
    log1 = (tmp_path / "hosts" / "logs" / "host1.log").read_text()
    subscribed = int(log1.split("agent1 INFO onboard.agent: neighbour exchange:")[1]
                     .split("zones subscribed: ")[1].split()[0])
    assert 0 < subscribed < grid.nx * grid.ny  # the far corner's zones are not
    assert "host loop: 3 agents' mission ticks on one thread" in log1
    steps = re.search(r"host loop: (\d+) passes, (\d+) agent steps, [\d.]+ s of CPU stepping agents", log1)
    assert steps and int(steps[2]) >= 3 * 30, steps  # three agents, 30 ticks: each woken for every tick at least
    # three agent hosts of three (their ticks on one loop thread each, or on a thread an agent),
    # and one process per agent: the same mission, bit for bit
    alone = run_mission(_with_hosts(m, "per_vehicle"), RunOptions(out=tmp_path / "alone"))
    threaded_m = _with_hosts(m, 3)
    threaded_m = threaded_m.model_copy(update={"run": threaded_m.run.model_copy(update={"host_loop": "threads"})})
    threaded = run_mission(threaded_m, RunOptions(out=tmp_path / "threads"))
    assert "host loop" not in (tmp_path / "threads" / "logs" / "host1.log").read_text()
    _assert_identical(run_res, alone)
    _assert_identical(run_res, threaded)
    _assert_identical(run_res, sim_res)


def test_swarm_budget_ledger_over_limited_comm_agrees_with_sim_and_holds(tmp_path):
    """Nine UAVs, a 0.4 m communication range (each hears its grid neighbours), a swarm
    budget: the spray ledgers travel in the cells, the run equals sim, and the swarm's total
    stays within k_s while using most of it."""
    base = load_mission(REPO / "config/paper/consensus.toml",
                        ["run.duration_s=3.0", "control.comm_range_m=0.4", "control.r_s=0.15",
                         "spray.budget=swarm", "spray.k_s=4.0", "spray.max_rate=2.0"])
    vehicles = [Vehicle(id=1 + 3 * j + i, start_east_m=(i + 0.5) / 3, start_north_m=(j + 0.5) / 3)
                for j in range(3) for i in range(3)]
    m = with_free_ports(base.model_copy(update={"vehicles": vehicles}))
    sim_res = simulate(m)
    run_res = run_mission(m, RunOptions(out=tmp_path))
    _assert_agree(sim_res, run_res)
    total = float(np.sum(run_res.spray_total))
    assert 0.8 * 4.0 < total <= 4.0 * (1 + 1e-9), total


def test_run_cli_writes_outputs_tlogs_and_traffic_log(tmp_path):
    out = tmp_path / "run"
    r = subprocess.run(
        [sys.executable, "-m", "ground_station", "run", str(REPO / "config/paper/consensus.toml"), "--out", str(out),
         "--auto-ports", "--quiet", "--set", "run.duration_s=1.5"],
        capture_output=True, text=True, cwd=REPO, timeout=180,
    )
    assert r.returncode == 0, r.stderr
    data = load_run(out)
    assert data.vehicle_ids == [1, 2, 3, 4] and len(data.t) == 15
    for f in ("summary.json", "timeseries.csv", "trajectories.png", "pollutant.png", "spray_rates.png",
              "source_distance.png", "zenoh_traffic.csv", "mission.toml"):
        assert (out / f).stat().st_size > 0, f
    # the forked renderers got the run's data at its last tick, before the landing: their
    # figures are the very bytes `sim` draws for the same mission once it has ended
    r = subprocess.run([sys.executable, "-m", "ground_station", "sim", str(REPO / "config/paper/consensus.toml"),
                        "--out", str(tmp_path / "sim"), "--quiet", "--set", "run.duration_s=1.5"],
                       capture_output=True, text=True, cwd=REPO, timeout=180)
    assert r.returncode == 0, r.stderr
    for name in FIGURES:
        assert (out / name).read_bytes() == (tmp_path / "sim" / name).read_bytes(), name
    traffic = (out / "zenoh_traffic.csv").read_text().splitlines()
    kinds = {line.split(",")[3] for line in traffic[1:]}
    assert {"SensorBatch", "ClockTick", "UavState", "UavCell", "UavStatus", "VehicleTruth"} <= kinds  # (2 x 2 tiles)
    # the ground station's own samples are logged once each: start, 15 ticks, end
    assert sum(line.split(",")[3] == "ClockTick" for line in traffic[1:]) == 17
    mavlogdump = Path(sys.executable).parent / "mavlogdump.py"
    for vid in data.vehicle_ids:
        tlog = out / "tlogs" / f"uav{vid}.tlog"
        d = subprocess.run([sys.executable, str(mavlogdump), "--types", "HEARTBEAT,GLOBAL_POSITION_INT", str(tlog)],
                           capture_output=True, text=True, timeout=60)
        assert d.returncode == 0, d.stderr
        assert "HEARTBEAT" in d.stdout and "GLOBAL_POSITION_INT" in d.stdout
    _no_children_left(out)


def test_realtime_run_completes(tmp_path):
    m = with_free_ports(load_mission(REPO / "config/paper/consensus.toml",
                                     ["run.clock=realtime", "run.duration_s=2.0"]))
    res = run_mission(m, RunOptions(out=tmp_path))
    s = res.summary()
    assert len(res.ticks) == 20 and s["mass_balance_error"] < 1e-10
    # UAV 3 starts nearest the source and has moved toward it
    assert np.linalg.norm(res.final_pos[2] - [0.8, 0.2]) < np.linalg.norm(np.array([0.66, 0.33]) - [0.8, 0.2])


@pytest.mark.parametrize("overrides", [[], ['spray.footprint="cell"', "spray.footprint_radius_m=0.3"]],
                         ids=["calibrated", "cell-footprint"])
def test_calibrated_consensus_run_equals_sim(tmp_path, overrides):
    """The calibrated parameters (an acceleration bound that binds, the final time the tables
    imply) and the ``cell`` spray footprint fly through the whole stack as in ``sim``, bit for bit."""
    m = with_free_ports(load_mission(REPO / "config/paper_calibrated/consensus.toml", overrides))
    assert m.control.max_accel_mps2 < 1.0
    seen = []  # the hook `run` draws its figures from: every tick, before the end is timed
    run_res = run_mission(m, RunOptions(out=tmp_path / "run", on_ticks_done=lambda res: seen.append(
        (len(res.ticks), "timing_s" in res.extra))))
    assert seen == [(len(run_res.ticks), False)] and len(run_res.ticks) == 54
    _assert_identical(run_res, simulate(m))
    _no_children_left(tmp_path)


@pytest.mark.parametrize("hosts, pattern, vids, who", [("per_vehicle", "--vehicle 2", [2], r"agent2"),
                                                       (2, "--vehicles 1-2", [1, 2], r"host1 \(vehicles 1-2\)")])
def test_crashed_agent_process_loses_its_vehicles_and_the_mission_flies_on(tmp_path, hosts, pattern, vids, who):
    """A lone agent or an agent host SIGKILLed mid-mission (lockstep, t = 2 s of 6): the run does
    not fail. Every vehicle the process held is lost (recorded once each, with the process
    named, or its liveliness token gone, whichever the ground station heard first), the others
    finish the mission, and no child is left."""
    m = with_free_ports(load_mission(REPO / "config/paper/consensus.toml",
                                     ["run.duration_s=6.0", f"run.agent_hosts={hosts}"]))
    killed = {}

    def progress(rec):
        if rec.tick == 20 and not killed:
            ps = subprocess.run(["pgrep", "-f", f"onboard --mission {m.name} --router {m.run.router_listen[0]} "
                                               f"{pattern} "], capture_output=True, text=True).stdout.split()
            assert ps, f"{pattern} not found"
            os.kill(int(ps[0]), signal.SIGKILL)
            killed["t"] = time.monotonic()

    res = run_mission(m, RunOptions(out=tmp_path, progress=progress, tick_timeout_s=20))
    assert killed and len(res.ticks) == 60 and res.summary()["mass_balance_error"] < 1e-10
    assert res.extra["lost_vehicles"] == vids
    lost = [e for e in res.extra["events"] if e["kind"] == "vehicle_lost"]
    assert sorted(e["vehicle_id"] for e in lost) == vids and all(1.9 <= e["t_s"] <= 2.6 for e in lost), lost
    for rec in res.extra["vehicle_events"]:
        assert rec["event"] == "lost" and re.fullmatch(who + r" exited with code -9|its liveliness token went away",
                                                       rec["reason"]), rec
    ended = {e["vehicle_id"] for e in res.extra["events"] if e["kind"] == "mission_end"}
    assert ended >= set(m.vehicle_ids) - set(vids), ended
    _no_children_left(tmp_path)


@pytest.mark.parametrize("hosts", [1, "per_vehicle"])
def test_an_agent_that_fails_its_start_up_ends_the_run_at_once_in_either_layout(tmp_path, hosts):
    """Vehicle 2 starts outside the geofence, so its pre-flight fails. A lone agent's process
    exits; a hosted one's host lives on with the others, and the run used to wait out its
    start timeout. Either way the run now fails within seconds with the vehicle's reason."""
    m = load_mission(REPO / "config/paper/consensus.toml", ["control.geofence_margin_m=0.05",
                                                            f"run.agent_hosts={hosts}"])
    v2 = m.vehicles[1].model_copy(update={"start_east_m": 0.02})
    m = with_free_ports(m.model_copy(update={"vehicles": [m.vehicles[0], v2, *m.vehicles[2:]]}))
    t0 = time.monotonic()
    with pytest.raises(RunFailed, match=r"vehicle 2: pre-flight check failed: vehicle inside geofence"):
        run_mission(m, RunOptions(out=tmp_path, start_timeout_s=120.0))
    assert time.monotonic() - t0 < 40.0
    _no_children_left(tmp_path)


def test_crashed_mock_bridge_is_reported_and_the_run_ends_cleanly(tmp_path):
    """A crashed child that flies no vehicle of its own (the mock bridge) still ends the run with
    one line; a crashed agent process does not (above, and tests/test_agent_loss.py)."""
    m = with_free_ports(load_mission(REPO / "config/paper/consensus.toml", ["run.duration_s=60.0"]))
    killed = {}

    def progress(rec):
        if rec.tick == 5 and not killed:
            ps = subprocess.run(["pgrep", "-f", f"sim_bridge --config {tmp_path / 'mission.toml'}"],
                                capture_output=True, text=True).stdout.split()
            assert ps, "sim_bridge not found"
            os.kill(int(ps[0]), signal.SIGKILL)
            killed["t"] = time.monotonic()

    with pytest.raises(RunFailed, match="sim_bridge exited with code -9|no vehicle truth"):
        run_mission(m, RunOptions(out=tmp_path, progress=progress, tick_timeout_s=20))
    assert time.monotonic() - killed["t"] < 30
    _no_children_left(tmp_path)


def _start_long_run(out: Path) -> subprocess.Popen:
    """`run` of the consensus case for 600 s (lockstep), to be interrupted."""
    return subprocess.Popen(
        [sys.executable, "-m", "ground_station", "run", str(REPO / "config/paper/consensus.toml"), "--out", str(out),
         "--auto-ports", "--quiet", "--set", "run.duration_s=600"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
    )


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_run_interrupted_cleans_up_every_child(tmp_path, sig):
    out = tmp_path / "run"
    p = _start_long_run(out)
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:  # wait until the mission is flying
            if (out / "zenoh_traffic.csv").exists() and "ClockTick" in (out / "zenoh_traffic.csv").read_text():
                break
            time.sleep(0.5)
        p.send_signal(sig)
        rc = p.wait(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert rc == 128 + sig  # as a shell reports a command its signal stopped: 130, 143
    assert "Traceback" not in p.stderr.read()
    time.sleep(0.5)
    _no_children_left(out)


def test_a_run_interrupted_in_its_take_off_stops_its_agents_before_their_autopilots(tmp_path):
    """Ctrl-C while the vehicles climb (lockstep): every child used to get SIGTERM at once, so
    the agents' last stop of the pump waited out its retries against mocks already gone, and the
    agent host was killed at the supervisor's deadline ("did not stop on SIGTERM; killing"),
    its logs cut short. The agents now stop first, each pump stop acknowledged."""
    out = tmp_path / "run"
    p = _start_long_run(out)
    try:
        log = out / "logs" / "host1.log"
        deadline = time.monotonic() + 90
        while not (log.exists() and "Arming motors" in log.read_text()):  # in the take-off
            assert time.monotonic() < deadline and p.poll() is None, "no take-off"
            time.sleep(0.02)
        p.send_signal(signal.SIGINT)
        _, stderr = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130 and "did not stop on SIGTERM" not in stderr, stderr
    text = log.read_text()
    assert "host loop:" in text.splitlines()[-1], text[-2000:]  # the host's own last line: it ended itself
    assert "CommandTimeout" not in text and "no COMMAND_ACK" not in text, text[-2000:]
    time.sleep(0.5)
    _no_children_left(out)


def test_garbage_to_every_listening_process_is_dropped_and_counted(tmp_path):
    """A rogue client floods every mission key with garbage and sends junk datagrams to every
    agent's MAVLink port during a lockstep run: nothing crashes, the drops are counted, and
    the result is still exactly sim's (nothing malformed leaked into the control loop)."""
    import random
    import socket
    import threading

    from sprayswarm import keys
    from sprayswarm.zenoh_conf import client_config, open_session

    m = with_free_ports(load_mission(REPO / "config/paper/consensus.toml", ["run.duration_s=2.0"]))
    name = m.name
    junk_keys = [keys.sensor(name, 7), keys.sensor(name, 400), keys.clock(name), keys.command(name),
                 keys.config(name) + "/x"] + [f(name, v) for v in m.vehicle_ids
                                              for f in (keys.uav_state, keys.uav_cell, keys.uav_truth,
                                                        keys.uav_status, keys.ready)]
    rnd = random.Random(1)
    payloads = [b"", b"SW", b"SW\x09" + b"\x00" * 8, b"SW\x01\x93\xa3Bad", bytes(rnd.randrange(256) for _ in range(64)),
                b"\xfd\x09\x00\x00\x00\x01\x01\x00\x00\x00" * 3]
    # well-formed, under vehicle 1's keys, speaking for vehicle 2: a forged truth would move the
    # plume's sprayer 2, a forged Ready mark it rejoined
    from sprayswarm import wire

    forged = [(keys.uav_truth(name, 1), wire.encode(wire.VehicleTruth(
        vehicle_id=2, tick=t, t_s=round(0.1 * t, 9), east_m=0.05, north_m=0.95, alt_m=1.0, vel_east_mps=0.0,
        vel_north_mps=0.0, spray_rate=5.0, tank_left=1.0, sprayed_total=0.0))) for t in range(25)]
    forged.append((keys.ready(name, 1), wire.encode(wire.Ready(vehicle_id=2, t_s=0.0, stage="rejoined"))))
    # and stages on the wrong one of the two Ready keys: the bridge's on the agent's, an agent's on the bridge's
    forged += [(keys.ready(name, 1), wire.encode(wire.Ready(vehicle_id=1, t_s=0.0, stage="lockstep"))),
               (keys.mock_ready(name, 1), wire.encode(wire.Ready(vehicle_id=1, t_s=0.0, stage="rejoined")))]
    stop = threading.Event()
    sent = {"zenoh": 0, "udp": 0}

    def flood():
        time.sleep(1.0)
        udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            with open_session(client_config(m.run.router_listen)) as scope:
                while not stop.is_set():
                    for k in junk_keys:
                        scope.session.put(k, rnd.choice(payloads))
                        sent["zenoh"] += 1
                    for k, payload in forged:
                        scope.session.put(k, payload)
                    for v in m.vehicles:
                        udp.sendto(rnd.choice(payloads), ("127.0.0.1", v.port))
                        sent["udp"] += 1
                    time.sleep(0.05)
        except Exception:  # noqa: BLE001 - before the router is up, try again
            if not stop.is_set():
                time.sleep(0.5)
                flood()
        finally:
            udp.close()

    t = threading.Thread(target=flood, daemon=True)
    t.start()
    try:
        res = run_mission(m, RunOptions(out=tmp_path))
    finally:
        stop.set()
        t.join(timeout=10)
    assert sent["zenoh"] > 100 and sent["udp"] > 20
    assert sum(res.extra["dropped_messages"].values()) > 0
    assert res.extra["dropped_messages"].get("IdMismatch", 0) > 0, res.extra["dropped_messages"]
    assert res.extra["dropped_messages"].get("ReadyWrongKey", 0) > 0, res.extra["dropped_messages"]
    _assert_agree(simulate(m), res)
    logs = " ".join(p.read_text() for p in (tmp_path / "logs").glob("*.log") if p.name != "sim_bridge.log")
    assert "dropped" in logs.lower() or "bad" in logs.lower()
    _no_children_left(tmp_path)


def test_agent_without_autopilot_exits_with_one_line(tmp_path):
    from ground_station.router import Router

    m = with_free_ports(load_mission(REPO / "config/paper/consensus.toml"))
    cfg = tmp_path / "m.toml"
    from sprayswarm.config import mission_to_toml

    cfg.write_text(mission_to_toml(m).replace("autopilot_timeout_s = 15.0", "autopilot_timeout_s = 2.0"))
    with Router(m.run.router_listen):
        r = subprocess.run([sys.executable, "-m", "onboard", "--config", str(cfg), "--vehicle", "2"],
                           capture_output=True, text=True, cwd=REPO, timeout=60)
    assert r.returncode == 3
    err = [line for line in r.stderr.splitlines() if line.startswith("error:")]
    assert len(err) == 1 and "no heartbeat from sysid 2" in err[0] and "Traceback" not in r.stderr


def test_speedup_runs_the_mocks_and_the_mission_clock_n_times_faster(tmp_path):
    """run.speedup = 4 (as for SITL at --speedup 4): the mission's 4 s take about 1 s of wall
    time, and the mock autopilot's own seconds (its time_boot_ms stamps, against the wall
    clock of its tlog) run 4 times faster than the wall clock."""
    m = with_free_ports(load_mission(REPO / "config/paper/consensus.toml",
                                     ["run.clock=realtime", "run.duration_s=4.0", "run.speedup=4",
                                      "run.link_timeout_s=12"]))  # 3 s of wall time: a loaded machine stalls
    res = run_mission(m, RunOptions(out=tmp_path))
    assert len(res.ticks) == 40 and res.summary()["t_final"] == pytest.approx(4.0)
    log = mavutil.mavlink_connection(str(tmp_path / "tlogs" / "mock" / "vehicle1.tlog"))
    stamps = []
    while (msg := log.recv_match(type="GLOBAL_POSITION_INT")) is not None:
        stamps.append((msg._timestamp, msg.time_boot_ms / 1000.0))
    wall, boot = np.array(stamps).T
    slope = np.polyfit(wall - wall[0], boot - boot[0], 1)[0]
    assert slope == pytest.approx(4.0, rel=0.05), slope
