"""The dashboard's HTTP server with real sockets on 127.0.0.1: idle connections are closed and
at most so many are served at once, and it serves on afterwards."""

import json
import socket
import time
import urllib.request
from pathlib import Path

from ground_station.dashboard import DashboardServer
from sprayswarm.config import load_mission

REPO = Path(__file__).resolve().parent.parent


def _health(url: str) -> dict:
    with urllib.request.urlopen(url + "api/health", timeout=5) as r:
        return json.loads(r.read())


def test_idle_connections_are_closed_and_capped_and_it_serves_on():
    """A client that connects and sends nothing used to keep its thread for ever (501 idle
    sockets: 506 threads, none closed). Now each is closed after the idle timeout, and past the
    cap a connection gets 503 at once; requests are served before, between and after."""
    mission = load_mission(REPO / "config/paper/consensus.toml")
    with DashboardServer(mission, None, idle_timeout_s=0.5, max_connections=4) as dash:
        assert _health(dash.url) == {"ok": True}
        idle = [socket.create_connection(("127.0.0.1", dash.port), timeout=5) for _ in range(4)]
        try:
            time.sleep(0.1)
            extra = socket.create_connection(("127.0.0.1", dash.port), timeout=5)
            assert extra.recv(64).startswith(b"HTTP/1.0 503 Service Unavailable")
            extra.close()
            for s in idle:  # closed by the server: a read sees the end of the stream
                s.settimeout(5)
                t0 = time.monotonic()
                assert s.recv(64) == b""
                assert time.monotonic() - t0 < 4
        finally:
            for s in idle:
                s.close()
        time.sleep(0.1)
        assert _health(dash.url) == {"ok": True}


def test_head_answers_as_get_without_a_body_and_writes_are_refused_with_405():
    """`HEAD` (a monitor's or a reverse proxy's health check) got 501 "Unsupported method";
    it now gets the GET's status and headers with no body. A write method is 405 with
    `Allow: GET, HEAD`, and the connection is served on."""
    import http.client

    mission = load_mission(REPO / "config/paper/consensus.toml")
    with DashboardServer(mission, None) as dash:
        for path, code in (("/api/health", 200), ("/", 200), ("/api/nope", 404)):
            conn = http.client.HTTPConnection("127.0.0.1", dash.port, timeout=5)
            conn.request("GET", path)
            get = conn.getresponse()
            body = get.read()
            conn.request("HEAD", path)
            head = conn.getresponse()
            assert head.status == get.status == code
            assert head.read() == b"" and int(head.getheader("Content-Length")) == len(body) > 0
            assert head.getheader("Content-Type") == get.getheader("Content-Type")
            conn.close()
        for method in ("POST", "PUT", "DELETE", "PATCH"):
            conn = http.client.HTTPConnection("127.0.0.1", dash.port, timeout=5)
            conn.request(method, "/api/state", body=b"{}")
            r = conn.getresponse()
            assert r.status == 405 and r.getheader("Allow") == "GET, HEAD", (method, r.status)
            assert "read-only" in json.loads(r.read())["error"]
            conn.close()
        assert _health(dash.url) == {"ok": True}
