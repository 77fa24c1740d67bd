"""Real Zenoh over mTLS on loopback with the mission ACL (generated bundle, Python-hosted router).

Every session uses ``tls/127.0.0.1:PORT`` on a fresh port, multicast scouting off
(sprayswarm.zenoh_conf), and is closed by the test that opened it.
"""

from __future__ import annotations

import threading
import time
from contextlib import ExitStack, contextmanager
from typing import Iterator

import pytest
import zenoh

from ground_station.keys import generate_bundle
from sprayswarm import keys, security, wire
from sprayswarm.config import load_mission_text
from sprayswarm.zenoh_conf import TlsFiles, client_config, free_tcp_port, open_session, router_config
from tests.helpers import wait_until

pytestmark = pytest.mark.timeout(60)

M = "acltls"
MISSION = f"""
name = "{M}"
[domain]
width_m = 2.0
height_m = 2.0
[run]
clock = "realtime"
[[vehicles]]
id = 1
start_east_m = 0.5
start_north_m = 0.5
[[vehicles]]
id = 2
start_east_m = 1.5
start_north_m = 0.5
connection = "udpin:127.0.0.1:14599"   # a real vehicle: the bridge may not speak for it
[[vehicles]]
id = 3
start_east_m = 1.0
start_north_m = 1.5
"""


@pytest.fixture(scope="module")
def bundles(tmp_path_factory):
    mission = load_mission_text(MISSION)
    base = tmp_path_factory.mktemp("acl")
    ours = generate_bundle(mission, base / "ours").bundle
    other = generate_bundle(mission, base / "other").bundle  # same names, another CA
    return ours, other


class Inbox:
    """Thread-safe record of (key, payload bytes) received by a subscriber."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.items: list[tuple[str, bytes]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))

    def snapshot(self) -> list[tuple[str, bytes]]:
        with self._lock:
            return list(self.items)

    def has(self, key: str, payload: bytes) -> bool:
        return (key, payload) in self.snapshot()

    def payloads(self, key: str) -> set[bytes]:
        return {p for k, p in self.snapshot() if k == key}


@contextmanager
def router(bundle: security.Bundle, *, acl: bool = True, mtls: bool = True) -> Iterator[tuple]:
    ep = f"tls/127.0.0.1:{free_tcp_port()}"
    tls = bundle.router_tls()
    if not mtls:
        tls = TlsFiles(tls.root_ca_certificate, tls.certificate, tls.private_key, enable_mtls=False)
    with open_session(router_config([ep], tls=tls, acl=bundle.acl(M) if acl else None)) as scope:
        yield scope, ep


def client(ep: str, tls: TlsFiles):
    return open_session(client_config([ep], tls=tls))


def state(vid: int, east_m: float, tick: int = 0) -> bytes:
    return wire.encode(wire.UavState(vehicle_id=vid, tick=tick, t_s=0.1 * tick, east_m=east_m, north_m=0.5,
                                     alt_m=10.0, vel_east_mps=0.0, vel_north_mps=0.0))


def reading(sid: int, value: float, tick: int) -> bytes:
    return wire.encode(wire.SensorReading(sensor_id=sid, east_m=1.0, north_m=1.0, value=value, t_s=0.1 * tick,
                                          tick=tick, seq=tick))


# --------------------------------------------------------------------------- mTLS


def test_vehicle_certificate_connects_pubsub_query_and_liveliness_work(bundles):
    ours, _ = bundles
    with router(ours) as (gs, ep), client(ep, ours.client_tls(1)) as u1, client(ep, ours.client_tls(2)) as u2:
        gs_in, u2_in = Inbox(), Inbox()
        gs.subscriber(keys.mission_all(M), gs_in)
        u2.subscriber(keys.uav_all(M, "state"), u2_in)
        alive: list[str] = []
        gs.liveliness_subscriber(f"{keys.mission_prefix(M)}/uav/*/alive",
                                 lambda s: alive.append(str(s.key_expr)) if s.kind == zenoh.SampleKind.PUT else None)
        cfg = wire.encode(wire.MissionConfig.from_toml(M, MISSION))
        gs.queryable(keys.config(M), lambda q: q.reply(keys.config(M), cfg))
        msg = state(1, 0.25)
        assert wait_until(lambda: gs_in.has(keys.uav_state(M, 1), msg) and u2_in.has(keys.uav_state(M, 1), msg),
                        every=lambda: u1.session.put(keys.uav_state(M, 1), msg))
        assert wire.decode(gs_in.payloads(keys.uav_state(M, 1)).pop()) == wire.decode(msg)
        replies = [r.ok.payload.to_bytes() for r in u1.session.get(keys.config(M), timeout=2.0) if r.ok is not None]
        assert replies == [cfg]
        u2.liveliness_token(keys.uav_alive(M, 1))  # spoofed token: not allowed for uav-2
        u2.liveliness_token(keys.uav_alive(M, 2))  # its own: allowed, declared after the spoof
        assert wait_until(lambda: keys.uav_alive(M, 2) in alive)
        time.sleep(0.3)
        assert alive == [keys.uav_alive(M, 2)]
        u1.liveliness_token(keys.uav_alive(M, 1))
        assert wait_until(lambda: keys.uav_alive(M, 1) in alive)


def test_the_bridge_may_hold_its_mocks_tokens_and_no_agents(bundles):
    """A bridge holds a liveliness token for each mock it serves (a second bridge of one mock
    refuses to start): the ACL lets `sim-bridge` declare `uav/*/mock` and nothing else; it
    may not speak for an agent (`alive`), nor may a monitor hold a mock's token."""
    from sprayswarm.zenoh_conf import live_tokens

    ours, _ = bundles
    with router(ours) as (gs, ep), client(ep, ours.client_tls("sim-bridge")) as br, \
            client(ep, ours.client_tls("monitor")) as mon, client(ep, ours.client_tls(3)) as u3:
        seen: list[str] = []
        gs.liveliness_subscriber(f"{keys.mission_prefix(M)}/uav/**",
                                 lambda s: seen.append(str(s.key_expr)) if s.kind == zenoh.SampleKind.PUT else None)
        mon.liveliness_token(keys.uav_mock(M, 2))  # not the monitor's to hold
        br.liveliness_token(keys.uav_alive(M, 1))  # an agent's: not the bridge's
        br.liveliness_token(keys.uav_mock(M, 1))  # its own, declared last
        assert wait_until(lambda: keys.uav_mock(M, 1) in seen)
        time.sleep(0.3)
        assert seen == [keys.uav_mock(M, 1)]
        # what a second bridge's query finds (another client: a session also answers from its own tokens)
        assert live_tokens(u3.session, keys.uav_all(M, "mock")) == [keys.uav_mock(M, 1)]


def test_client_without_certificate_cannot_connect(bundles):
    ours, _ = bundles
    no_cert = TlsFiles(ours.ca_cert)
    with router(ours) as (_, ep):
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            zenoh.open(client_config([ep], tls=no_cert))
        with pytest.raises(zenoh.ZError, match="Unable to connect"):  # plain TCP to the TLS port
            zenoh.open(client_config([ep.replace("tls/", "tcp/")]))
    # Control: the same client connects once the router stops demanding a certificate.
    with router(ours, acl=False, mtls=False) as (_, ep), client(ep, no_cert) as c:
        assert len(c.session.info.routers_zid()) == 1


def test_certificate_from_another_ca_cannot_connect(bundles):
    ours, other = bundles
    foreign = other.identity(1)  # CN uav-1, but signed by another mission's CA
    with router(ours) as (gs, ep):
        gs_in = Inbox()
        gs.subscriber(keys.mission_all(M), gs_in)
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            zenoh.open(client_config([ep], tls=TlsFiles(ours.ca_cert, foreign.certificate, foreign.private_key,
                                                        enable_mtls=True)))
        with pytest.raises(zenoh.ZError, match="Unable to connect"):  # and trusting the other CA
            zenoh.open(client_config([ep], tls=other.client_tls(1)))
        with client(ep, ours.client_tls(1)) as genuine:  # control: our own uav-1 gets in
            assert len(genuine.session.info.routers_zid()) == 1
        assert gs_in.snapshot() == []


# --------------------------------------------------------------------------- ACL


@pytest.mark.parametrize("acl", [True, False], ids=["acl", "no-acl-control"])
def test_spoofed_state_is_rejected_genuine_and_own_get_through(bundles, acl):
    ours, _ = bundles
    with ExitStack() as stack:
        gs, ep = stack.enter_context(router(ours, acl=acl))
        u1, u2, u3 = (stack.enter_context(client(ep, ours.client_tls(v))) for v in (1, 2, 3))
        gs_in, u3_in = Inbox(), Inbox()
        gs.subscriber(keys.uav_all(M, "state"), gs_in)
        u3.subscriber(keys.uav_all(M, "state"), u3_in)
        genuine, spoof, own = state(1, 0.5), state(1, 1.9), state(2, 1.5)
        k1, k2 = keys.uav_state(M, 1), keys.uav_state(M, 2)

        def publish():
            u2.session.put(k1, spoof)  # uav-2 pretends to be uav-1
            u2.session.put(k2, own)
            u1.session.put(k1, genuine)

        def all_in(box):
            return box.has(k1, genuine) and box.has(k2, own)

        assert wait_until(lambda: all_in(gs_in) and all_in(u3_in), every=publish)
        for _ in range(5):
            publish()
        time.sleep(0.3)
        if acl:
            # Each spoof was sent on uav-2's link before its own state, which did arrive.
            assert gs_in.payloads(k1) == {genuine}
            assert u3_in.payloads(k1) == {genuine}
            assert gs_in.payloads(k2) == u3_in.payloads(k2) == {own}
        else:  # without the ACL the very same spoof reaches everyone: the check above can fail
            assert spoof in gs_in.payloads(k1) and spoof in u3_in.payloads(k1)


def test_fake_sensor_reading_is_rejected_and_changes_nothing(bundles):
    ours, _ = bundles
    ks = keys.sensor(M, 5)
    with router(ours) as (gs, ep), client(ep, ours.client_tls(2)) as u2, client(ep, ours.client_tls(3)) as u3:
        u3_in, gs_in = Inbox(), Inbox()
        u3.subscriber(keys.sensor_all(M), u3_in)
        gs.subscriber(keys.sensor_all(M), gs_in)
        sent: list[bytes] = []

        def genuine():
            sent.append(reading(5, 0.125, len(sent)))
            gs.session.put(ks, sent[-1])

        assert wait_until(lambda: bool(u3_in.snapshot()), every=genuine)
        for _ in range(5):
            genuine()
        assert wait_until(lambda: u3_in.payloads(ks) >= set(sent[-5:]))
        before_u3, before_gs = u3_in.snapshot(), gs_in.snapshot()
        fakes = [reading(5, 1e6, 10_000 + k) for k in range(5)]
        for f in fakes:
            u2.session.put(ks, f)
            u2.session.put(keys.uav_state(M, 2), state(2, 1.5))  # allowed, sent after each fake
        time.sleep(0.5)
        assert u3_in.snapshot() == before_u3
        assert gs_in.snapshot() == before_gs
        assert all(wire.decode(p).value == 0.125 for _, p in u3_in.snapshot())


def test_roles_write_only_what_the_acl_grants(bundles):
    """sim-bridge: truth and mock_ready of the mock vehicles only; monitor: nothing; a vehicle: its own prefix, its events
    included, but not the ground station's events; ground-station cert: anything."""
    ours, _ = bundles
    p = keys.mission_prefix(M)
    attempts = [  # (identity, key, allowed)
        ("sim-bridge", keys.uav_truth(M, 1), True),
        ("sim-bridge", keys.mock_ready(M, 3), True),
        ("sim-bridge", keys.ready(M, 3), False),  # an agent's start-up stages: not the bridge's to put
        ("sim-bridge", keys.uav_state(M, 1), False),
        ("sim-bridge", keys.uav_truth(M, 2), False),  # vehicle 2 is real: no truth, no Ready of it
        ("sim-bridge", keys.mock_ready(M, 2), False),
        ("sim-bridge", keys.clock(M), False),
        ("monitor", keys.events(M), False),
        ("monitor", keys.uav_status(M, 1), False),
        ("monitor", keys.command(M), False),
        ("uav-3", keys.events(M), False),
        ("uav-3", keys.uav_event(M, 3), True),
        ("uav-3", keys.uav_event(M, 4), False),
        ("uav-3", keys.uav_status(M, 3), True),
        ("uav-3", keys.command(M), False),
        ("uav-3", keys.clock(M), False),
        ("uav-3", keys.uav_truth(M, 1), False),
        ("ground-station", keys.clock(M), True),
        ("ground-station", keys.sensor(M, 0), True),
    ]
    with ExitStack() as stack:
        gs, ep = stack.enter_context(router(ours))
        sessions = {i: stack.enter_context(client(ep, ours.client_tls(i)))
                    for i in {a[0] for a in attempts}}
        gs_in, mon_in = Inbox(), Inbox()
        gs.subscriber(f"{p}/**", gs_in)
        sessions["monitor"].subscriber(f"{p}/**", mon_in)  # monitor may read everything

        def payload(ident, key):
            return f"{ident}->{key}".encode()

        def publish():
            for ident, key, _ in attempts:
                sessions[ident].session.put(key, payload(ident, key))

        allowed = [(k, payload(i, k)) for i, k, ok in attempts if ok]
        assert wait_until(lambda: all(gs_in.has(*a) and mon_in.has(*a) for a in allowed), every=publish)
        assert not gs_in.has(keys.events(M), payload("monitor", keys.events(M)))
        publish()
        time.sleep(0.5)
        for ident, key, ok in attempts:
            assert gs_in.has(key, payload(ident, key)) == ok, (ident, key)
            if ident != "monitor":  # a session always sees its own puts locally
                assert mon_in.has(key, payload(ident, key)) == ok, (ident, key)
