"""The dashboard in a real browser (Debian chromium driven by Playwright): live over Zenoh
and as a replay of a `sim` run directory. Each test takes a screenshot into tmp_path."""

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent
CONFIG = REPO / "config/paper/consensus.toml"

CHROMIUM = "/usr/bin/chromium"  # the `page` fixture (conftest.py) drives it
if not Path(CHROMIUM).exists():
    pytest.skip(f"{CHROMIUM} not installed (apt-get install -y chromium)", allow_module_level=True)
from sprayswarm.zenoh_conf import free_tcp_port  # noqa: E402

pytest.importorskip("playwright.sync_api", reason="pip install 'playwright>=1.40,<2'")


def rows(pg):
    return pg.eval_on_selector_all("#uav-table tbody tr", "rs => rs.map(r => [r.dataset.uav, r.dataset.east, "
                                   "r.dataset.north, r.querySelector('.pos').textContent])")


def screenshot(pg, path):
    pg.screenshot(path=str(path))
    assert path.exists() and path.stat().st_size > 20_000  # a drawn page, not a blank one


def test_live_mission_over_zenoh(page, tmp_path):
    from ground_station.dashboard import DashboardServer
    from ground_station.router import Router
    from ground_station.simulate import simulate
    from sprayswarm.layout import sensor_positions
    from sprayswarm import keys, wire
    from sprayswarm.config import load_mission
    from sprayswarm.zenoh_conf import client_config, free_tcp_port, open_session

    mission = load_mission(CONFIG, ["run.duration_s=4.0"])
    ticks = simulate(mission).ticks  # real trajectories of the four UAVs, played over Zenoh
    ids = mission.vehicle_ids
    sensors = sensor_positions(mission)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    stop = threading.Event()
    with Router([endpoint]), DashboardServer(mission, [endpoint]) as dash:
        with open_session(client_config([endpoint])) as peer:
            tokens = [peer.liveliness_token(keys.uav_alive(mission.name, vid)) for vid in ids]
            pubs = {}

            def put(key, msg):
                if key not in pubs:
                    pubs[key] = peer.publisher(key)
                pubs[key].put(wire.encode(msg))

            def play():
                for rec in ticks:
                    if stop.is_set():
                        return
                    k, t = rec.tick, rec.t_s
                    # an analytic diffusing puff around the source for the sensor readings
                    d2 = ((sensors - [0.8, 0.2]) ** 2).sum(1)
                    vals = 20.0 * np.exp(-d2 / (4 * 0.01 * (t + 0.5))) / (4 * np.pi * 0.01 * (t + 0.5))
                    for sid, (x, y) in enumerate(sensors):
                        put(keys.sensor(mission.name, sid),
                            wire.SensorReading(sid, float(x), float(y), float(vals[sid]), t, k, k))
                    put(keys.clock(mission.name), wire.ClockTick(k, t, 0.1, "lockstep", "sense"))
                    for j, vid in enumerate(ids):
                        x, y = map(float, rec.pos[j])
                        put(keys.uav_state(mission.name, vid), wire.UavState(vid, k, t, x, y, 10.0, 0.0, 0.0))
                        put(keys.uav_cell(mission.name, vid),
                            wire.UavCell(vid, k, t, float(np.nan_to_num(rec.p_total[j])), x, y, 1.0,
                                         bool(rec.in_area[j]), float(rec.sprayed[j])))
                        put(keys.uav_status(mission.name, vid),
                            wire.UavStatus(vid, k, t, "OFFBOARD", True, 90.0 - t, float(rec.spray_rate[j]),
                                           max(0.0, 3.0 - float(rec.sprayed[j])), *map(float, rec.setpoint[j]),
                                           int(rec.mode[j]), 0.05, ""))
                    stop.wait(0.1)

            player = threading.Thread(target=play, daemon=True)
            player.start()
            try:
                page.goto(dash.url)
                page.wait_for_function(
                    f"document.querySelectorAll('#uav-table tbody tr[data-east]:not([data-east=\"\"])').length == {len(ids)}",
                    timeout=15_000)
                first = rows(page)
                assert sorted(int(r[0]) for r in first) == sorted(ids)
                time.sleep(1.0)
                page.wait_for_function("Number(document.body.dataset.polls) > 5")
                second = rows(page)
                moved = [a[0] for a, b in zip(first, second) if (a[1], a[2]) != (b[1], b[2])]
                assert moved, f"no UAV position changed between reads: {first} vs {second}"
                assert page.locator("#source-badge").inner_text().lower() == "live"
                assert float(page.locator("#t").inner_text()) > 0
                screenshot(page, tmp_path / "live.png")
                assert not page.js_errors
            finally:
                stop.set()
                player.join(timeout=10)
            # the agents' liveliness tokens go away: the page shows link-lost alerts
            for token in tokens:
                peer.release(token)
            page.wait_for_function(
                f"document.querySelectorAll('#alerts li[data-kind=\"link_lost\"]').length == {len(ids)}",
                timeout=10_000)
            assert dash.snapshot()["drops_total"] == 0


def test_replay_of_sim_run(page, tmp_path):
    run = tmp_path / "run"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    subprocess.run([sys.executable, "-m", "ground_station", "sim", str(CONFIG), "--out", str(run), "--quiet",
                    "--set", "run.duration_s=2.0"], check=True, cwd=REPO, env=env, timeout=60,
                   capture_output=True)
    port = free_tcp_port()
    proc = subprocess.Popen([sys.executable, "-m", "ground_station", "replay", str(run), "--http-port", str(port),
                             "--once", "--speed", "0.5"], cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.strip() == f"dashboard: http://127.0.0.1:{port}/", (line, proc.stderr.read() if proc.poll() else "")
        page.goto(f"http://127.0.0.1:{port}/")
        page.wait_for_function("document.querySelectorAll('#uav-table tbody tr').length == 4", timeout=15_000)
        assert sorted(r[0] for r in rows(page)) == ["1", "2", "3", "4"]
        t1 = float(page.locator("#t").inner_text())
        time.sleep(1.0)
        t2 = float(page.locator("#t").inner_text())
        assert t2 > t1, f"replay time did not advance: {t1} -> {t2}"
        assert page.locator("#source-badge").inner_text().lower() == "replay"
        assert "P_total" in page.locator("#p-label").inner_text()
        screenshot(page, tmp_path / "replay.png")
        assert not page.js_errors
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            rc = proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            rc = proc.wait()
    assert rc == 0


def test_dashboard_during_a_real_distributed_run(page, tmp_path):
    """`run --dashboard-port`: the page served by the ground station during a real run (router,
    mock autopilots, one agent process per UAV) shows every UAV and their positions move."""
    port = free_tcp_port()
    out = tmp_path / "run"
    p = subprocess.Popen(
        [sys.executable, "-m", "ground_station", "run", str(CONFIG), "--out", str(out), "--auto-ports", "--quiet",
         "--dashboard-port", str(port), "--set", "run.clock=realtime", "--set", "run.duration_s=300"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    try:
        url = f"http://127.0.0.1:{port}/"
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            try:
                page.goto(url, timeout=2_000)
                break
            except Exception:  # noqa: BLE001 - the server is not up yet
                assert p.poll() is None, p.stderr.read()
                time.sleep(0.5)
        page.wait_for_function(
            "document.querySelectorAll('#uav-table tbody tr[data-east]:not([data-east=\"\"])').length == 4",
            timeout=120_000)
        # the mission is flying: the page shows the ground station's tick
        page.wait_for_function("Number(document.getElementById('tick').textContent) >= 3", timeout=120_000)
        first = rows(page)
        assert sorted(int(r[0]) for r in first) == [1, 2, 3, 4]
        deadline = time.monotonic() + 30
        moved = []
        while not moved and time.monotonic() < deadline:
            time.sleep(0.5)
            second = rows(page)
            moved = [a[0] for a, b in zip(first, second)
                     if np.hypot(float(a[1]) - float(b[1]), float(a[2]) - float(b[2])) > 1e-3]
        assert moved, "no UAV moved on the live page"
        screenshot(page, tmp_path / "run.png")
        assert not page.js_errors
    finally:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            p.kill()
    ps = subprocess.run(["ps", "-eo", "args"], capture_output=True, text=True).stdout
    assert str(out) not in ps
