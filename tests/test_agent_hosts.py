"""Agent hosts: the layout ``run`` chooses, vehicle-id lists, and the shared Zenoh session
(real sessions on loopback): a sample several hosted agents subscribe to is decoded once,
hosted agents hear each other through Zenoh, and an agent that leaves takes only its own
declarations with it."""

from __future__ import annotations

import logging
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from ground_station.router import Router
from onboard.bus import SharedSession
from onboard.host import host_groups
from onboard.logtag import SpeakerFilter
from onboard.steps import HostLoop, Sleep
from sprayswarm import keys, wire
from sprayswarm.config import load_mission
from sprayswarm.vehicle_ids import format_ids, parse_ids
from sprayswarm.zenoh_conf import client_config, free_tcp_port, open_session
from tests.helpers import wait_until

REPO = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.timeout(60)


@given(st.sets(st.integers(1, 300), min_size=1, max_size=40))
def test_vehicle_id_lists_round_trip(ids):
    assert parse_ids(format_ids(ids)) == sorted(ids)


@pytest.mark.parametrize("bad", ["", "1-", "a", "3-1", "1,,2", "-2"])
def test_bad_vehicle_id_lists_name_the_bad_part(bad):
    with pytest.raises(ValueError, match="expected a list like 1-16"):
        parse_ids(bad)


def test_an_id_range_past_the_largest_vehicle_id_is_refused_at_once():
    """`--vehicles 1-99999999999` was expanded (seconds, gigabytes) before anything checked it."""
    from sprayswarm.vehicle_ids import MAX_VEHICLE_ID

    assert parse_ids(f"1-{MAX_VEHICLE_ID}")[-1] == MAX_VEHICLE_ID
    for bad in ("1-99999999999", f"{MAX_VEHICLE_ID + 1}", f"3,5-{MAX_VEHICLE_ID + 1}"):
        with pytest.raises(ValueError, match=f"expected ids up to {MAX_VEHICLE_ID}"):
            parse_ids(bad)


@pytest.mark.parametrize("text,twice", [("1,1", 1), ("1-4,3", 3), ("5,2-6", 5), ("1-3,7,2-3", 2)])
def test_an_id_listed_twice_is_refused_not_read_once(text, twice):
    """`--vehicles 1,1` was read as `1`: a typo for `1,2` flew one vehicle without a word."""
    with pytest.raises(ValueError, match=f"vehicle {twice} is listed twice in '{text}'"):
        parse_ids(text)


def _sixteen(hosts, real=()):
    m = load_mission(REPO / "config/examples/sixteen_uavs.toml", [f"run.agent_hosts={hosts}"])
    vehicles = [v.model_copy(update={"connection": "udpin:0.0.0.0:14550"}) if v.id in real else v
                for v in m.vehicles]
    return m.model_copy(update={"vehicles": vehicles})


def test_host_groups_cut_mock_vehicles_into_contiguous_near_equal_hosts():
    assert host_groups(_sixteen("auto"), cores=2) == [tuple(range(1, 9)), tuple(range(9, 17))]
    assert host_groups(_sixteen("auto"), cores=8) == [tuple(range(1, 9)), tuple(range(9, 17))]  # 8 agents a host at least
    paper = load_mission(REPO / "config/paper/cvt.toml")
    assert host_groups(paper, cores=2) == [(1, 2, 3, 4)]  # a small swarm: one host
    assert host_groups(_sixteen(3)) == [tuple(range(1, 7)), tuple(range(7, 12)), tuple(range(12, 17))]
    assert host_groups(_sixteen("per_vehicle")) == [(v,) for v in range(1, 17)]
    assert host_groups(_sixteen(40)) == [(v,) for v in range(1, 17)]  # never more hosts than agents


def test_a_real_vehicle_always_gets_a_process_of_its_own_and_external_ones_none():
    groups = host_groups(_sixteen(2, real={5}), exclude={15, 16})
    assert (5,) in groups
    flat = [v for g in groups for v in g]
    assert sorted(flat) == [v for v in range(1, 15)] and len(flat) == len(set(flat))
    assert [len(g) for g in groups if g != (5,)] == [7, 6]


def test_agent_hosts_config_field_rejects_nonsense_in_one_line():
    from sprayswarm.config import ConfigError

    for bad in ("0", "-1", "many", "true"):
        with pytest.raises(ConfigError, match=r"run\.agent_hosts: .*expected \"auto\", \"per_vehicle\" or a number"):
            load_mission(REPO / "config/paper/cvt.toml", [f"run.agent_hosts={bad}"])


@pytest.fixture
def router_ep():
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    with Router([ep]):
        yield ep


def _tick(k):
    return wire.ClockTick(tick=k, t_s=0.1 * k, period_s=0.1, mode="lockstep", phase="sense")


def test_shared_session_decodes_a_sample_once_for_every_hosted_agent(router_ep):
    got: dict[str, list] = {"a": [], "b": []}
    with open_session(client_config([router_ep])) as host, open_session(client_config([router_ep])) as gs:
        shared = SharedSession(host, shared=True)
        a, b = shared.view(), shared.view()
        a.subscriber(keys.clock("m"), wire.ClockTick, got["a"].append)
        b.subscriber(keys.clock("m"), wire.ClockTick, got["b"].append)
        assert shared.subscriptions() == 1  # one Zenoh subscriber for both agents
        pub = gs.publisher(keys.clock("m"))
        assert wait_until(lambda: got["a"] and got["b"], every=lambda: pub.put(wire.encode(_tick(1))))
        assert got["a"][0] is got["b"][0]  # the same decoded message: one decode
        pub.put(b"garbage")
        assert wait_until(lambda: shared.drops.total >= 1)
        b.close()
        n = len(got["b"])
        pub.put(wire.encode(_tick(2)))
        assert wait_until(lambda: got["a"][-1].tick == 2)
        assert len(got["b"]) == n and shared.subscriptions() == 1  # b left; a's subscriber stays
        a.close()
        assert shared.subscriptions() == 0


def test_bus_asks_the_clock_not_started_running_ended_or_nobody(router_ep):
    """What a restarted agent asks before it flies: the ground station's clock queryable
    answers with an error before the start (False), then with the newest tick; a malformed
    reply is dropped and counted (None), and nobody answering is None after the timeout."""
    newest = [None]

    def serve(query):
        if newest[0] is None:
            query.reply_err(b"not started")
        else:
            query.reply(keys.clock("m"), newest[0])

    with open_session(client_config([router_ep])) as host, open_session(client_config([router_ep])) as gs:
        bus = SharedSession(host, shared=False).view()
        assert bus.ask(keys.clock("m"), wire.ClockTick, 1.0) is None  # no queryable yet
        gs.queryable(keys.clock("m"), serve)
        assert wait_until(lambda: bus.ask(keys.clock("m"), wire.ClockTick, 1.0) is False)
        newest[0] = wire.encode(_tick(7))
        got = bus.ask(keys.clock("m"), wire.ClockTick, 2.0)
        assert got.tick == 7 and got.phase == "sense"
        newest[0] = wire.encode(wire.ClockTick(tick=9, t_s=0.9, period_s=0.1, mode="lockstep", phase="end"))
        assert bus.ask(keys.clock("m"), wire.ClockTick, 2.0).phase == "end"
        newest[0] = b"garbage"
        assert bus.ask(keys.clock("m"), wire.ClockTick, 2.0) is None and bus.drops.total == 1


def test_hosted_agents_hear_each_other_through_the_session_and_a_leaver_takes_its_token(router_ep):
    """One agent's state, published on the host's session, reaches its hosted neighbour
    (local delivery) and a remote one (through the router), and each liveliness token goes
    with its own agent."""
    heard_local, heard_remote, alive = [], [], set()
    with open_session(client_config([router_ep])) as host, open_session(client_config([router_ep])) as other:
        shared = SharedSession(host, shared=True)
        a, b = shared.view(), shared.view()
        b.subscriber(keys.uav_all("m", "state"), wire.UavState, heard_local.append)
        other.subscriber(keys.uav_all("m", "state"), lambda s: heard_remote.append(s))

        def on_alive(sample):
            vid = int(str(sample.key_expr).split("/")[3])
            (alive.add if sample.kind == __import__("zenoh").SampleKind.PUT else alive.discard)(vid)
        other.liveliness_subscriber(keys.uav_all("m", "alive"), on_alive)
        a.liveliness_token(keys.uav_alive("m", 1))
        b.liveliness_token(keys.uav_alive("m", 2))
        assert wait_until(lambda: alive == {1, 2})
        pub = a.publisher(keys.uav_state("m", 1), lossless=True)
        st = wire.UavState(vehicle_id=1, tick=0, t_s=0.0, east_m=0.5, north_m=0.5, alt_m=10.0,
                           vel_east_mps=0.0, vel_north_mps=0.0)
        assert wait_until(lambda: heard_local and heard_remote, every=lambda: pub.put(wire.encode(st)))
        assert heard_local[0] == st
        a.close()
        assert wait_until(lambda: alive == {2})


def test_bus_drops_a_state_on_another_vehicles_key_once_and_sees_liveliness_on_its_control_session(router_ep):
    """A state naming vehicle 1 on vehicle 3's key is dropped once for every hosted agent
    (IdMismatch); the genuine one reaches both. Liveliness comes on the control session: a
    token that goes is a DELETE for each agent that watches."""
    import zenoh

    heard = {"a": [], "b": []}
    gone = {"a": [], "b": []}
    with open_session(client_config([router_ep])) as host, open_session(client_config([router_ep])) as ctl, \
            open_session(client_config([router_ep])) as other:
        shared = SharedSession(host, shared=True, ctl=ctl)
        a, b = shared.view(), shared.view()
        for name, bus in (("a", a), ("b", b)):
            bus.subscriber(keys.uav_all("m", "state"), wire.UavState, heard[name].append)
            bus.liveliness_subscriber(keys.uav_all("m", "alive"),
                                      lambda s, n=name: s.kind == zenoh.SampleKind.DELETE and gone[n].append(
                                          str(s.key_expr)))
        st = wire.UavState(vehicle_id=1, tick=0, t_s=0.0, east_m=0.5, north_m=0.5, alt_m=10.0,
                           vel_east_mps=0.0, vel_north_mps=0.0)
        # the genuine state first, sent until it arrives: the subscriptions are routed from
        # `other` then (a sample put before that is lost by the router, not dropped by the bus)
        honest = other.publisher(keys.uav_state("m", 1), lossless=True)
        assert wait_until(lambda: heard["a"] and heard["b"], every=lambda: honest.put(wire.encode(st)))
        time.sleep(0.2)  # the last re-sends land
        before = {k: len(v) for k, v in heard.items()}
        assert before["a"] == before["b"] and "IdMismatch" not in shared.drops.as_dict()
        liar = other.publisher(keys.uav_state("m", 3), lossless=True)
        liar.put(wire.encode(st))  # once: counted once for both hosted agents, reaching neither
        assert wait_until(lambda: shared.drops.as_dict().get("IdMismatch", 0) >= 1)
        time.sleep(0.2)
        assert {k: len(v) for k, v in heard.items()} == before and shared.drops.as_dict()["IdMismatch"] == 1
        token = other.liveliness_token(keys.uav_alive("m", 7))
        time.sleep(0.3)
        other.release(token)
        assert wait_until(lambda: gone["a"] and gone["b"])
        assert gone["a"] == [keys.uav_alive("m", 7)] == gone["b"]
        a.close()
        b.close()


def test_onboard_vehicles_flag_rejects_a_bad_list_and_a_single_vehicle_option_in_one_line():
    for args, text in ((["--vehicles", "3-1"], "bad part"), (["--vehicles", "1-2", "--tlog", "x.tlog"], "--tlog-dir"),
                       (["--vehicles", "1-2", "--journal", "x.journal"], "--journal-dir")):
        r = subprocess.run([sys.executable, "-m", "onboard", "--config", str(REPO / "config/paper/cvt.toml"), *args],
                           capture_output=True, text=True, cwd=REPO, timeout=60)
        assert r.returncode == 2 and text in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


@pytest.mark.parametrize("args,text", [
    (["--vehicle", "1", "--mavlink", "udpin:127.0.0.1:99999"], "--mavlink: 'udpin:127.0.0.1:99999': expected a port "
                                                                "in 1..65535, got '99999'"),
    (["--vehicle", "1", "--mavlink", "udpin:127.0.0.1:x"], "--mavlink: 'udpin:127.0.0.1:x': expected a port"),
    (["--vehicle", "1", "--router", "tcp/"], "--router: endpoint 'tcp/': expected PROTO/HOST:PORT"),
    (["--vehicle", "1", "--start-timeout", "-1"], "--start-timeout: expected seconds > 0, got -1"),
    (["--vehicle", "1", "--start-timeout", "nan"], "--start-timeout: expected seconds > 0, got nan"),
    (["--vehicle", "1", "--zenoh-lease-s", "0.1"], "--zenoh-lease-s: expected a lease of 1 to 600 s "
                                                    "(run.zenoh_lease_s), got 0.1"),
    (["--vehicles", "1-99999999999"], "expected ids up to 50000"),
    (["--vehicles", "1,1"], "vehicle ids: vehicle 1 is listed twice in '1,1'"),
    (["--vehicles", "1-100"], "vehicle 5-100 is not in mission 'paper-cvt'"),
])
def test_onboard_checks_its_options_before_anything_starts(args, text):
    """Each was found late (a bad --router as "no heartbeat" 15 s later), as a traceback (a port
    past 65535, inside pymavlink) or not at all (a start timeout of -1 s)."""
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "onboard", "--config", str(REPO / "config/paper/cvt.toml"), *args],
                       capture_output=True, text=True, cwd=REPO, timeout=60)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: ") and text in lines[0], r.stderr
    assert time.monotonic() - t0 < 15  # (the heartbeat wait it used to reach is 15 s)


def test_onboard_fetching_its_mission_from_a_router_nobody_runs_is_one_line():
    from onboard.host import EXIT_LINK
    from sprayswarm.zenoh_conf import free_tcp_port

    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    r = subprocess.run([sys.executable, "-m", "onboard", "--mission", "m", "--router", ep, "--vehicle", "1"],
                       capture_output=True, text=True, cwd=REPO, timeout=60)
    assert r.returncode == EXIT_LINK and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.strip().splitlines() == [f"error: zenoh router {ep}: Unable to connect to any of [Single({ep})]!"]


def test_a_lone_agent_is_its_autopilots_gcs_before_it_joins_the_swarm(tmp_path):
    """A lone agent (a companion computer) hears its autopilot and starts the GCS heartbeat
    before it opens its Zenoh sessions: with no router to join, the (real MAVLink) mock has
    still had its GCS heartbeat. The agent then ends with one line naming the router, the
    link-failure code, and no traceback."""
    from ground_station.mission_run import with_free_ports
    from onboard.host import EXIT_LINK
    from sim_bridge import MockAutopilot
    from sprayswarm.config import mission_to_toml

    m = with_free_ports(load_mission(REPO / "config/paper/consensus.toml"))  # its router port: nobody listens
    vid = m.vehicle_ids[0]
    cfg = tmp_path / "mission.toml"
    cfg.write_text(mission_to_toml(m))
    with MockAutopilot.from_mission(m, vid, clock="realtime") as mock:
        r = subprocess.run([sys.executable, "-m", "onboard", "--config", str(cfg), "--vehicle", str(vid)],
                           capture_output=True, text=True, cwd=tmp_path, timeout=60)
        assert mock.last_gcs_heartbeat is not None, r.stderr
    errors = [line for line in r.stderr.splitlines() if line.startswith("error:")]
    assert r.returncode == EXIT_LINK and "Traceback" not in r.stderr, r.stderr
    assert len(errors) == 1 and m.run.router_listen[0].replace("0.0.0.0", "127.0.0.1") in errors[0], r.stderr


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_an_interrupted_agent_exits_with_128_plus_its_signal(tmp_path, router_ep, sig):
    """A lone agent airborne, waiting for its mission to start, stopped by Ctrl-C or by SIGTERM
    (`systemctl stop`): it stops cleanly and says so in one line, and its exit code names the
    signal as a shell would (130, 143; SIGTERM used to exit 130 as well)."""
    from ground_station.mission_run import with_free_ports
    from sim_bridge import MockAutopilot
    from sprayswarm.config import mission_to_toml

    m = with_free_ports(load_mission(REPO / "config/paper/consensus.toml"))
    vid = m.vehicle_ids[0]
    cfg = tmp_path / "mission.toml"
    cfg.write_text(mission_to_toml(m))
    stages = []
    with open_session(client_config([router_ep])) as z, MockAutopilot.from_mission(m, vid, clock="realtime"):
        z.subscriber(keys.ready(m.name, vid), lambda s: stages.append(wire.decode(s.payload).stage))
        p = subprocess.Popen([sys.executable, "-m", "onboard", "--config", str(cfg), "--vehicle", str(vid),
                              "--router", router_ep], stderr=subprocess.PIPE, text=True, cwd=tmp_path)
        try:
            assert wait_until(lambda: "airborne" in stages or p.poll() is not None, timeout_s=60), stages
            assert p.poll() is None, p.stderr.read()
            p.send_signal(sig)
            _, err = p.communicate(timeout=60)
        finally:
            if p.poll() is None:
                p.kill()
    assert p.returncode == 128 + sig, err
    assert "Traceback" not in err and err.strip().splitlines()[-1] == f"agent {vid}: interrupted, stopped", err


@pytest.mark.timeout(180)
def test_a_hosts_agents_start_in_turns_each_link_opened_only_in_its_turn(tmp_path):
    """One host, four agents, one start-up slot: each agent opens its autopilot link only once
    the one before it is airborne (its tlog begins after that agent's start-up line), so a
    waiting agent parses nothing its autopilot streams unasked. Once airborne, each asks for
    the slower waiting streams (positions at 2 Hz, landed state at 1 Hz), and the run still
    equals ``sim``."""
    import re
    from datetime import datetime

    import numpy as np
    from pymavlink import mavutil

    from ground_station.mission_run import RunOptions, run_mission, with_free_ports
    from ground_station.simulate import simulate

    m = with_free_ports(load_mission(REPO / "config/paper/consensus.toml",
                                     ["run.agent_hosts=1", "run.host_startup_slots=1", "run.duration_s=1.0"]))
    res = run_mission(m, RunOptions(out=tmp_path, quiet=True))
    log = (tmp_path / "logs" / "host1.log").read_text()
    airborne = {}
    for line in log.splitlines():
        if (hit := re.search(r"start-up of vehicle (\d+):", line)):
            airborne[int(hit.group(1))] = datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f").timestamp()
    assert sorted(airborne) == list(m.vehicle_ids), log[-2000:]
    first_rx, waiting = {}, {}
    pos_id = mavutil.mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    for vid in m.vehicle_ids:
        tl = mavutil.mavlink_connection(str(tmp_path / "tlogs" / f"uav{vid}.tlog"))
        while (msg := tl.recv_msg()) is not None:
            first_rx.setdefault(vid, msg._timestamp)
            if msg.get_type() == "COMMAND_LONG" and msg.command == 511 and int(msg.param1) == pos_id:
                waiting[vid] = max(waiting.get(vid, 0.0), msg.param2)
    order = sorted(m.vehicle_ids, key=first_rx.__getitem__)
    for before, after in zip(order, order[1:]):
        assert first_rx[after] > airborne[before], (before, after, first_rx, airborne)
    assert waiting == {vid: 500_000.0 for vid in m.vehicle_ids}  # 2 Hz once airborne (10 Hz before)
    s = simulate(m)
    assert np.array_equal(np.array([r.pos for r in res.ticks]), np.array([r.pos for r in s.ticks]))
    assert np.array_equal(res.spray_total, s.spray_total)


def test_shared_session_declares_outside_its_lock_and_once_per_key(router_ep, monkeypatch):
    """Many hosted agents subscribing at once: a declaration in progress (held up here until
    the test lets it go) holds up no agent subscribing to another key, and agents asking for
    the same key get one subscriber between them."""
    import threading

    import onboard.bus as bus

    real = bus._Fanout.__init__
    declared, release = [], threading.Event()

    def held(self, session, key, cls):
        declared.append(key)
        if key.endswith("/held"):
            assert release.wait(10.0)
        real(self, session, key, cls)

    monkeypatch.setattr(bus._Fanout, "__init__", held)
    with open_session(client_config([router_ep])) as host:
        shared = SharedSession(host, shared=True)
        views = [shared.view() for _ in range(5)]
        same = [threading.Thread(target=v.subscriber, args=("m/held", wire.ClockTick, lambda m: None))
                for v in views[:3]]
        for t in same:
            t.start()
        assert wait_until(lambda: declared == ["m/held"])
        other = threading.Thread(target=views[3].subscriber, args=("m/other", wire.ClockTick, lambda m: None))
        other.start()
        other.join(5.0)
        assert not other.is_alive() and shared.subscriptions() == 1  # done while the first still declares
        release.set()
        for t in same:
            t.join(5.0)
        assert declared.count("m/held") == 1 and shared.subscriptions() == 2
        assert len(shared._fanouts[("m/held", wire.ClockTick)].handlers) == 3
        for v in views:
            v.close()
        assert shared.subscriptions() == 0


class _Lines(logging.Handler):
    """Every record's (speaker, message), as the host's log format shows them."""

    def __init__(self):
        super().__init__()
        self.addFilter(SpeakerFilter())
        self.lines: list[tuple[str, str]] = []

    def emit(self, record):
        self.lines.append((record.speaker, record.getMessage()))


def test_a_hosts_log_lines_name_the_agent_they_speak_for_on_every_shared_thread(router_ep):
    """In a host, a line logged by an agent's Zenoh handler (on Zenoh's receive thread), by its
    liveliness handler, or by its steps on the host loop names that agent; a line logged for
    no agent keeps its thread's name."""
    lines = _Lines()
    root = logging.getLogger()
    root.addHandler(lines)
    said = logging.getLogger("tests.host_log")
    said.setLevel(logging.INFO)
    try:
        with open_session(client_config([router_ep])) as host, open_session(client_config([router_ep])) as gs, \
                open_session(client_config([router_ep])) as ctl:
            shared = SharedSession(host, shared=True, ctl=ctl)
            views = {v: shared.view(f"agent{v}") for v in (1, 2)}
            heard = {1: [], 2: []}
            for v, bus in views.items():
                def on_tick(msg, v=v):
                    said.info("tick %d heard", msg.tick)
                    heard[v].append(msg)
                bus.subscriber(keys.clock("m"), wire.ClockTick, on_tick)
                bus.liveliness_subscriber(keys.uav_all("m", "alive"), lambda s: said.info("token %s", s.key_expr))
            pub = gs.publisher(keys.clock("m"))
            assert wait_until(lambda: heard[1] and heard[2], every=lambda: pub.put(wire.encode(_tick(1))))
            gs.liveliness_token(keys.uav_alive("m", 9))
            assert wait_until(lambda: sum("token" in m for _, m in lines.lines) >= 2)

            def steps(n):
                said.info("step of %d", n)
                yield Sleep(0.01)
                said.info("step of %d again", n)
                return n

            loop = HostLoop("host-loop")
            out = {}
            threads = [threading.Thread(target=lambda n=n: out.__setitem__(n, loop.run(steps(n), f"agent{n}")))
                       for n in (1, 2)]
            for t in threads:
                t.start()
            for t in threads:
                t.join(5.0)
            assert out == {1: 1, 2: 2}
            said.info("for nobody")
    finally:
        root.removeHandler(lines)
    mine = [(who, m) for who, m in lines.lines if m.startswith(("tick", "token", "step", "for nobody"))]
    assert {("agent1", "tick 1 heard"), ("agent2", "tick 1 heard")} <= set(mine)
    assert {who for who, m in mine if m.startswith("token")} == {"agent1", "agent2"}
    assert {(who, m) for who, m in mine if m.startswith("step")} == {
        ("agent1", "step of 1"), ("agent1", "step of 1 again"), ("agent2", "step of 2"), ("agent2", "step of 2 again")}
    assert ("MainThread", "for nobody") in mine
