"""An agent dies mid-mission (SIGKILL), and a companion computer reboots: real subprocesses,
real Zenoh liveliness, the mocks' companion-loss failsafes (sim_bridge/failsafe.py).

The mission must go on with the rest of the swarm, end with every output written, drop the
dead vehicle from every other agent's partition, and fly the lost vehicle by its autopilot's
failsafe with the pump stopped. A restarted agent rejoins when its vehicle is still flying,
healthy and in a mode it may take back, and stays out (saying why) otherwise.
"""

import os
import re
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from benchmarks.faults import agent_pid, kill_agent, plans_without
from onboard.agent_journal import last_record
from ground_station.mission_run import RunOptions, run_mission, with_free_ports
from ground_station.outputs import from_sim_result, load_run, write_run
from sprayswarm.config import load_mission
from tests.helpers import wait_until

REPO = Path(__file__).resolve().parent.parent
CONSENSUS = REPO / "config/paper/consensus.toml"
PER_VEHICLE = ["run.agent_hosts=per_vehicle"]  # one process per vehicle: a companion computer each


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
    """Lockstep: agent 2 is SIGKILLed at t = 3 s of 20. The run does not fail: every other agent
    drops vehicle 2 (liveliness) and plans without it, the ground station records the loss,
    vehicle 2's mock steps on the ground station's clock under its autopilot's failsafe (PX4:
    offboard lost → Land; ArduPilot: GCS failsafe → RTL) with the pump off, the plume keeps its
    true position, and summary, time series and figures are written."""
    # ArduPilot's GCS failsafe counts its own seconds (5 a wall second at the default speed-up)
    # from the agent's last heartbeat: 12.5 s, 2.5 s of wall time, rides out a loaded machine's
    # late heartbeat before the kill. The 17 s of mission after it
    # may take less wall time than that (a 4-UAV lockstep run goes at 7-8x real time on a quiet
    # machine), so the run is held 4 s after the kill, as a slow swarm would be: the failsafe
    # fires whatever the run's speed
    m = load_mission(CONSENSUS, [*PER_VEHICLE, "run.duration_s=20.0"])
    vehicles = list(m.vehicles)
    assert m.speedup == 5.0
    params = {"FS_GCS_TIMEOUT": 12.5} if flavour == "ardupilot" else {}
    vehicles[1] = vehicles[1].model_copy(update={"flavour": flavour, "autopilot_params": params})
    m = with_free_ports(m.model_copy(update={"vehicles": vehicles}))
    killed = {}

    def progress(rec):
        if rec.tick == 30 and not killed:
            killed["wall"], _ = kill_agent(m, 2)
        elif rec.tick == 31 and flavour == "ardupilot":
            time.sleep(4.0)  # (see above: the lockstep run waits, the wall-clock failsafe does not)

    res = run_mission(m, RunOptions(out=tmp_path, progress=progress, tick_timeout_s=20))
    assert len(res.ticks) == 200 and res.summary()["mass_balance_error"] < 1e-10
    write_run(from_sim_result(res), tmp_path)
    data = load_run(tmp_path)
    assert len(data.t) == 200 and (tmp_path / "trajectories.png").stat().st_size > 0
    lost = [e for e in res.extra["events"] if e["kind"] == "vehicle_lost"]
    assert [e["vehicle_id"] for e in lost] == [2] and 2.9 <= lost[0]["t_s"] <= 3.5, lost
    assert res.extra["lost_vehicles"] == [2]
    when = plans_without(tmp_path / "logs", 2, (1, 3, 4))
    assert all(t > killed["wall"] for t in when.values())
    print(f"\nkill -> every other agent plans without vehicle 2 ({flavour}, lockstep): "
          f"{max(when.values()) - killed['wall']:.3f} s")
    # the autopilot's failsafe, in its own tlog: PX4 lands, ArduPilot returns to launch
    hb = [h for h in _heartbeats(tmp_path / "tlogs" / "mock" / "vehicle2.tlog", 2) if h[0] > killed["wall"]]
    want = PX4_LAND if flavour == "px4" else ARDUPILOT_RTL
    assert any(mode == want for _, mode, _ in hb), hb[-3:]
    # the pump: ArduPilot's pump guard cuts it outside GUIDED, so vehicle 2's true spray rate is
    # zero by the end, and the plume saw it. PX4 holds its last DO_SET_ACTUATOR until the Land
    # failsafe has disarmed it (README): by the end the pump is off, or still at its last rate
    # while the vehicle descends (how far it got depends on the wall time the run took)
    rate2 = np.array([r.spray_rate[1] for r in res.ticks])
    assert rate2[25:30].max() > 0.0
    if flavour == "ardupilot":
        assert rate2[-5:].max() == 0.0, rate2[-5:]
    else:
        assert rate2[-5:].max() == 0.0 or np.all(rate2[-5:] == rate2[-5]), rate2[-5:]
    # the plume took vehicle 2's true position from its mock after the kill (RTL moves it home)
    pos2 = np.array([r.pos[1] for r in res.ticks])
    if flavour == "ardupilot":
        home = np.array([m.vehicles[1].start_east_m, m.vehicles[1].start_north_m])
        assert np.linalg.norm(pos2[-1] - home) < np.linalg.norm(pos2[35] - home)
    # the other agents did not stop: they finished the mission normally
    for v in (1, 3, 4):
        assert "mission_end" in " ".join(e["kind"] for e in res.extra["events"] if e["vehicle_id"] == v)
    _assert_bridge_warns_of_the_lost_agent_alone(tmp_path, 2, "its agent is gone; stepping on the ground-station clock")


def test_an_agent_whose_link_goes_silent_is_lost_after_the_missions_lease(tmp_path):
    """A companion computer that loses power says nothing more and closes nothing: its TCP link
    stays open (here its agent's process is SIGSTOPped at t = 2 s), and the router drops it, its
    liveliness token with it, only once its Zenoh lease runs out. With ``run.zenoh_lease_s = 2``
    the lockstep run waits about 2 s for it, where Zenoh's default would hold it 10 s; then every
    other agent drops it, the ground station records the loss, and the run flies on to its end."""
    m = with_free_ports(load_mission(CONSENSUS, [*PER_VEHICLE, "run.duration_s=6.0", "run.zenoh_lease_s=2"]))
    state: dict = {"gaps": []}

    def progress(rec):
        now = time.monotonic()
        if rec.tick == 20 and "pid" not in state:
            state["pid"] = agent_pid(m, 2)
            os.kill(state["pid"], signal.SIGSTOP)
        elif "pid" in state:
            state["gaps"].append(now - state["last"])
            if state["gaps"][-1] > 1.0 and "killed" not in state:  # (lost by then: a stopped process
                state["killed"] = True  # would keep the end waiting, deaf to the run's SIGTERM)
                os.kill(state["pid"], signal.SIGKILL)
        state["last"] = now

    try:
        res = run_mission(m, RunOptions(out=tmp_path, progress=progress, tick_timeout_s=30))
    finally:
        if "pid" in state and "killed" not in state:
            os.kill(state["pid"], signal.SIGKILL)
    stall = max(state["gaps"])
    assert 1.0 < stall < 6.0, state["gaps"]  # the 2 s lease, not Zenoh's 10 s
    assert len(res.ticks) == 60 and res.extra["lost_vehicles"] == [2]
    assert [e["vehicle_id"] for e in res.extra["events"] if e["kind"] == "vehicle_lost"] == [2]
    for v in (1, 3, 4):
        assert "mission_end" in " ".join(e["kind"] for e in res.extra["events"] if e["vehicle_id"] == v)
    print(f"\nagent 2 stopped (SIGSTOP) at t = 2 s: the run waited {stall:.2f} s for it (lease 2 s)")


def _assert_bridge_warns_of_the_lost_agent_alone(run_dir: Path, lost: int, why: str) -> None:
    """The bridge's log (at its default level, warnings) warns of the one agent lost
    mid-mission, saying what its mock does now; the other agents leaving once the mission has
    ended is not a warning (an informational line, shown with ``-v``)."""
    text = (run_dir / "logs" / "sim_bridge.log").read_text()
    assert f"WARNING sim_bridge.failsafe: mock {lost}: {why}" in text, text[-2000:]
    assert len(re.findall(r"WARNING sim_bridge\.failsafe: mock \d+: its agent is gone", text)) == 1, text[-2000:]


def test_agent_killed_realtime_measures_the_swarm_dropping_it(tmp_path):
    """Real time: agent 2 is SIGKILLed at t ≈ 2 s; report how long until every other agent plans
    without it (the target is ≤ 1 s: liveliness tells in milliseconds, the next tick plans)."""
    m = with_free_ports(load_mission(CONSENSUS, [*PER_VEHICLE, "run.clock=realtime", "run.duration_s=5.0"]))
    killed = {}

    def progress(rec):
        if rec.tick == 20 and not killed:
            killed["wall"], _ = kill_agent(m, 2)

    res = run_mission(m, RunOptions(out=tmp_path, progress=progress))
    assert len(res.ticks) == 50
    when = plans_without(tmp_path / "logs", 2, (1, 3, 4))
    latency = max(when.values()) - killed["wall"]
    assert latency > 0
    res.extra["loss_latency_s"] = latency
    print(f"\nkill -> every other agent plans without vehicle 2 (real time): {latency:.3f} s (target <= 1 s)")
    assert [e["vehicle_id"] for e in res.extra["events"] if e["kind"] == "vehicle_lost"] == [2]
    _assert_bridge_warns_of_the_lost_agent_alone(tmp_path, 2, "its agent is gone; its failsafes fly it")


def _restart(argv: list[str], log: Path) -> subprocess.Popen:
    """Start an agent again with its own command line, as systemd would."""
    env = dict(os.environ, PYTHONUNBUFFERED="1", MAVLINK20="1")
    return subprocess.Popen(argv, cwd=REPO, stdout=log.open("wb"), stderr=subprocess.STDOUT, env=env,
                            stdin=subprocess.DEVNULL, start_new_session=True)


def _stop(p: subprocess.Popen | None, timeout_s: float = 30.0) -> int | None:
    if p is None:
        return None
    try:
        return p.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        p.wait(timeout=10)
        return None


def _restart_once_disarmed(state: dict, tlog_of, sysid: int, log: Path):
    """``later(argv)``, for a thread: wait until vehicle ``sysid``'s mock (its tlog,
    ``tlog_of()``) says it is disarmed after the kill at ``state["wall"]`` (COM_OF_LOSS_T of
    mission time, then the landing from 10 m), then start the process again into ``state["proc"]``."""
    def later(argv):
        deadline = time.time() + 120
        while time.time() < deadline:
            if any(not armed for t, _, armed in _heartbeats(tlog_of(), sysid) if t > state["wall"]):
                break
            time.sleep(0.5)
        state["proc"] = _restart(argv, log)
    return later


def _until_restarted_agent_decides(state: dict, log: Path, text: str, timeout_s: float = 60.0) -> None:
    """Hold the lockstep run (from its progress hook) until the restarted agent in
    ``state["proc"]`` has logged ``text`` or exited, once: lockstep runs as fast as the machine
    lets it, and on a loaded one the mission could be over before the restarted process has
    started."""
    if not state.get("decided"):
        wait_until(lambda: state["proc"].poll() is not None or text in log.read_text(), timeout_s)
        state["decided"] = True


def _run_restarting(m, tmp_path, progress, state, log_name: str = "agent2-restarted.log") -> tuple:
    """Run ``m``; the ``progress`` hook kills an agent (or agent host) and starts it again into
    ``state["proc"]``, logging to ``tmp_path / log_name``. Returns the result, the restarted
    process's exit code and its log."""
    try:
        res = run_mission(m, RunOptions(out=tmp_path, progress=progress))
        rc = _stop(state.get("proc"))
    finally:
        _stop(state.get("proc"), 1.0)
    return res, rc, (tmp_path / log_name).read_text()


def test_restarted_agent_rejoins_within_the_failsafe_window(tmp_path):
    """A rebooted companion computer, in lockstep (a wall-clock stall on this shared machine
    must not fire the link failsafes): agent 2 (ArduPilot, GCS failsafe after 300 s of its
    seconds, which run 5× the wall clock at the default speed-up: 60 s of wall time)
    is SIGKILLed at t = 1.5 s and started again at once
    with its own command line; meanwhile its mock steps on the ground station's clock. It fetches the config,
    reconnects, sees its vehicle still flying in GUIDED, rebuilds its spray total (journal) and
    ledger (neighbours), and flies in the swarm again to the end. Its tank and the swarm budget
    hold, it never counts less than it sprayed, and its tlog holds both lives."""
    m = load_mission(CONSENSUS, [*PER_VEHICLE, "run.duration_s=15.0", "spray.budget=swarm", "spray.k_s=30.0",
                                 "spray.swarm_count=ledger"])
    vehicles = list(m.vehicles)
    vehicles[1] = vehicles[1].model_copy(update={"flavour": "ardupilot", "tank_capacity": 20.0,
                                                 "autopilot_params": {"FS_GCS_TIMEOUT": 300.0}})
    m = with_free_ports(m.model_copy(update={"vehicles": vehicles}))
    state = {}

    def progress(rec):
        if rec.tick == 15 and not state:
            state["wall"], argv = kill_agent(m, 2)
            state["proc"] = _restart(argv, tmp_path / "agent2-restarted.log")
        elif "proc" in state:  # (its vehicle holds in GUIDED meanwhile: it answers without ticks)
            _until_restarted_agent_decides(state, tmp_path / "agent2-restarted.log", "rejoins the swarm")

    res, rc, log2 = _run_restarting(m, tmp_path, progress, state)
    assert rc == 0, log2[-2000:]
    assert "rejoins the swarm" in log2 and "Traceback" not in log2
    assert len(res.ticks) == 150
    kinds = [(e["kind"], e["vehicle_id"]) for e in res.extra["events"]]
    assert ("vehicle_lost", 2) in kinds and ("rejoined", 2) in kinds and ("vehicle_rejoined", 2) in kinds
    assert res.extra["lost_vehicles"] == []
    assert all("vehicle 2 is back in the swarm" in (tmp_path / "logs" / f"agent{v}.log").read_text() for v in (1, 3, 4))
    # it flies with the swarm again: after rejoining, vehicle 2 follows new setpoints
    back_t = next(e["t_s"] for e in res.extra["events"] if e["kind"] == "vehicle_rejoined")
    pos2 = np.array([r.pos[1] for r in res.ticks if r.t_s > back_t + 0.5])
    assert np.linalg.norm(pos2[-1] - pos2[0]) > 0.01, "vehicle 2 did not move after rejoining"
    # no GCS failsafe on vehicle 2 while its agent was away: its mock stayed in GUIDED
    hb = _heartbeats(tmp_path / "tlogs" / "mock" / "vehicle2.tlog", 2)
    assert not [mode for t, mode, _ in hb if state["wall"] < t < state["wall"] + 5 and mode == ARDUPILOT_RTL]
    restarted = re.search(r"restarted: ([0-9.]+) units sprayed before", log2)
    assert restarted and float(restarted.group(1)) > 0, log2[-1500:]
    # budgets: the tank and the swarm's k_s hold; the restarted agent never counts less than it sprayed
    sprayed = np.asarray(res.spray_total)
    assert sprayed[1] <= 20.0 + 1e-9 and sprayed.sum() <= 30.0 * (1 + 1e-9), sprayed
    journal = last_record(str(tmp_path / "tlogs" / "uav2.journal"))
    # the journal is written as each tick's command goes out; the delivery of the last tick
    # before the end may follow the last write, by at most one tick at the largest rate it sprayed
    last_tick = max(r.spray_rate[1] for r in res.ticks) * m.control.period_s
    assert journal["sprayed"] >= sprayed[1] - last_tick - 1e-6, (journal, sprayed[1])
    # one tlog, both lives: each life set its message rates once, and every frame parses
    mlog = mavutil.mavlink_connection(str(tmp_path / "tlogs" / "uav2.tlog"))
    intervals, stamps, bad = 0, [], 0
    while (msg := mlog.recv_msg()) is not None:
        stamps.append(msg._timestamp)
        bad += msg.get_type() == "BAD_DATA"
        intervals += msg.get_type() == "COMMAND_LONG" and msg.command == 511
    assert bad == 0 and intervals >= 2 * 7, intervals
    gap = np.diff(stamps)
    assert gap.min() >= -0.01 and stamps[0] < state["wall"] < stamps[-1]


def test_a_restarted_agent_host_rejoins_with_every_agent_it_held(tmp_path):
    """Software runs host several agents in one process: the host of vehicles 1 and 2 is
    SIGKILLed at t = 1.5 s (lockstep, two hosts of two) and started again at once with its own
    command line. Both vehicles are lost, both agents decide on their own and rejoin (ArduPilot
    mocks whose GCS failsafe waits 60 s of wall time hold them in GUIDED), the other host's
    agents each take both back, and the run ends with nothing lost and the budgets held. Every
    line of the hosts' logs names the agent it speaks for, whichever shared thread logged it."""
    m = load_mission(CONSENSUS, ["run.agent_hosts=2", "run.duration_s=15.0", "spray.budget=swarm", "spray.k_s=30.0",
                                 "spray.swarm_count=ledger"])
    vehicles = list(m.vehicles)
    for i in (0, 1):
        vehicles[i] = vehicles[i].model_copy(update={"flavour": "ardupilot", "tank_capacity": 20.0,
                                                     "autopilot_params": {"FS_GCS_TIMEOUT": 300.0}})
    m = with_free_ports(m.model_copy(update={"vehicles": vehicles}))
    log_path = tmp_path / "host-restarted.log"
    state = {}

    def progress(rec):
        if rec.tick == 15 and not state:
            state["wall"], state["argv"] = kill_agent(m, 1)
            state["proc"] = _restart(state["argv"], log_path)
        elif "proc" in state:
            wait_until(lambda: state["proc"].poll() is not None or log_path.read_text().count("rejoins the swarm") >= 2,
                       60.0)

    res, rc, out = _run_restarting(m, tmp_path, progress, state, log_path.name)
    assert "--vehicles" in state["argv"] and state["argv"][state["argv"].index("--vehicles") + 1] == "1-2"
    assert rc == 0 and "Traceback" not in out, out[-2000:]
    for v in (1, 2):
        assert re.search(rf"host\[1-2\] agent{v} WARNING onboard\.agent: vehicle {v}: restarted mid-mission; "
                         "rejoins the swarm", out), out[-2000:]
    assert len(res.ticks) == 150
    kinds = [(e["kind"], e["vehicle_id"]) for e in res.extra["events"]]
    for v in (1, 2):
        assert ("vehicle_lost", v) in kinds and ("rejoined", v) in kinds and ("vehicle_rejoined", v) in kinds
        # the run waited for the restarted agents to land before it stopped the mocks: each
        # saw its LAND and said its mission's end
        assert ("mission_end", v) in kinds
    restarted_log = log_path.read_text()
    assert "expected LAND" not in restarted_log
    # nor did they wait out the timeout at their first tick for a neighbour's state put before
    # their subscription reached the router (it stalled the swarm 20 s)
    assert "no state from" not in restarted_log, restarted_log[-2000:]
    assert res.extra["lost_vehicles"] == []
    # the other host's two agents each took both back, and say so under their own names
    other = (tmp_path / "logs" / "host2.log").read_text()
    for mine in (3, 4):
        for back in (1, 2):
            assert f"agent{mine} WARNING onboard.agent: vehicle {back} is back in the swarm" in other, other[-2000:]
    # each restarted agent counted its own spray from its own journal, under its own name
    for v in (1, 2):
        assert re.search(rf"agent{v} WARNING onboard\.agent: restarted: ([0-9.]+) units sprayed before", out)
    back_t = max(e["t_s"] for e in res.extra["events"] if e["kind"] == "vehicle_rejoined")
    late = np.array([r.pos for r in res.ticks if r.t_s > back_t + 0.5])
    assert all(np.linalg.norm(late[-1, i] - late[0, i]) > 0.01 for i in (0, 1)), "a rejoined vehicle did not move"
    sprayed = np.asarray(res.spray_total)
    assert (sprayed[:2] <= 20.0 + 1e-9).all() and sprayed.sum() <= 30.0 * (1 + 1e-9), sprayed


def test_a_restarted_hosts_agents_decide_each_for_itself(tmp_path):
    """The host of vehicles 1 (PX4: offboard lost → Land) and 2 (ArduPilot, holding in GUIDED)
    is SIGKILLed and started again once vehicle 1 has landed and disarmed: in the one process,
    agent 1 says why it stays out and ends, agent 2 rejoins and flies to the end, and the host
    exits 0. Only vehicle 1 is lost at the end (lockstep)."""
    m = load_mission(CONSENSUS, ["run.agent_hosts=2", "run.duration_s=30.0"])
    vehicles = list(m.vehicles)
    vehicles[1] = vehicles[1].model_copy(update={"flavour": "ardupilot", "autopilot_params": {"FS_GCS_TIMEOUT": 300.0}})
    m = with_free_ports(m.model_copy(update={"vehicles": vehicles}))
    log_path = tmp_path / "host-restarted.log"
    tlog = tmp_path / "tlogs" / "mock" / "vehicle1.tlog"
    state = {}

    later = _restart_once_disarmed(state, lambda: tlog, 1, log_path)

    def decided() -> bool:
        text = log_path.read_text()
        return state["proc"].poll() is not None or ("stays out" in text and "rejoins the swarm" in text)

    def progress(rec):
        if rec.tick == 20 and not state:
            import threading

            state["wall"], argv = kill_agent(m, 1)
            threading.Thread(target=later, args=(argv,), daemon=True).start()
        elif "proc" in state and not state.get("decided"):
            state["decided"] = wait_until(decided, 60.0)

    res, rc, out = _run_restarting(m, tmp_path, progress, state, log_path.name)
    assert rc == 0 and "Traceback" not in out, out[-2000:]
    assert re.search(r"agent1 WARNING onboard\.agent: vehicle 1: restarted mid-mission; stays out of the swarm: "
                     r"its vehicle is disarmed", out), out[-2000:]
    assert re.search(r"agent2 WARNING onboard\.agent: vehicle 2: restarted mid-mission; rejoins the swarm", out)
    assert len(res.ticks) == 300 and res.extra["lost_vehicles"] == [1]
    kinds = [(e["kind"], e["vehicle_id"]) for e in res.extra["events"]]
    assert ("stays_out", 1) in kinds and ("vehicle_rejoined", 2) in kinds
    # the restarted host is not one of `run`'s children, so `run` does not wait for its last event:
    # its own log says that agent 2 flew to the mission's end
    assert "agent2 INFO onboard.agent: event mission_end: vehicle 2: end" in out, out[-2000:]
    assert ("vehicle_rejoined", 1) not in kinds


def test_restarted_agent_after_its_failsafe_landed_stays_out(tmp_path):
    """Agent 2 (PX4, offboard lost → Land) is started again only once its vehicle has landed and
    disarmed (seen in its mock's tlog): it says in one line why it stays out, publishes that, and
    exits 0; the mission goes on without it to the end (lockstep)."""
    m = with_free_ports(load_mission(CONSENSUS, [*PER_VEHICLE, "run.duration_s=30.0"]))
    tlog = None
    state = {}

    later = _restart_once_disarmed(state, lambda: tlog, 2, tmp_path / "agent2-restarted.log")

    def progress(rec):
        if rec.tick == 20 and not state:
            import threading

            state["wall"], argv = kill_agent(m, 2)
            threading.Thread(target=later, args=(argv,), daemon=True).start()
        elif "proc" in state:  # (the vehicle is already down: its decision needs no tick)
            _until_restarted_agent_decides(state, tmp_path / "agent2-restarted.log", "stays out of the swarm")

    tlog = tmp_path / "tlogs" / "mock" / "vehicle2.tlog"
    res, rc, out = _run_restarting(m, tmp_path, progress, state)
    assert rc == 0, out[-2000:]
    line = [ln for ln in out.splitlines() if "stays out of the swarm" in ln]
    assert line and "disarmed" in line[0], out[-2000:]
    assert len(res.ticks) == 300 and res.extra["lost_vehicles"] == [2]
    assert ("stays_out", 2) in [(e["kind"], e["vehicle_id"]) for e in res.extra["events"]]
    assert "stays_out" in [e["event"] for e in res.extra["vehicle_events"]]
