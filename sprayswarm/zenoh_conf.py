"""Zenoh session configs and deliberate session lifetimes.

Since Zenoh 1.9 a router no longer relays between peers, so the mission shape
is: one **router** (hosted by the ground station, see ``ground_station.router``)
and every agent / ground-station process a **client** of it. Builders here
always use explicit endpoints and turn multicast scouting off unless asked, so
nothing binds or scouts beyond what the mission names.

The TLS and access-control hooks only place what they are given under
``transport/link/tls`` and ``access_control``; generating certificates and ACL
rules is someone else's job.
"""

from __future__ import annotations

import ipaddress
import json
import logging
import re
import os
import socket
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

import zenoh

__all__ = [
    "PROTOCOLS",
    "TlsFiles",
    "validate_endpoint",
    "router_config",
    "client_config",
    "peer_config",
    "Owner",
    "SessionScope",
    "open_session",
    "free_tcp_port",
    "zerror_text",
    "dial_endpoints",
    "endpoint_host",
    "WILDCARD_HOSTS",
    "live_tokens",
    "tokens_still_held",
    "TOKEN_GRACE_S",
    "lease_ms",
    "token_grace_s",
    "ZENOH_LEASE_S",
]

log = logging.getLogger(__name__)

PROTOCOLS = ("tcp", "tls", "udp", "quic")
_HOSTNAME = re.compile(r"(?=.{1,253}$)[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?(?:\.[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*")


@dataclass(frozen=True)
class TlsFiles:
    """PEM files for a TLS (``tls/...``) link.

    ``root_ca_certificate`` verifies the other side. ``certificate`` and
    ``private_key`` are this side's own pair: a router's listen pair, a
    client's connect pair (needed for mTLS). ``enable_mtls`` makes a router
    demand client certificates.
    """

    root_ca_certificate: Path | str
    certificate: Path | str | None = None
    private_key: Path | str | None = None
    enable_mtls: bool = False
    verify_name_on_connect: bool = True

    def _checked(self, role: str) -> dict[str, str]:
        out: dict[str, str] = {}
        for name in ("root_ca_certificate", "certificate", "private_key"):
            value = getattr(self, name)
            if value is None:
                continue
            path = Path(value)
            if not path.is_file():
                raise ValueError(f"tls.{name}: expected an existing PEM file, got {str(path)!r}")
            out[name] = str(path)
        if (self.certificate is None) != (self.private_key is None):
            raise ValueError("tls: certificate and private_key must be given together")
        if role == "router" and self.certificate is None:
            raise ValueError("tls: a router needs certificate and private_key to listen on tls/")
        if role == "client" and self.enable_mtls and self.certificate is None:
            raise ValueError("tls: mTLS needs the client's certificate and private_key")
        return out

    def to_json(self, *, listen: bool, connect: bool, role: str) -> dict[str, Any]:
        """The ``transport/link/tls`` object for this side."""
        files = self._checked(role)
        tls: dict[str, Any] = {"root_ca_certificate": files["root_ca_certificate"]}
        if "certificate" in files:
            if listen:
                tls["listen_certificate"] = files["certificate"]
                tls["listen_private_key"] = files["private_key"]
            if connect:
                tls["connect_certificate"] = files["certificate"]
                tls["connect_private_key"] = files["private_key"]
        tls["enable_mtls"] = bool(self.enable_mtls)
        tls["verify_name_on_connect"] = bool(self.verify_name_on_connect)
        return tls


def validate_endpoint(endpoint: object, *, allow_port_zero: bool = False) -> str:
    """Return ``endpoint`` if it is ``PROTO/HOST:PORT`` (PROTO in :data:`PROTOCOLS`).

    HOST is an IPv4 address, ``[IPv6]`` or a hostname; PORT 1..65535 (0 too
    with ``allow_port_zero``, for an OS-chosen listen port). Zenoh's ``?metadata``
    and ``#config`` suffixes are passed through. Raises ``ValueError``.
    """
    if not isinstance(endpoint, str):
        raise ValueError(f"endpoint: expected a str like 'tcp/127.0.0.1:7447', got {endpoint!r}")
    proto, sep, rest = endpoint.partition("/")
    if not sep or proto not in PROTOCOLS:
        raise ValueError(
            f"endpoint {endpoint!r}: expected PROTO/HOST:PORT with PROTO one of {list(PROTOCOLS)}"
        )
    addr = re.split(r"[?#]", rest, maxsplit=1)[0]
    host, colon, port_text = addr.rpartition(":")
    if not colon or not host:
        raise ValueError(f"endpoint {endpoint!r}: expected PROTO/HOST:PORT, missing ':PORT'")
    if not port_text.isdigit() or not (0 if allow_port_zero else 1) <= int(port_text) <= 65535:
        lo = 0 if allow_port_zero else 1
        raise ValueError(f"endpoint {endpoint!r}: expected a port in {lo}..65535, got {port_text!r}")
    if host.startswith("["):
        if not host.endswith("]"):
            raise ValueError(f"endpoint {endpoint!r}: unterminated '[IPv6]' host")
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError:
            raise ValueError(f"endpoint {endpoint!r}: {host!r} is not an IPv6 address") from None
    elif not _is_ipv4(host) and not _HOSTNAME.fullmatch(host):
        raise ValueError(f"endpoint {endpoint!r}: expected an IPv4 address, [IPv6] or hostname, got {host!r}")
    return endpoint


WILDCARD_HOSTS = ("0.0.0.0", "[::]", "::")
"""Listen hosts that bind every interface: an address to listen on, never one to dial."""


def endpoint_host(endpoint: str) -> str:
    """The HOST of ``PROTO/HOST:PORT`` (``[v6]`` kept bracketed)."""
    addr = re.split(r"[?#]", endpoint.partition("/")[2], maxsplit=1)[0]
    return addr.rpartition(":")[0]


def dial_endpoints(listen: Iterable[str]) -> list[str]:
    """The endpoints a process on the router's own machine dials to reach a router that listens
    on ``listen``: a wildcard host (``0.0.0.0``, ``[::]``) becomes loopback (``127.0.0.1``,
    ``[::1]``); any other endpoint is kept as it is."""
    out = []
    for ep in listen:
        host = endpoint_host(ep)
        if host in WILDCARD_HOSTS:
            proto, _, rest = ep.partition("/")
            ep = f"{proto}/{'127.0.0.1' if host == '0.0.0.0' else '[::1]'}{rest[len(host):]}"
        out.append(ep)
    return out


def _is_ipv4(host: str) -> bool:
    try:
        ipaddress.IPv4Address(host)
        return True
    except ValueError:
        return False


def _endpoints(values: Sequence[str] | str | None, what: str, *, allow_port_zero: bool) -> list[str]:
    if values is None:
        return []
    if isinstance(values, str):
        raise ValueError(f"{what}: expected a list of endpoints, got the str {values!r}")
    return [validate_endpoint(v, allow_port_zero=allow_port_zero) for v in values]


def _build(
    mode: str,
    *,
    listen: list[str],
    connect: list[str],
    tls: TlsFiles | None,
    acl: Mapping[str, Any] | None,
    lease_ms: int | None,
    multicast: bool,
    gossip: bool | None,
    connect_timeout_ms: int | None,
    extra: Mapping[str, Any] | None,
) -> zenoh.Config:
    uses_tls = any(e.startswith(("tls/", "quic/")) for e in listen + connect)
    if uses_tls and tls is None:  # QUIC is TLS too: without the files Zenoh failed later, naming no option
        raise ValueError("tls: tls/ and quic/ endpoints need tls=TlsFiles(...)")
    conf: dict[str, Any] = {
        "mode": mode,
        "scouting": {"multicast": {"enabled": bool(multicast)}},
    }
    if gossip is not None:
        conf["scouting"]["gossip"] = {"enabled": bool(gossip)}
    if mode != "client" and not connect and not multicast:
        # a router or peer's open waits scouting/delay (500 ms by default) for the peers it
        # scouts for or connects to; with neither, there is nothing to wait for
        conf["scouting"]["delay"] = 0
    # Always set listen: the router/peer defaults bind every interface.
    conf["listen"] = {"endpoints": listen}
    if connect:
        conf["connect"] = {"endpoints": connect}
    if connect_timeout_ms is not None:
        if isinstance(connect_timeout_ms, bool) or not isinstance(connect_timeout_ms, int) or connect_timeout_ms < -1:
            raise ValueError(f"connect_timeout_ms: expected an int >= -1 (-1 = forever), got {connect_timeout_ms!r}")
        conf.setdefault("connect", {})["timeout_ms"] = connect_timeout_ms
    if lease_ms is not None:
        if isinstance(lease_ms, bool) or not isinstance(lease_ms, int) or lease_ms < 100:
            raise ValueError(f"lease_ms: expected an int >= 100 (milliseconds), got {lease_ms!r}")
        conf["transport"] = {"link": {"tx": {"lease": lease_ms}}}
    if tls is not None:
        if not isinstance(tls, TlsFiles):
            raise ValueError(f"tls: expected TlsFiles or None, got {type(tls).__name__}")
        conf.setdefault("transport", {}).setdefault("link", {})["tls"] = tls.to_json(
            listen=bool(listen), connect=bool(connect), role=mode
        )
    if acl is not None:
        if not isinstance(acl, Mapping):
            raise ValueError(f"acl: expected a mapping (the access_control object), got {type(acl).__name__}")
        conf["access_control"] = dict(acl)
    try:
        config = zenoh.Config.from_json5(json.dumps(conf))
    except zenoh.ZError as err:
        raise ValueError(f"zenoh config ({mode}): {zerror_text(err)}") from None
    for key, value in (extra or {}).items():
        try:
            config.insert_json5(key, json.dumps(value))
        except zenoh.ZError as err:
            raise ValueError(f"zenoh config key {key!r}: {zerror_text(err)}") from None
    return config


def zerror_text(err: Exception) -> str:
    """First line of a ZError without its Rust source location."""
    lines = str(err).splitlines() or [""]
    return re.sub(r"\s+at \S+\.rs:\d+\.?", "", lines[0])


def router_config(
    listen: Sequence[str],
    *,
    connect: Sequence[str] | None = None,
    tls: TlsFiles | None = None,
    acl: Mapping[str, Any] | None = None,
    lease_ms: int | None = None,
    multicast: bool = False,
    extra: Mapping[str, Any] | None = None,
) -> zenoh.Config:
    """Router listening on ``listen`` (at least one endpoint, explicit port);
    ``connect`` chains it to other routers. ``lease_ms`` is
    ``transport/link/tx/lease``; ``extra`` maps config paths to JSON values."""
    eps = _endpoints(listen, "listen", allow_port_zero=False)
    if not eps:
        raise ValueError("listen: a router needs at least one endpoint, e.g. ['tcp/127.0.0.1:7447']")
    return _build(
        "router",
        listen=eps,
        connect=_endpoints(connect, "connect", allow_port_zero=False),
        tls=tls,
        acl=acl,
        lease_ms=lease_ms,
        multicast=multicast,
        gossip=None,
        connect_timeout_ms=None,
        extra=extra,
    )


def client_config(
    connect: Sequence[str],
    *,
    tls: TlsFiles | None = None,
    lease_ms: int | None = None,
    connect_timeout_ms: int | None = None,
    multicast: bool = False,
    extra: Mapping[str, Any] | None = None,
) -> zenoh.Config:
    """Client of the router(s) at ``connect`` (at least one). Opening fails at once
    when no router answers, unless ``connect_timeout_ms`` (-1 = wait forever) is set."""
    eps = _endpoints(connect, "connect", allow_port_zero=False)
    if not eps:
        raise ValueError("connect: a client needs at least one router endpoint")
    return _build(
        "client",
        listen=[],
        connect=eps,
        tls=tls,
        acl=None,
        lease_ms=lease_ms,
        multicast=multicast,
        gossip=None,
        connect_timeout_ms=connect_timeout_ms,
        extra=extra,
    )


def peer_config(
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    *,
    tls: TlsFiles | None = None,
    lease_ms: int | None = None,
    gossip: bool = True,
    multicast: bool = False,
    extra: Mapping[str, Any] | None = None,
) -> zenoh.Config:
    """Peer listening on ``listen`` (port 0 = OS-chosen) and connecting to ``connect``.
    Peers only exchange data through a router when gossip scouting is on."""
    return _build(
        "peer",
        listen=_endpoints(listen, "listen", allow_port_zero=True),
        connect=_endpoints(connect, "connect", allow_port_zero=False),
        tls=tls,
        acl=None,
        lease_ms=lease_ms,
        multicast=multicast,
        gossip=gossip,
        connect_timeout_ms=None,
        extra=extra,
    )


if os.environ.get("RUST_LOG"):
    # Zenoh's own log (session open/close, lease expiry, link errors) on stderr, as RUST_LOG says
    zenoh.init_log_from_env_or("error")


LOSSLESS: dict[str, Any] = {"congestion_control": zenoh.CongestionControl.BLOCK}
"""Publisher options for samples that must not be dropped: a lockstep tick waits for every one
of them, and an abort must arrive. Zenoh's default for ``put`` is DROP: when a link's transmit
queue stays full for ``wait_before_drop`` (1 ms), as when a CPU-starved client reads late,
the sample is dropped silently, and a lockstep run stalls on it. BLOCK waits for room (the
link is closed after ``wait_before_close``, 5 s, if the peer never reads)."""


class Owner:
    """Entities declared through something, undeclared by it: one at a time
    (:meth:`release`) or all at once, newest first (:meth:`undeclare_all`); thread-safe."""

    def __init__(self) -> None:
        self._owned: list[tuple[Any, Callable[[], Any]]] = []
        self._lock = threading.Lock()
        self._closed = False

    def own(self, entity: Any, undeclare: Callable[[], Any] | None = None) -> Any:
        """Register ``entity`` (undone by ``undeclare``; by default its ``undeclare()``, or its
        ``close()`` for an object that has no ``undeclare``, e.g. a dashboard); returns it."""
        undo = undeclare or getattr(entity, "undeclare", None) or entity.close
        with self._lock:
            if self._closed:
                raise RuntimeError(f"{type(self).__name__} is closed")
            self._owned.append((entity, undo))
        return entity

    def release(self, entity: Any) -> None:
        """Undeclare one owned entity now."""
        with self._lock:
            item = next((it for it in self._owned if it[0] is entity), None)
            self._owned = [it for it in self._owned if it[0] is not entity]
        (item[1] if item is not None else getattr(entity, "undeclare", None) or entity.close)()

    @property
    def closed(self) -> bool:
        return self._closed

    def undeclare_all(self) -> bool:
        """Undeclare every owned entity, newest first; False if that was done already."""
        with self._lock:
            if self._closed:
                return False
            self._closed = True
            owned, self._owned = self._owned[::-1], []
        for entity, undeclare in owned:
            try:
                undeclare()
            except Exception as err:  # already undeclared, or session gone
                log.debug("undeclare %r failed: %s", entity, err)
        return True


class SessionScope(Owner):
    """A ``zenoh.Session`` plus the entities declared through it.

    :meth:`close` undeclares owned entities in reverse order, then closes the
    session; idempotent and thread-safe. Never call it from a Zenoh callback.
    """

    def __init__(self, session: zenoh.Session) -> None:
        super().__init__()
        self.session = session

    def subscriber(self, key: str, handler: Callable[[zenoh.Sample], Any], **kw: Any) -> zenoh.Subscriber:
        """A subscriber whose callback runs directly on Zenoh's receive task.

        zenoh-python otherwise gives every callback its own Python thread ("indirect"); with
        hundreds of sensor subscriptions that is hundreds of threads fighting for the GIL.
        Callbacks here only decode and store, so running them inline is the cheap choice."""
        if callable(handler) and not isinstance(handler, zenoh.handlers.Callback):
            handler = zenoh.handlers.Callback(handler, indirect=False)
        return self.own(self.session.declare_subscriber(key, handler, **kw))

    def publisher(self, key: str, *, remote_only: bool = False, lossless: bool = False, **kw: Any) -> zenoh.Publisher:
        """A publisher; ``remote_only`` keeps its samples from this session's own subscribers
        (a local match would run that callback inside ``put``, on the publishing thread).
        ``lossless``: see :data:`LOSSLESS`."""
        if remote_only:
            kw["allowed_destination"] = zenoh.Locality.REMOTE
        if lossless:
            kw.update(LOSSLESS)
        return self.own(self.session.declare_publisher(key, **kw))

    def queryable(self, key: str, handler: Callable[[zenoh.Query], Any], **kw: Any) -> zenoh.Queryable:
        return self.own(self.session.declare_queryable(key, handler, **kw))

    def liveliness_token(self, key: str) -> zenoh.LivelinessToken:
        return self.own(self.session.liveliness().declare_token(key))

    def live_tokens(self, key: str, timeout_s: float = 1.0) -> list[str]:
        """:func:`live_tokens` on this session."""
        return live_tokens(self.session, key, timeout_s)

    def liveliness_subscriber(
        self, key: str, handler: Callable[[zenoh.Sample], Any], *, history: bool = True
    ) -> zenoh.Subscriber:
        return self.own(self.session.liveliness().declare_subscriber(key, handler, history=history))

    def close(self) -> None:
        if self.undeclare_all():
            self.session.close()

    def __enter__(self) -> "SessionScope":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@contextmanager
def open_session(config: zenoh.Config) -> Iterator[SessionScope]:
    """Open a session and close it deliberately (entities first, then the session)."""
    scope = SessionScope(zenoh.open(config))
    try:
        yield scope
    finally:
        scope.close()


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free on ``host`` a moment ago (for tests)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def live_tokens(session: zenoh.Session, key: str, timeout_s: float = 1.0) -> list[str]:
    """The keys of the liveliness tokens alive on ``key`` (a key expression), as the router
    knows them now (a liveliness query; none where the ACL forbids it)."""
    return [str(r.ok.key_expr) for r in session.liveliness().get(key, timeout=timeout_s) if r.ok is not None]


ZENOH_LEASE_S = 10.0
"""Zenoh's link lease (``transport/link/tx/lease``, its default and ``run.zenoh_lease_s``'s): a
session whose peer vanished without closing (a cut radio link, a companion computer that lost
power) is dropped, and its liveliness tokens with it, only this long after it last spoke. The
router applies to a session the lease that session was opened with (measured: a client with
a 1 s lease, SIGSTOPped, lost its token 0.76 s later whatever the router's lease; one with
the default, 9 s later under a router with a 1 s lease)."""


def lease_ms(lease_s: float | None) -> int | None:
    """``run.zenoh_lease_s`` as the config's ``lease_ms`` (None: Zenoh's default)."""
    return None if lease_s is None else int(round(float(lease_s) * 1000.0))


def token_grace_s(lease_s: float = ZENOH_LEASE_S) -> float:
    """How long a live token found at start-up may take to go (:data:`TOKEN_GRACE_S` for a
    mission whose processes hold the lease ``lease_s``)."""
    return float(lease_s) + 2.0


TOKEN_GRACE_S = token_grace_s()
"""How long a live token found at start-up may take to go before :func:`tokens_still_held`
counts it as held: longer than the lease, so that the token of an agent whose link died
silently (its restart on a rebooted companion computer, the network back) is not taken for a
running one. It was 3 s: such a restart was refused as a second agent, with exit code 2, which
systemd does not restart on. A killed process's token goes within milliseconds (a closed link)."""


def tokens_still_held(query: Callable[[], list[str]], grace_s: float = TOKEN_GRACE_S, clock: Callable[[], float] = time.monotonic,
                      sleep: Callable[[float], None] = time.sleep) -> list[str]:
    """Ask ``query()`` (the live tokens of interest) until it finds none, for ``grace_s`` at
    most; returns those still held then (empty: none is). A process killed just before its
    restart loses its tokens within milliseconds on a closed link (the router sees the TCP
    close), so a token still there after a few seconds belongs to a process that is running:
    another agent of one vehicle, another bridge serving one mock."""
    deadline = clock() + grace_s
    while True:
        held = query()
        if not held or clock() >= deadline:
            return held
        sleep(0.2)
