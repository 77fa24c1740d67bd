"""The mission's Zenoh router, hosted in Python (no zenohd needed).

Agents and the ground station are clients of this router (since Zenoh 1.9 a
router no longer relays between peers). Run it alone with::

    python -m ground_station router --listen tcp/127.0.0.1:7447 [--connect tcp/GS:7447]

(or ``python -m ground_station.router``). With ``--connect`` it is an agent host's own
router, linked to the ground station's upstream one: the host's agents and mocks are its
clients, and only one link crosses the network between the hosts.

It prints ``router listening on <endpoint>`` per endpoint and runs until
SIGINT or SIGTERM, then closes its session and exits 0.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import zenoh

from sprayswarm.zenoh_conf import SessionScope, TlsFiles, router_config, zerror_text

__all__ = ["Router", "main"]

log = logging.getLogger("ground_station.router" if __name__ == "__main__" else __name__)


class Router:
    """Context manager holding a ``router``-mode Zenoh session open.

    ``listen_endpoints`` need explicit ports (clients must know where to
    connect). ``connect_endpoints`` chains this router to others.
    """

    def __init__(
        self,
        listen_endpoints: Sequence[str],
        tls: TlsFiles | None = None,
        acl: Mapping[str, Any] | None = None,
        *,
        connect_endpoints: Sequence[str] | None = None,
        lease_ms: int | None = None,
    ) -> None:
        self.listen_endpoints = list(listen_endpoints)
        self.connect_endpoints = list(connect_endpoints or [])
        self._config = router_config(
            self.listen_endpoints, connect=self.connect_endpoints, tls=tls, acl=acl, lease_ms=lease_ms
        )
        self._scope: SessionScope | None = None

    def open(self) -> "Router":
        if self._scope is not None:
            raise RuntimeError("router already open")
        self._scope = SessionScope(zenoh.open(self._config))
        log.info("router %s listening on %s", self.zid, ", ".join(self.listen_endpoints))
        return self

    @property
    def scope(self) -> SessionScope:
        if self._scope is None:
            raise RuntimeError("router is not open")
        return self._scope

    @property
    def session(self) -> zenoh.Session:
        return self.scope.session

    @property
    def zid(self) -> str:
        return str(self.scope.session.info.zid())

    @property
    def is_open(self) -> bool:
        return self._scope is not None and not self._scope.closed

    def close(self) -> None:
        if self._scope is not None:
            self._scope.close()
            log.info("router closed")

    def __enter__(self) -> "Router":
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()


UPSTREAM_WARN_S = 5.0
"""A router with ``--connect`` that has reached no other router this long after it opened says so."""


class UpstreamWatch:
    """Says when a router with ``--connect`` reaches, or loses, the routers it links to (Zenoh keeps
    trying an unreachable upstream in silence: a mistyped address looked like a working router)."""

    def __init__(self, router: Router, upstream: Sequence[str], clock=time.monotonic):
        self.router, self.upstream, self.clock = router, list(upstream), clock
        self.t0 = clock()
        self.linked: set[str] = set()
        self.warned = False

    def check(self) -> None:
        if not self.upstream:
            return
        now = {str(z) for z in self.router.session.info.routers_zid()}
        for z in sorted(now - self.linked):
            print(f"router: linked to router {z} (upstream: {', '.join(self.upstream)})", flush=True)
        for z in sorted(self.linked - now):
            print(f"router: warning: lost the link to router {z}; Zenoh keeps trying", file=sys.stderr, flush=True)
        self.linked = now
        if not now and not self.warned and self.clock() - self.t0 >= UPSTREAM_WARN_S:
            self.warned = True
            print(f"router: warning: upstream {', '.join(self.upstream)} not reached after {UPSTREAM_WARN_S:g} s; "
                  "Zenoh keeps trying", file=sys.stderr, flush=True)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m ground_station.router", description=__doc__.splitlines()[0])
    add_arguments(p)
    return p


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The router's options (shared by ``python -m ground_station router``)."""
    p.add_argument("--listen", action="append", required=True, metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="an upstream router to connect to, e.g. the ground station's (repeatable)")
    p.add_argument("--lease-ms", type=int, default=None, help="transport lease in milliseconds")
    p.add_argument("--tls-root-ca", type=Path, help="root CA certificate (PEM) for tls/ endpoints")
    p.add_argument("--tls-cert", type=Path, help="router certificate (PEM)")
    p.add_argument("--tls-key", type=Path, help="router private key (PEM)")
    p.add_argument("--mtls", action="store_true", help="require client certificates")
    p.add_argument("--acl", type=Path, help="JSON file holding the access_control object")
    p.add_argument("--log-level", default="INFO")


def main(argv: Sequence[str] | None = None) -> int:
    return serve(_parser().parse_args(argv))


def serve(args: argparse.Namespace) -> int:
    """Run the router of ``args`` (see :func:`add_arguments`) until SIGINT/SIGTERM."""
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    tls = None
    if args.tls_root_ca is not None:
        tls = TlsFiles(args.tls_root_ca, args.tls_cert, args.tls_key, enable_mtls=args.mtls)
    acl = None
    try:
        if args.acl is not None:
            try:
                acl = json.loads(args.acl.read_text())
            except (ValueError, OSError) as err:  # named: a bare "Expecting value" or "[Errno 2]" said not what
                why = f"invalid JSON: {err}" if isinstance(err, ValueError) else err.strerror or err
                raise ValueError(f"--acl {args.acl}: {why}") from None
        router = Router(args.listen, tls, acl, connect_endpoints=args.connect, lease_ms=args.lease_ms)
    except (ValueError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2

    stop = threading.Event()

    def _on_signal(signum: int, _frame: object) -> None:
        log.info("received %s, stopping", signal.Signals(signum).name)
        stop.set()

    previous = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            router.open()
        except zenoh.ZError as err:
            print(f"error: cannot open router: {zerror_text(err)}", file=sys.stderr)
            return 1
        try:
            for ep in router.listen_endpoints:
                print(f"router listening on {ep}", flush=True)
            watch = UpstreamWatch(router, args.connect)
            while not stop.wait(0.2):
                watch.check()
        finally:
            router.close()
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    print("router stopped", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
