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
