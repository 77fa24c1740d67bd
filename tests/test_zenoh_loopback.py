"""Real Zenoh on loopback: a Python-hosted router and client sessions.

Every session binds/connects 127.0.0.1 only, with multicast scouting off
(enforced by sprayswarm.zenoh_conf), on a fresh port per test.
"""

from __future__ import annotations

import logging
import os
import selectors
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path
from typing import Iterator

import pytest
import zenoh

from ground_station.router import Router
from sprayswarm import keys, wire
from sprayswarm.zenoh_conf import (
    LOSSLESS,
    TlsFiles,
    client_config,
    free_tcp_port,
    open_session,
    peer_config,
    router_config,
    validate_endpoint,
)
from tests.helpers import wait_until

pytestmark = pytest.mark.timeout(60)

MISSION = "loopback"
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def endpoint() -> Iterator[str]:
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    with Router([ep]) as router:
        assert router.is_open
        yield ep
    assert not router.is_open


def reading(seq: int = 0) -> wire.SensorReading:
    return wire.SensorReading(sensor_id=4, east_m=10.0, north_m=20.0, value=0.75, t_s=0.5 * seq, tick=seq, seq=seq)


# ----------------------------------------------------------------------------- configs


def test_configs_are_loopback_only_and_explicit() -> None:
    ep = "tcp/127.0.0.1:7447"
    for conf, mode in (
        (router_config([ep]), "router"),
        (client_config([ep]), "client"),
        (peer_config(["tcp/127.0.0.1:0"], [ep]), "peer"),
    ):
        assert conf.get_json("mode") == f'"{mode}"'
        assert conf.get_json("scouting/multicast/enabled") == "false"
    assert router_config([ep]).get_json("listen/endpoints") == f'["{ep}"]'
    assert client_config([ep]).get_json("listen/endpoints") == "[]"  # clients bind nothing
    assert client_config([ep], lease_ms=1500).get_json("transport/link/tx/lease") == "1500"
    assert router_config([ep], multicast=True).get_json("scouting/multicast/enabled") == "true"


def test_open_waits_for_peers_only_where_there_are_some() -> None:
    """``open`` of a router or peer waits ``scouting/delay`` for the peers it scouts for or
    connects to (500 ms by zenoh's default): a router with neither (the mission's own) does
    not wait; one chained upstream, or scouting by multicast, keeps zenoh's default."""
    ep, up = "tcp/127.0.0.1:7447", "tcp/127.0.0.1:7448"
    assert router_config([ep]).get_json("scouting/delay") == "0"
    assert peer_config(["tcp/127.0.0.1:0"]).get_json("scouting/delay") == "0"
    for chained in (router_config([ep], connect=[up]), router_config([ep], multicast=True),
                    peer_config(["tcp/127.0.0.1:0"], [up])):
        assert chained.get_json("scouting/delay") == "null"
    assert client_config([ep]).get_json("scouting/delay") == "null"  # a client's open connects to its router


@pytest.mark.parametrize(
    "bad, text",
    [
        ("127.0.0.1:7447", "PROTO/HOST:PORT"),
        ("http/127.0.0.1:7447", "PROTO one of"),
        ("tcp/127.0.0.1", "missing ':PORT'"),
        ("tcp/127.0.0.1:0", "port in 1..65535"),
        ("tcp/127.0.0.1:70000", "port in 1..65535"),
        ("tcp/[::1:7447", "IPv6"),
        ("tcp/no host:7447", "IPv4 address"),
    ],
)
def test_endpoint_validation(bad: str, text: str) -> None:
    with pytest.raises(ValueError, match=text.replace("(", r"\(").replace(".", r"\.")):
        client_config([bad])


def test_config_hooks_and_errors(tmp_path: Path) -> None:
    assert validate_endpoint("tcp/[::1]:7447") == "tcp/[::1]:7447"
    assert validate_endpoint("udp/localhost:7447") == "udp/localhost:7447"
    with pytest.raises(ValueError, match="list of endpoints"):
        client_config("tcp/127.0.0.1:7447")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="tls=TlsFiles"):
        client_config(["tls/localhost:7447"])
    with pytest.raises(ValueError, match="tls.root_ca_certificate"):
        client_config(["tls/localhost:7447"], tls=TlsFiles(tmp_path / "missing.pem"))
    with pytest.raises(ValueError, match="lease_ms"):
        client_config(["tcp/127.0.0.1:7447"], lease_ms=0)
    with pytest.raises(ValueError, match="'no/such/key'"):
        client_config(["tcp/127.0.0.1:7447"], extra={"no/such/key": 1})
    pem = {n: tmp_path / f"{n}.pem" for n in ("ca", "cert", "key")}
    for p in pem.values():
        p.write_text("placeholder")
    tls = TlsFiles(pem["ca"], pem["cert"], pem["key"], enable_mtls=True)
    r = router_config(["tls/127.0.0.1:7447"], tls=tls)
    assert r.get_json("transport/link/tls/listen_certificate") == f'"{pem["cert"]}"'
    assert r.get_json("transport/link/tls/enable_mtls") == "true"
    c = client_config(["tls/127.0.0.1:7447"], tls=tls)
    assert c.get_json("transport/link/tls/connect_private_key") == f'"{pem["key"]}"'
    with pytest.raises(ValueError, match="mTLS needs"):
        client_config(["tls/127.0.0.1:7447"], tls=TlsFiles(pem["ca"], enable_mtls=True))
    acl = {
        "enabled": True,
        "default_permission": "deny",
        "rules": [{"id": "uav3", "messages": ["put"], "flows": ["ingress"], "permission": "allow",
                   "key_exprs": [keys.uav_prefix(MISSION, 3)]}],
        "subjects": [{"id": "lo", "interfaces": ["lo"]}],
        "policies": [{"rules": ["uav3"], "subjects": ["lo"]}],
    }
    assert '"sprayswarm/loopback/uav/3/**"' in router_config(["tcp/127.0.0.1:7447"], acl=acl).get_json(
        "access_control/rules"
    )


# ----------------------------------------------------------------------------- through the router


def test_pub_sub_sensor_reading(endpoint: str) -> None:
    got: list[tuple[str, wire.Message]] = []
    counter = wire.DropCounter()

    def on_sample(sample: zenoh.Sample) -> None:
        msg = wire.decode_or_count(sample.payload, counter, expected=wire.SensorReading)
        if msg is not None:
            got.append((str(sample.key_expr), msg))

    with open_session(client_config([endpoint])) as pub, open_session(client_config([endpoint])) as sub:
        sub.subscriber(keys.sensor_all(MISSION), on_sample)
        key = keys.sensor(MISSION, 4)
        assert wait_until(lambda: bool(got), every=lambda: pub.session.put(key, wire.encode(reading())))
    assert counter.total == 0
    key_seen, msg = got[0]
    assert keys.parse(key_seen, MISSION) == ("sensor", 4)
    assert msg == reading()


def test_queryable_serves_mission_config(endpoint: str) -> None:
    cfg = wire.MissionConfig.from_toml(MISSION, '[mission]\nname = "loopback"\nperiod_s = 0.5\n')
    served: list[str] = []

    def on_query(query: zenoh.Query) -> None:
        served.append(str(query.selector))
        query.reply(keys.config(MISSION), wire.encode(cfg))

    with open_session(client_config([endpoint])) as gs, open_session(client_config([endpoint])) as agent:
        gs.queryable(keys.config(MISSION), on_query)
        replies: list[wire.Message] = []

        def ask() -> None:
            for reply in agent.session.get(keys.config(MISSION), timeout=1.0):
                if reply.ok is not None:
                    replies.append(wire.decode(reply.ok.payload, wire.MissionConfig))

        assert wait_until(lambda: bool(replies), every=ask)
    assert replies[0] == cfg and served


def test_liveliness_token_put_and_delete_on_close(endpoint: str) -> None:
    events: list[tuple[str, zenoh.SampleKind]] = []
    lock = threading.Lock()

    def on_alive(sample: zenoh.Sample) -> None:
        with lock:
            events.append((str(sample.key_expr), sample.kind))

    def kinds() -> list[zenoh.SampleKind]:
        with lock:
            return [k for _, k in events]

    with open_session(client_config([endpoint])) as gs:
        gs.liveliness_subscriber(keys.uav_all(MISSION, "alive"), on_alive, history=True)
        agent = open_session(client_config([endpoint]))
        scope = agent.__enter__()
        try:
            scope.liveliness_token(keys.uav_alive(MISSION, 7))
            assert wait_until(lambda: zenoh.SampleKind.PUT in kinds())
        finally:
            agent.__exit__(None, None, None)  # closes the owner session
        assert wait_until(lambda: zenoh.SampleKind.DELETE in kinds())
    with lock:
        assert [keys.parse(k) for k, _ in events] == [("uav_alive", 7), ("uav_alive", 7)]
        assert [k for _, k in events] == [zenoh.SampleKind.PUT, zenoh.SampleKind.DELETE]


def test_garbage_is_dropped_counted_and_subscriber_keeps_running(
    endpoint: str, caplog: pytest.LogCaptureFixture
) -> None:
    counter = wire.DropCounter()
    good: list[wire.Message] = []
    lg = logging.getLogger("test.loopback.agent")

    def on_sample(sample: zenoh.Sample) -> None:
        msg = wire.decode_or_count(sample.payload, counter, lg, expected=wire.SensorReading, key=sample.key_expr)
        if msg is not None:
            good.append(msg)

    key = keys.sensor(MISSION, 4)
    valid = wire.encode(reading(1))
    with caplog.at_level(logging.WARNING, logger="test.loopback.agent"):
        with open_session(client_config([endpoint])) as pub, open_session(client_config([endpoint])) as sub:
            sub.subscriber(keys.sensor_all(MISSION), on_sample)
            # Wait until the route exists (garbage probes get counted as they arrive).
            probes = [0]

            def probe() -> None:
                probes[0] += 1
                pub.session.put(key, b"\x00garbage")

            assert wait_until(lambda: counter.total > 0, every=probe)
            pub.session.put(key, b"SW\x09" + valid[3:])  # future version
            pub.session.put(key, valid[:-3])  # truncated
            pub.session.put(key, wire.encode(wire.ClockTick(1, 0.5, 0.5, "lockstep", "sense")))  # wrong type
            pub.session.put(key, valid)
            assert wait_until(lambda: bool(good))
            assert wait_until(lambda: counter["UnexpectedMessage"] == 1)
    # Samples from one publisher arrive in order, so every probe that got routed was counted.
    assert good == [reading(1)]
    assert 1 <= counter["BadMagic"] <= probes[0]
    assert counter["VersionMismatch"] == 1 and counter["TruncatedMessage"] == 1
    warnings = [r.getMessage() for r in caplog.records if r.name == "test.loopback.agent"]
    assert len(warnings) == 4  # once per kind, later BadMagic probes are DEBUG
    assert any(key in w for w in warnings)


# ----------------------------------------------------------------------------- router CLI as a subprocess


def _read_line(proc: subprocess.Popen[str], timeout_s: float) -> str:
    assert proc.stdout is not None
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    try:
        if not sel.select(timeout_s):
            raise AssertionError(f"no output from router within {timeout_s} s")
        return proc.stdout.readline()
    finally:
        sel.close()


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_router_cli_subprocess(signum: signal.Signals) -> None:
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "ground_station.router", "--listen", ep, "--log-level", "WARNING"],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = _read_line(proc, 20.0)
        assert line.strip() == f"router listening on {ep}", line
        got: list[wire.Message] = []
        with open_session(client_config([ep])) as a, open_session(client_config([ep])) as b:
            b.subscriber(keys.uav_all(MISSION, "state"), lambda s: got.append(wire.decode(s.payload)))
            state = wire.UavState(3, 0, 0.0, 1.0, 2.0, 10.0, 0.0, 0.0)
            assert wait_until(lambda: bool(got), every=lambda: a.session.put(keys.uav_state(MISSION, 3), wire.encode(state)))
        assert got[0] == state
        t0 = time.monotonic()
        proc.send_signal(signum)
        rc = proc.wait(timeout=10.0)
        assert rc == 0, proc.stderr.read() if proc.stderr else ""
        assert time.monotonic() - t0 < 5.0
        assert proc.stdout is not None and "router stopped" in proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5.0)
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()


def test_router_cli_rejects_bad_endpoint() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "ground_station.router", "--listen", "tcp/127.0.0.1"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert proc.returncode == 2
    assert "missing ':PORT'" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def _doc_example() -> str:
    text = (REPO / "docs" / "protocol.md").read_text()
    start = text.index("```python\n", text.index("## Example")) + len("```python\n")
    return text[start : text.index("```", start)]


def test_protocol_doc_example(endpoint: str, tmp_path: Path) -> None:
    """The standalone example in docs/protocol.md publishes readings our decoder accepts."""
    source = _doc_example()
    assert "sprayswarm." not in source.replace("sprayswarm/", "")  # no sprayswarm import
    script = tmp_path / "sensor_node.py"
    script.write_text(source)
    counter = wire.DropCounter()
    got: list[wire.Message] = []

    def on_sample(sample: zenoh.Sample) -> None:
        msg = wire.decode_or_count(sample.payload, counter, expected=wire.SensorReading)
        if msg is not None:
            got.append(msg)

    with open_session(client_config([endpoint])) as sub:
        sub.subscriber(keys.sensor_all(MISSION), on_sample)
        time.sleep(0.2)  # let the subscription reach the router before the node starts
        proc = subprocess.run(
            [sys.executable, str(script), endpoint, MISSION], capture_output=True, text=True, timeout=30
        )
        assert proc.returncode == 0, proc.stderr
        assert wait_until(lambda: len(got) >= 10)
    assert counter.total == 0
    assert all(isinstance(m, wire.SensorReading) and m.sensor_id == 17 for m in got)
    seqs = [m.seq for m in got]
    assert seqs == sorted(seqs) and seqs[-1] == 19
    for m in got:
        assert m.tick == m.seq and m.value == pytest.approx(0.1 * m.seq) and m.t_s == pytest.approx(0.1 * m.seq)


def test_lossless_publisher_loses_nothing_to_a_stalled_reader():
    """A lockstep tick waits for every clock tick, reading, state, cell and truth, so their
    publishers are LOSSLESS (congestion control BLOCK). A reader process frozen with SIGSTOP
    for 0.3 s while 20000 samples go out still gets every one of them: the publisher waits for
    it. With Zenoh's default (DROP) the same burst loses samples once the link's queue is full."""
    n = 20000
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    reader = textwrap.dedent(f"""
        import sys, time, zenoh
        from sprayswarm.zenoh_conf import client_config
        s = zenoh.open(client_config([{ep!r}]))
        n = {{"drop": 0, "block": 0}}
        subs = [s.declare_subscriber(f"t/{{m}}", zenoh.handlers.Callback(
                    lambda x, m=m: n.__setitem__(m, n[m] + 1), indirect=False)) for m in n]
        print("ready", flush=True)
        sys.stdin.readline()
        end = time.monotonic() + 30.0  # what is still on its way (a loaded machine is slow)
        while n["block"] < {n} and time.monotonic() < end:
            time.sleep(0.05)
        print(n["drop"], n["block"], flush=True)
        s.close()
    """)
    with zenoh.open(router_config([ep])) as router:
        child = subprocess.Popen([sys.executable, "-c", reader], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                 text=True, cwd=Path(__file__).resolve().parent.parent)
        try:
            assert child.stdout.readline().strip() == "ready"
            time.sleep(0.5)  # the subscriptions reach the router
            for mode, kw in (("drop", {}), ("block", LOSSLESS)):
                pub = router.declare_publisher(f"t/{mode}", **kw)
                os.kill(child.pid, signal.SIGSTOP)  # frozen for 0.3 s of the burst (BLOCK waits it out)
                thaw = threading.Timer(0.3, os.kill, (child.pid, signal.SIGCONT))
                thaw.start()
                try:
                    for _ in range(n):
                        pub.put(b"x" * 200)
                finally:
                    thaw.join()
                    os.kill(child.pid, signal.SIGCONT)
                time.sleep(0.3)
            child.stdin.write("\n")
            child.stdin.flush()
            _, lossless_mode = map(int, child.stdout.readline().split())
        finally:
            child.kill()
            child.wait()
    assert lossless_mode == n  # (DROP's loss depends on the socket buffers: 17306 of 20000 here)


def test_the_token_of_an_agent_whose_link_died_silently_goes_within_the_duplicate_grace(tmp_path):
    """An agent whose link dies without closing (here: its process stopped, SIGSTOP; in the field
    a cut radio link or a companion computer that lost power) keeps its liveliness token on the
    router until Zenoh's lease runs out. An agent started again meanwhile (the computer back up)
    must not take that token for a live second agent: with a 3 s grace it was refused (exit 2,
    which systemd does not restart on). The grace outlasts the lease: the check passes once the
    router has dropped the dead session."""
    from onboard.host import DUPLICATE_GRACE_S, refuse_a_second_agent
    from sprayswarm.zenoh_conf import ZENOH_LEASE_S

    assert DUPLICATE_GRACE_S > ZENOH_LEASE_S
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    key = keys.uav_alive("lease", 1)
    holder = textwrap.dedent(f"""
        import sys, time, zenoh
        from sprayswarm.zenoh_conf import client_config
        s = zenoh.open(client_config([{ep!r}]))
        tok = s.liveliness().declare_token({key!r})
        print("held", flush=True)
        time.sleep(600)
    """)
    with Router([ep]), open_session(client_config([ep])) as scope:
        p = subprocess.Popen([sys.executable, "-c", holder], stdout=subprocess.PIPE, text=True, cwd=REPO)
        try:
            assert p.stdout.readline().strip() == "held"
            assert wait_until(lambda: scope.live_tokens(key), 5.0)
            p.send_signal(signal.SIGSTOP)  # silent: its TCP link stays open, and says nothing more
            t0 = time.monotonic()
            refuse_a_second_agent(scope, key, 1)  # raised DuplicateAgent after 3 s
            waited = time.monotonic() - t0
            assert 0.5 * ZENOH_LEASE_S < waited < DUPLICATE_GRACE_S, waited
        finally:
            p.kill()
            p.wait(10)


def test_the_router_drops_a_silent_session_after_that_sessions_own_lease(tmp_path):
    """``run.zenoh_lease_s``: a client opened with a 1 s lease and then stopped (SIGSTOP: its
    TCP link stays open and says nothing) loses its liveliness token about a second later,
    under a router left at Zenoh's default; one opened with the default still holds it then.
    The lease that counts is the silent process's own, so every process of a mission takes
    the mission's (measured: a default-lease client under a 1 s router went after 9 s)."""
    from sprayswarm.zenoh_conf import lease_ms

    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"

    def holder(key: str, lease_s):
        return textwrap.dedent(f"""
            import sys, time, zenoh
            from sprayswarm.zenoh_conf import client_config
            s = zenoh.open(client_config([{ep!r}], lease_ms={lease_ms(lease_s)!r}))
            tok = s.liveliness().declare_token({key!r})
            print("held", flush=True)
            time.sleep(600)
        """)

    short, default = keys.uav_alive("lease", 1), keys.uav_alive("lease", 2)
    with Router([ep]), open_session(client_config([ep])) as scope:
        procs = [subprocess.Popen([sys.executable, "-c", holder(k, lease)], stdout=subprocess.PIPE, text=True,
                                  cwd=REPO) for k, lease in ((short, 1.0), (default, None))]
        try:
            for p in procs:
                assert p.stdout.readline().strip() == "held"
            assert wait_until(lambda: len(scope.live_tokens(keys.uav_all("lease", "alive"))) == 2, 5.0)
            for p in procs:
                p.send_signal(signal.SIGSTOP)
            t0 = time.monotonic()
            assert wait_until(lambda: not scope.live_tokens(short), 5.0)
            gone_s = time.monotonic() - t0
            assert 0.3 < gone_s < 3.0, gone_s
            time.sleep(max(0.0, 3.0 - gone_s))
            assert scope.live_tokens(default), "the default-lease session went within 3 s"
        finally:
            for p in procs:
                p.kill()
                p.wait(10)


def test_the_lease_default_is_one_number_in_the_schema_and_the_link_code():
    """``run.zenoh_lease_s``'s default is written in the config schema (which does not import
    zenoh) and as ``zenoh_conf.ZENOH_LEASE_S``; `run` passes the agents ``--zenoh-lease-s`` only
    when the mission's differs from the latter, so the two must agree."""
    from sprayswarm.config_schema import Run
    from sprayswarm.zenoh_conf import ZENOH_LEASE_S

    assert Run.model_fields["zenoh_lease_s"].default == ZENOH_LEASE_S
