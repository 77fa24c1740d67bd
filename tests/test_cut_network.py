"""A cut network, for real: the ground station's link to one agent host goes down mid-mission.

Three Linux network namespaces (tests/netns.py, shared with the multi-host test): the ground
station, agent host A (vehicles 1 and 3 with their mock autopilots, clients of the ground
station's router across link A) and agent host B (vehicles 2 and 4 behind a router of their
own, across link B). Real time, ```run.link_timeout_s`` = 1.8 s. At mission t = 3 s link A
goes down (one veth end down takes the pair's carrier down), for 2 s or for 5 s (> 2 × 1.8 s), then comes back.

- Short cut: the agents behind it stop the spray and hold (ArduPilot BRAKE, PX4 AUTO.LOITER)
  once 1.8 s pass without the ground station's clock, and resume the mission in the control
  mode when the link returns.
- Long cut: they hold, then return to launch at 3.6 s of silence, and end their mission.

In both, vehicles 2 and 4 fly on to the end without a failsafe, the ground station writes the
whole run, and the swarm spray budget holds. Evidence comes from the mocks' own tlogs (what
the autopilots reported: mode and pump output over wall time), the agents' logs and the
ground station's files.
"""

import json
import time
from pathlib import Path

import pytest
from pymavlink import mavutil

from benchmarks.multihost import fly
from ground_station.outputs import load_run
from onboard.autopilot.flavours import get_flavour
from sprayswarm.config import load_mission

REPO = Path(__file__).resolve().parent.parent
LINK_TIMEOUT_S = 1.8
CUT_AT_S = 3.0
BEHIND, ACROSS = [1, 3], [2, 4]
FLAVOURS = {1: "ardupilot", 3: "px4"}
# HEARTBEAT custom_mode of each mode the test looks for
MODES = {
    "ardupilot": {"control": 4, "hold": 17, "rtl": 6},  # GUIDED, BRAKE, RTL
    "px4": {"control": 6 << 16, "hold": (4 << 16) | (3 << 24), "rtl": (4 << 16) | (5 << 24)},
}


def _mission():
    m = load_mission(REPO / "config/paper/consensus.toml",
                     ["run.duration_s=12.0", f"run.link_timeout_s={LINK_TIMEOUT_S}", "spray.budget=swarm",
                      "spray.k_s=12.0", "spray.swarm_count=ledger",
                      # 2 x 2 tiles of readings (as a mesh gateway forwards them), not a key per
                      # sensor: a loaded machine keeps up with four samples a tick in real time
                      "sensors.transport=tiles", "sensors.tiles_x=2", "sensors.tiles_y=2"])
    vehicles = [v.model_copy(update={"flavour": FLAVOURS.get(v.id, v.flavour)}) for v in m.vehicles]
    return m.model_copy(update={"vehicles": vehicles})


def _heartbeats(tlog: Path, sysid: int) -> list[tuple[float, int]]:
    """(wall time, custom_mode) of every HEARTBEAT that vehicle ``sysid``'s mock sent."""
    mlog = mavutil.mavlink_connection(str(tlog))
    out = []
    while (msg := mlog.recv_match(type="HEARTBEAT")) is not None:
        if msg.get_srcSystem() == sysid:
            out.append((msg._timestamp, msg.custom_mode))
    return out


def _accepted(tlog: Path, sysid: int) -> list[tuple[float, int, tuple[float, ...]]]:
    """(wall time, command, params 1-7) of every COMMAND_LONG in an agent's tlog that vehicle
    ``sysid`` answered with COMMAND_ACK ACCEPTED (the tlog holds both directions)."""
    mlog = mavutil.mavlink_connection(str(tlog))
    sent, out = {}, []
    while (msg := mlog.recv_match(type=["COMMAND_LONG", "COMMAND_ACK"])) is not None:
        if msg.get_type() == "COMMAND_LONG" and msg.get_srcSystem() != sysid:
            sent[msg.command] = (msg._timestamp, tuple(getattr(msg, f"param{i}") for i in range(1, 8)))
        elif msg.get_type() == "COMMAND_ACK" and msg.get_srcSystem() == sysid and msg.result == 0:
            if msg.command in sent:
                t, params = sent.pop(msg.command)
                out.append((t, msg.command, params))
    return out


def _same(a: tuple[float, ...], b: tuple[float, ...]) -> bool:
    return all((x != x and y != y) or abs(x - y) < 1e-3 for x, y in zip(a, b))  # NaN = NaN here


def _cut(cut_s: float, when: dict):
    def during(net, links, run_dir: Path):
        ts = run_dir / "timeseries.csv"  # appended every second of mission
        deadline = time.time() + 240
        while time.time() < deadline:
            rows = ts.read_text().splitlines()[1:] if ts.exists() else []
            if rows and float(rows[-1].split(",")[0]) >= CUT_AT_S:
                break
            time.sleep(0.05)
        net.link_down(links["a"].name)
        when["down"] = time.time()  # cut by now (a loaded machine may take a while to run ip)
        time.sleep(cut_s)
        when["up"] = time.time()  # nothing can pass before this
        net.link_up(links["a"].name)
    return during


def _stamp(wall_s: float) -> str:
    """A log line's time stamp prefix for wall time ``wall_s`` (log lines sort by it)."""
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(wall_s)) + f",{int(wall_s % 1 * 1000):03d}"


@pytest.mark.parametrize("cut_s", [2.0, 5.0], ids=["short-cut-resumes", "long-cut-returns"])
def test_a_cut_link_holds_the_agents_behind_it_and_the_swarm_flies_on(netns, tmp_path, cut_s):
    m = _mission()
    when: dict = {}
    flight = fly(netns, m, tmp_path, timeout_s=300, clock="realtime", split=(BEHIND, ACROSS),
                 during=_cut(cut_s, when), tlogs=True)
    logs = flight.logs
    assert flight.rc == 0, logs["gs"][-2000:]
    assert "down" in when and "up" in when, "the link was never cut"
    # the ground station wrote the whole run
    run = load_run(flight.out)
    n_ticks = round(m.run.duration_s / m.control.period_s)
    assert len(run.t) == n_ticks
    summary = json.loads((flight.out / "summary.json").read_text())
    assert not summary.get("partial")
    # every agent's end is in its own log; those that ended the mission with the link up reached
    # the ground station too (an agent that ended it cut off had nothing to send them over)
    ends = {e["vehicle_id"]: e["text"] for e in summary["events"] if e["kind"] == "mission_end"}
    short = cut_s < 2 * LINK_TIMEOUT_S
    assert sorted(ends) == ([1, 2, 3, 4] if short else [2, 4]) or not short and sorted(ends) == [1, 2, 3, 4], ends
    assert all(": end;" in ends[v] for v in ACROSS), ends
    for v in BEHIND:
        why = ": end;" if short else ": link_lost;"
        assert f"event mission_end: vehicle {v}{why}" in logs["a-agents"], logs["a-agents"][-2000:]
        assert v not in ends or why in ends[v], ends
    # the swarm budget held (the mocks' own spray totals, which reach the ground station with each truth)
    assert run.spray_cum[-1].sum() <= m.spray.k_s * (1 + 1e-9), run.spray_cum[-1]

    a_log, b_log = logs["a-agents"], logs["b-agents"]
    assert "Traceback" not in a_log + b_log, (a_log + b_log)[-3000:]
    pump_max = m.vehicle_model.pump_max_rate
    for vid in BEHIND:
        fl = get_flavour(FLAVOURS[vid])
        cmds = _accepted(tmp_path / "agent-tlogs" / f"uav{vid}.tlog", vid)
        set_mode = lambda mode: [t for t, c, p in cmds if c == 176 and _same(p, fl.set_mode_params(mode))]  # noqa: E731
        spray_cmd, off = fl.spray_command(0.0, m.spray, pump_max)
        sprays = [(t, p) for t, c, p in cmds if c == spray_cmd]
        lines = [ln for ln in a_log.splitlines() if f"agent{vid} " in ln]
        # nothing before the link failed; link_timeout_s after it did: spray off, then hold
        assert not [ln for ln in lines if "failsafe" in ln and ln < _stamp(when["down"])], lines
        holds = set_mode(fl.hold_mode)
        # (the ground station's clock may lag on a loaded machine, so the silence can begin
        # before the cut; nothing can end it before the link is back)
        assert holds and when["down"] < holds[0] < when["up"] + 1.0, (vid, holds, when)
        assert any(_same(p, off) for t, p in sprays if when["down"] < t <= holds[0]), (vid, "no spray stop")
        back = set_mode(fl.control_mode)
        back = [t for t in back if t > holds[0]]
        # while it held, every spray command it sent was "off"
        until = back[0] if back else float("inf")
        assert all(_same(p, off) for t, p in sprays if holds[0] <= t < until), (vid, "sprayed while holding")
        hb = _heartbeats(tmp_path / "mock-tlogs" / f"vehicle{vid}.tlog", vid)
        if cut_s < 2 * LINK_TIMEOUT_S:
            # short: the control mode again once the link is back, the mission flown on
            assert back and when["up"] < back[0] < when["up"] + 3.0, (vid, back, when)
            assert not set_mode(fl.rtl_mode), (vid, "returned to launch after a short cut")
            after = {mode for t, mode in hb if when["up"] + 2.0 < t < when["up"] + 4.0}
            assert after == {MODES[fl.name]["control"]}, (vid, after)
            assert f"vehicle {vid}: link back after" in a_log
        else:
            # long: it returned to launch while cut off, and was not taken back (the operator's to clear)
            rtl = set_mode(fl.rtl_mode)
            assert rtl and holds[0] + LINK_TIMEOUT_S - 0.3 < rtl[0] < when["up"] + 1.0, (vid, rtl, when)
            assert not back, (vid, "taken back after returning to launch")
            assert MODES[fl.name]["rtl"] in {mode for t, mode in hb if t > rtl[0]}, (vid, hb[-5:])
            assert f"vehicle {vid}: link back after" not in a_log
    # the rest of the swarm flew on: no failsafe across link B, and both ended the mission normally
    assert "failsafe" not in b_log, b_log[-3000:]
    for vid in ACROSS:
        hb = _heartbeats(tmp_path / "mock-tlogs" / f"vehicle{vid}.tlog", vid)
        during_cut = {mode for t, mode in hb if when["down"] < t < when["up"] + 1.0}
        assert during_cut == {MODES["px4"]["control"]}, (vid, during_cut)
