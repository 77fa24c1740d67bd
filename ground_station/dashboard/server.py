"""The dashboard shell: a stdlib HTTP server plus, live, a Zenoh client session.

Endpoints (all ``GET``):

- ``/`` , ``/app.js``, ``/style.css``: the page (hand-written JS + Canvas, no CDN);
- ``/api/mission``: domain, geo origin, vehicles, sensor positions (static);
- ``/api/state``: the current :meth:`DashboardState.snapshot`, polled by the page at ~5 Hz;
- ``/api/health``: ``{"ok": true}``.

Live, :class:`DashboardServer` opens a Zenoh **client** session to the mission router,
subscribes to ``sprayswarm/<mission>/**`` and to the liveliness of ``…/uav/*/alive``, and
folds every sample into its :class:`DashboardState` under a lock. Replay feeds the same
state from a run directory (:mod:`ground_station.dashboard.replay`).
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Callable, Sequence
from urllib.parse import urlsplit

from sprayswarm import keys
from sprayswarm.config import Mission

from .state import DashboardState

__all__ = ["DashboardServer", "start_dashboard", "cmd_monitor", "cmd_replay", "add_parsers", "STATIC_DIR"]

log = logging.getLogger(__name__)

STATIC_DIR = Path(__file__).resolve().parent / "static"
_STATIC = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/index.html": ("index.html", "text/html; charset=utf-8"),
    "/app.js": ("app.js", "text/javascript; charset=utf-8"),
    "/style.css": ("style.css", "text/css; charset=utf-8"),
}


IDLE_TIMEOUT_S = 10.0
"""A connection that sends no request (or reads no answer) this long is closed: without one, each
idle client kept a thread for ever (501 idle sockets, 506 threads, none ever closed)."""
MAX_CONNECTIONS = 64
"""Connections served at once; one more gets 503 at once (the page polls about five times a
second, one connection a request)."""


class _Server(ThreadingHTTPServer):
    """A thread a connection, at most ``max_connections`` at once."""

    daemon_threads = True

    def __init__(self, address, handler, max_connections: int = MAX_CONNECTIONS):
        self._slots = threading.BoundedSemaphore(max_connections)
        super().__init__(address, handler)

    def process_request(self, request, client_address) -> None:
        if not self._slots.acquire(blocking=False):
            try:
                request.sendall(b"HTTP/1.0 503 Service Unavailable\r\nContent-Length: 0\r\nConnection: close\r\n\r\n")
            except OSError:
                pass
            self.shutdown_request(request)
            return
        try:
            super().process_request(request, client_address)
        except BaseException:
            self._slots.release()
            raise

    def process_request_thread(self, request, client_address) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            self._slots.release()


class _Handler(BaseHTTPRequestHandler):
    server_version = "sprayswarm-dashboard/1"
    dashboard: "DashboardServer"  # set on the per-server subclass
    _head = False  # a HEAD request: the GET's status and headers, no body

    def log_message(self, fmt: str, *args: object) -> None:  # route to logging, not stderr
        log.debug("http %s: " + fmt, self.address_string(), *args)

    def _send(self, code: int, body: bytes, ctype: str) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        if code == 405:
            self.send_header("Allow", "GET, HEAD")
        self.end_headers()
        if not self._head:
            self.wfile.write(body)

    def _json(self, obj: object, code: int = 200) -> None:
        self._send(code, json.dumps(obj, allow_nan=False, separators=(",", ":")).encode(), "application/json")

    def do_HEAD(self) -> None:  # noqa: N802 - a monitor's or a proxy's health check (it was 501)
        self._head = True
        self.do_GET()

    def _not_allowed(self) -> None:  # (http.server's own answer to a method it lacks is 501)
        self._json({"error": f"method {self.command} not allowed: the dashboard is read-only (GET, HEAD)"}, 405)

    do_POST = do_PUT = do_DELETE = do_PATCH = _not_allowed  # noqa: N815

    def do_GET(self) -> None:  # noqa: N802 (http.server API)
        path = urlsplit(self.path).path
        d = self.dashboard
        try:
            if path == "/api/state":
                self._json(d.snapshot())
            elif path == "/api/mission":
                self._json(d.mission_info)
            elif path == "/api/health":
                self._json({"ok": True})
            elif path in _STATIC:
                name, ctype = _STATIC[path]
                self._send(200, (STATIC_DIR / name).read_bytes(), ctype)
            else:
                self._json({"error": f"no such path {path!r}"}, 404)
        except (BrokenPipeError, ConnectionResetError):
            pass
        except Exception as err:  # one bad request never stops the dashboard
            log.exception("GET %s failed", path)
            try:
                self._json({"error": f"{type(err).__name__}: {err}"}, 500)
            except OSError:
                pass


class DashboardServer:
    """Serve the dashboard of ``mission`` over HTTP on ``http_host:http_port`` (0 = free port).

    With ``router_endpoints`` (e.g. ``["tcp/127.0.0.1:7447"]``) it is live: a Zenoh client of
    the router feeds :attr:`state`. With ``None`` nothing is subscribed; a replay source
    feeds :attr:`state` under :attr:`lock`. ``clock`` gives ``now_s`` for link ages
    (``time.monotonic`` live, mission time in replay). Use as a context manager, or call
    :meth:`start` / :meth:`close`.
    """

    def __init__(
        self,
        mission: Mission,
        router_endpoints: Sequence[str] | None,
        http_host: str = "127.0.0.1",
        http_port: int = 0,
        *,
        clock: Callable[[], float] = time.monotonic,
        state: DashboardState | None = None,
        connect_timeout_ms: int | None = 5000,
        tls=None,
        idle_timeout_s: float = IDLE_TIMEOUT_S,
        max_connections: int = MAX_CONNECTIONS,
    ) -> None:
        self._tls = tls
        self.idle_timeout_s = idle_timeout_s
        self.max_connections = max_connections
        if isinstance(http_port, bool) or not isinstance(http_port, int) or not 0 <= http_port <= 65535:
            raise ValueError(f"http_port: expected an int in 0..65535, got {http_port!r}")
        if router_endpoints is not None and isinstance(router_endpoints, str):
            raise ValueError(f"router_endpoints: expected a list of endpoints, got the str {router_endpoints!r}")
        self.mission = mission
        self.router_endpoints = list(router_endpoints) if router_endpoints is not None else None
        self.http_host = http_host
        self.http_port = http_port
        self.clock = clock
        self.state = state if state is not None else DashboardState(
            mission, source="live" if router_endpoints is not None else "replay")
        self.lock = threading.Lock()
        self.mission_info = self.state.mission_info()
        self._connect_timeout_ms = connect_timeout_ms
        self._httpd: ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None
        self._scope = None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "DashboardServer":
        if self._httpd is not None:
            raise RuntimeError("dashboard already started")
        if self.router_endpoints is not None:
            self._open_zenoh()
        handler = type("DashboardHandler", (_Handler,), {"dashboard": self, "timeout": self.idle_timeout_s})
        try:
            self._httpd = _Server((self.http_host, self.http_port), handler, self.max_connections)
        except OSError as e:  # a port in use, an address not of this host: named, in one line
            self._close_zenoh()
            raise OSError(e.errno, e.strerror, f"dashboard http://{self.http_host}:{self.http_port}") from None
        self._thread = threading.Thread(target=self._httpd.serve_forever, kwargs={"poll_interval": 0.1},
                                        name="dashboard-http", daemon=True)
        self._thread.start()
        log.info("dashboard serving %s", self.url)
        return self

    def _open_zenoh(self) -> None:
        from sprayswarm.zenoh_conf import SessionScope, client_config

        import zenoh

        conf = client_config(self.router_endpoints, connect_timeout_ms=self._connect_timeout_ms, tls=self._tls)
        self._scope = SessionScope(zenoh.open(conf))
        name = self.mission.name

        def on_sample(sample) -> None:
            now = self.clock()
            with self.lock:
                self.state.apply_sample(str(sample.key_expr), sample.payload.to_bytes(), now)

        def on_alive(sample) -> None:
            now = self.clock()
            alive = sample.kind == zenoh.SampleKind.PUT
            with self.lock:
                self.state.apply_liveliness(str(sample.key_expr), alive, now)

        self._scope.subscriber(keys.mission_all(name), on_sample)
        self._scope.liveliness_subscriber(keys.uav_all(name, "alive"), on_alive, history=True)

    def _close_zenoh(self) -> None:
        if self._scope is not None:
            self._scope.close()
            self._scope = None

    def close(self) -> None:
        """Stop the HTTP thread and close the Zenoh session; idempotent."""
        if self._httpd is not None:
            self._httpd.shutdown()
            self._httpd.server_close()
            self._httpd = None
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self._close_zenoh()

    def __enter__(self) -> "DashboardServer":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ views
    @property
    def port(self) -> int:
        if self._httpd is None:
            raise RuntimeError("dashboard is not started")
        return int(self._httpd.server_address[1])

    @property
    def url(self) -> str:
        host = self.http_host if self.http_host not in ("", "0.0.0.0") else "127.0.0.1"
        if ":" in host:
            host = f"[{host}]"
        return f"http://{host}:{self.port}/"

    def snapshot(self) -> dict:
        now = self.clock()
        with self.lock:
            return self.state.snapshot(now)


def start_dashboard(mission: Mission, router_endpoints: Sequence[str], port: int = 0,
                    host: str = "127.0.0.1", tls=None) -> DashboardServer:
    """Start a live dashboard on ``host:port`` (for ``run``); the caller closes it."""
    return DashboardServer(mission, router_endpoints, http_host=host, http_port=port, tls=tls).start()


# ---------------------------------------------------------------------- CLI
def _serve_until_signal(server: DashboardServer, stop: threading.Event | None = None,
                        tick: Callable[[], None] | None = None) -> int:
    stop = stop or threading.Event()

    def _on_signal(signum: int, _frame: object) -> None:
        log.info("received %s, stopping", signal.Signals(signum).name)
        stop.set()

    previous = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        print(f"dashboard: {server.url}", flush=True)
        while not stop.wait(0.2):
            if tick is not None:
                tick()
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        server.close()
    print("dashboard stopped", flush=True)
    return 0


def _load(config: Path, overrides: list[str] | None = None) -> Mission:
    from sprayswarm.config import load_mission

    return load_mission(config, overrides)


def cmd_monitor(args: argparse.Namespace) -> int:
    """``monitor CONFIG [--router EP]... [--http-port 8080] [--http-host H]``: live dashboard."""
    import zenoh

    from sprayswarm.zenoh_conf import dial_endpoints

    mission = _load(args.config, getattr(args, "set", None))
    # (a wildcard listen address is this machine's loopback: the monitor beside the ground station)
    router = list(args.router) if getattr(args, "router", None) else dial_endpoints(mission.run.router_listen)
    try:
        tls = None
        if getattr(args, "security", None):  # a secured mission: mTLS as the bundle's `monitor`
            from sprayswarm.security import load_bundle, tls_endpoints

            tls = load_bundle(args.security).client_tls("monitor")
            router = tls_endpoints(router)
        server = DashboardServer(mission, router, http_host=getattr(args, "http_host", "127.0.0.1"),
                                 http_port=int(getattr(args, "http_port", 8080)),
                                 connect_timeout_ms=int(getattr(args, "connect_timeout_ms", 10000)), tls=tls)
        server.start()
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except zenoh.ZError as err:
        from sprayswarm.zenoh_conf import zerror_text

        print(f"error: cannot reach the mission router {router}: {zerror_text(err)}", file=sys.stderr)
        return 1
    except OSError as err:
        print(f"error: {err.filename or 'dashboard'}: {err.strerror or err}", file=sys.stderr)
        return 1
    return _serve_until_signal(server)


def cmd_replay(args: argparse.Namespace) -> int:
    """``replay RUN_DIR [--config C] [--http-port 8080] [--speed 1] [--once]``: replay a run."""
    from .replay import ReplayError, ReplaySource

    try:
        src = ReplaySource(args.run_dir, speed=float(getattr(args, "speed", 1.0)),
                           config=getattr(args, "config", None), loop=not getattr(args, "once", False))
        server = DashboardServer(src.mission, None, http_host=getattr(args, "http_host", "127.0.0.1"),
                                 http_port=int(getattr(args, "http_port", 8080)), clock=src.clock,
                                 state=src.new_state())
        src.attach(server.state, server.lock)
        server.start()
    except (ReplayError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        print(f"error: {err.filename or 'dashboard'}: {err.strerror or err}", file=sys.stderr)
        return 1
    src.start()
    try:
        return _serve_until_signal(server)
    finally:
        src.close()


def add_parsers(subparsers) -> None:
    """Add the ``monitor`` and ``replay`` subcommands to ``python -m ground_station``."""
    m = subparsers.add_parser("monitor", help="live dashboard of a running mission (web page)")
    m.add_argument("config", type=Path)
    m.add_argument("--router", action="append", metavar="ENDPOINT",
                   help="mission router endpoint, e.g. tcp/127.0.0.1:7447 (repeatable; default: run.router_listen)")
    m.add_argument("--http-port", type=int, default=8080, help="HTTP port (0 = a free one; default 8080)")
    m.add_argument("--http-host", default="127.0.0.1", help="HTTP bind address (default 127.0.0.1)")
    m.add_argument("--set", action="append", metavar="SECTION.FIELD=VALUE", help="override a config field")
    m.add_argument("--security", type=Path, metavar="DIR",
                   help="the mission's security bundle (keys): join a secured mission as its `monitor` identity")
    m.set_defaults(func=cmd_monitor)

    r = subparsers.add_parser("replay", help="replay a finished run directory in the dashboard")
    r.add_argument("run_dir", type=Path)
    r.add_argument("--config", type=Path, default=None,
                   help="mission TOML (default: RUN_DIR/mission.toml, else summary.json's config)")
    r.add_argument("--http-port", type=int, default=8080, help="HTTP port (0 = a free one; default 8080)")
    r.add_argument("--http-host", default="127.0.0.1", help="HTTP bind address (default 127.0.0.1)")
    r.add_argument("--speed", type=float, default=1.0, help="replay speed factor (default 1)")
    r.add_argument("--once", action="store_true", help="play once and hold the last frame (default: loop)")
    r.set_defaults(func=cmd_replay)
