"""Real tools against the mock: mavlogdump reads its tlog, MAVProxy detects it,
and the ``python -m sim_bridge`` CLI starts, prints URLs and exits cleanly."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

os.environ["MAVLINK20"] = "1"
import pytest  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from sim_bridge import MockAutopilot  # noqa: E402
from sprayswarm.geo import GeoFrame  # noqa: E402
from tests.helpers import free_udp_port  # noqa: E402

pytestmark = pytest.mark.timeout(60)
BIN = Path(sys.executable).parent
GEO = GeoFrame(47.397742, 8.545594, 488.0)


def test_tlog_readable_by_mavlogdump(tmp_path):
    port = free_udp_port()
    tlog = tmp_path / "v1.tlog"
    with MockAutopilot(vehicle_id=1, flavour="ardupilot", port=port, start_xy=(1, 2), geo=GEO, tlog_path=tlog, prearm_delay_s=0.0):
        c = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
        try:
            assert c.recv_match(type="HEARTBEAT", blocking=True, timeout=3) is not None
            c.mav.command_long_send(1, 1, 31000, 0, 0, 0, 0, 0, 0, 0, 0)
            assert c.recv_match(type="COMMAND_ACK", blocking=True, timeout=3) is not None
            time.sleep(1.2)
        finally:
            c.close()
    out = subprocess.run(
        [sys.executable, str(BIN / "mavlogdump.py"), "--types", "HEARTBEAT,COMMAND_LONG,COMMAND_ACK", str(tlog)],
        capture_output=True, text=True, timeout=30, env={**os.environ, "MAVLINK20": "1"},
    )
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    hb = [x for x in lines if "HEARTBEAT" in x and "autopilot : 3" in x]
    assert len(hb) >= 2, out.stdout[:500]
    assert any("COMMAND_LONG" in x and "31000" in x for x in lines)  # received frames are logged too
    assert any("COMMAND_ACK" in x and "result : 3" in x for x in lines)


@pytest.mark.skipif(not (BIN / "mavproxy.py").exists() and shutil.which("mavproxy.py") is None, reason="MAVProxy is not installed (pip install MAVProxy)")
def test_mavproxy_detects_vehicle():
    port = free_udp_port()
    exe = str(BIN / "mavproxy.py") if (BIN / "mavproxy.py").exists() else shutil.which("mavproxy.py")
    with MockAutopilot(vehicle_id=3, flavour="ardupilot", port=port, start_xy=(1, 2), geo=GEO, prearm_delay_s=0.0):
        p = subprocess.Popen(
            [sys.executable, exe, f"--master=udpin:127.0.0.1:{port}", "--non-interactive", "--nowait", "--state-basedir", "/tmp"],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
            env={**os.environ, "MAVLINK20": "1", "HOME": os.environ.get("TMPDIR", "/tmp")},
        )
        try:
            seen = []
            end = time.monotonic() + 25
            os.set_blocking(p.stdout.fileno(), False)
            while time.monotonic() < end and p.poll() is None:
                line = p.stdout.readline()
                if not line:
                    time.sleep(0.1)
                    continue
                seen.append(line)
                if "STABILIZE" in "".join(seen) and "Detected vehicle 3:1" in "".join(seen):
                    break
            text = "".join(seen)
            assert "Detected vehicle 3:1" in text and "STABILIZE" in text, text[-2000:]
        finally:
            os.killpg(p.pid, signal.SIGTERM)
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(5)


def _mission(tmp_path: Path, ports: tuple[int, int]) -> Path:
    cfg = tmp_path / "m.toml"
    cfg.write_text(
        f"""name = "tools"
[[vehicles]]
id = 1
start_east_m = 0.2
start_north_m = 0.3
mavlink_port = {ports[0]}
[[vehicles]]
id = 2
flavour = "ardupilot"
start_east_m = 0.5
start_north_m = 0.5
mavlink_port = {ports[1]}
"""
    )
    return cfg


def test_cli_runs_prints_urls_and_exits_cleanly(tmp_path):
    ports = (free_udp_port(), free_udp_port())
    cfg = _mission(tmp_path, ports)
    p = subprocess.Popen(
        [sys.executable, "-m", "sim_bridge", "--config", str(cfg), "--clock", "realtime", "--tlog-dir", str(tmp_path / "tl"), "--vehicles", "2"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        line = p.stdout.readline()
        assert line.strip() == f"vehicle 2 (ardupilot, sysid 2): udpin://127.0.0.1:{ports[1]}"
        # on its own (no --router): it says that no ground station hears it
        assert p.stderr.readline().startswith("sim_bridge: note: no --router: the mocks fly on their own")
        c = mavutil.mavlink_connection(f"udpin:127.0.0.1:{ports[1]}", source_system=255)
        try:
            hb = c.recv_match(type="HEARTBEAT", blocking=True, timeout=3)
            assert hb is not None and hb.get_srcSystem() == 2
        finally:
            c.close()
        p.send_signal(signal.SIGTERM)
        assert p.wait(10) == 0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert (tmp_path / "tl" / "vehicle2.tlog").stat().st_size > 0
    assert not (tmp_path / "tl" / "vehicle1.tlog").exists()


@pytest.mark.parametrize(
    "body, needle",
    [("name = 'x'\n", "vehicles"), ("[[vehicles]]\nid = 1\nstart_east_m = 5.0\nstart_north_m = 0.1\n", "outside the domain")],
)
def test_cli_config_error_exit_2(tmp_path, body, needle):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(body)
    out = subprocess.run([sys.executable, "-m", "sim_bridge", "--config", str(cfg)], capture_output=True, text=True, timeout=30)
    assert out.returncode == 2
    err = out.stderr.strip()
    assert needle in err and len(err.splitlines()) == 1, err


def test_cli_unreachable_router_is_one_line_exit_1(tmp_path):
    """No router on the given endpoint (a free loopback port): exit 1 and one line naming it,
    without zenoh's Rust source location."""
    from sprayswarm.zenoh_conf import free_tcp_port

    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    out = subprocess.run([sys.executable, "-m", "sim_bridge", "--config", str(Path(__file__).resolve().parent.parent / "config/paper/cvt.toml"),
                          "--zenoh", ep, "--vehicles", "1"], capture_output=True, text=True, timeout=60)
    err = out.stderr.strip()
    assert out.returncode == 1 and len(err.splitlines()) == 1, err
    assert err.startswith(f"sim_bridge: error: zenoh router {ep}: ") and ".rs:" not in err, err


def test_cli_tlog_dir_that_cannot_be_made_is_one_line_exit_2(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    out = subprocess.run([sys.executable, "-m", "sim_bridge", "--config",
                          str(Path(__file__).resolve().parent.parent / "config/paper/cvt.toml"), "--vehicles", "1",
                          "--tlog-dir", str(blocker / "tl")], capture_output=True, text=True, timeout=60)
    err = out.stderr.strip()
    assert out.returncode == 2 and len(err.splitlines()) == 1, err
    assert err.startswith(f"sim_bridge: error: {blocker}") and "Not a directory" in err, err


def test_bridge_zenoh_lockstep_start_and_truth():
    zenoh = pytest.importorskip("zenoh")
    from sim_bridge.bridge import Bridge
    from sprayswarm import keys, wire
    from sprayswarm.config import load_mission_text
    from sprayswarm.zenoh_conf import client_config, router_config

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        ep = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    port = free_udp_port()
    mission = load_mission_text(f"name='zb'\n[[vehicles]]\nid=1\nstart_east_m=0.5\nstart_north_m=0.5\nmavlink_port={port}\n")
    router = zenoh.open(router_config([ep]))
    bridge = cl = None
    try:
        bridge = Bridge(mission, clock="lockstep", zenoh_endpoint=ep).start()
        cl = zenoh.open(client_config([ep]))
        got = []
        sub = cl.declare_subscriber(keys.uav_truth("zb", 1), lambda smp: got.append(wire.decode(bytes(smp.payload.to_bytes()))))
        pub = cl.declare_publisher(keys.clock("zb"))
        end = time.monotonic() + 5
        while not bridge.mocks[1].lockstep_active and time.monotonic() < end:
            pub.put(wire.encode(wire.ClockTick(tick=0, t_s=0.0, period_s=0.1, mode="lockstep", phase="start")))
            time.sleep(0.1)
        assert bridge.mocks[1].lockstep_active and bridge.mocks[1].period_s == 0.1
        c = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
        try:
            assert c.recv_match(type="HEARTBEAT", blocking=True, timeout=3) is not None
            c.mav.set_position_target_local_ned_send(0, 1, 1, 1, 3576, 0, 0, -1, 0, 0, 0, 0, 0, 0, 0, 0)
            end = time.monotonic() + 3
            while not got and time.monotonic() < end:
                time.sleep(0.05)
        finally:
            c.close()
        assert got and isinstance(got[0], wire.VehicleTruth) and got[0].tick == 1 and got[0].t_s == pytest.approx(0.1)
        sub.undeclare()
        pub.undeclare()
    finally:
        if cl is not None:
            cl.close()
        if bridge is not None:
            bridge.stop()
        router.close()


def test_a_lockstep_bridge_without_router_joins_the_missions(tmp_path):
    """A lockstep mock steps on the ground station's clock: without --router it ran unconnected
    and the mission hung at tick 0. It now connects to the mission's router, as an agent does
    (here nobody listens there, so it says so in one line)."""
    from sprayswarm.zenoh_conf import free_tcp_port

    port = free_tcp_port()
    cfg = _mission(tmp_path, (free_udp_port(), free_udp_port()))
    cfg.write_text(cfg.read_text() + f'[run]\nrouter_listen = ["tcp/127.0.0.1:{port}"]\n')
    r = subprocess.run([sys.executable, "-m", "sim_bridge", "--config", str(cfg), "--clock", "lockstep", "--vehicles", "1"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and r.stderr.strip() == (f"sim_bridge: error: zenoh router tcp/127.0.0.1:{port}: Unable to "
                                                      f"connect to any of [Single(tcp/127.0.0.1:{port})]!"), r.stderr


def test_a_second_bridge_for_a_served_mock_is_refused_and_one_for_other_mocks_is_not(tmp_path):
    """Two `sim_bridge`s of one mock vehicle both streamed to its agent's port (UDP refuses
    nothing), so its agent heard two autopilots of one system id and the ground station two
    truths. A bridge now holds a liveliness token for each mock it serves: a second bridge for
    one of them says so in one line and exits 2; one for the other mocks starts; once the first
    stops, its mocks can be served again."""
    from sim_bridge.bridge import Bridge
    from sprayswarm.config import load_mission
    from sprayswarm.zenoh_conf import free_tcp_port
    from ground_station.router import Router

    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    cfg = _mission(tmp_path, (free_udp_port(), free_udp_port()))

    def bridge(*args):
        return subprocess.Popen([sys.executable, "-m", "sim_bridge", "--config", str(cfg), "--clock", "realtime",
                                 "--router", ep, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def starts(vehicles, first_line):
        """A bridge for ``vehicles`` starts (its first line) and stops cleanly on SIGTERM."""
        p = bridge("--vehicles", vehicles)
        try:
            assert p.stdout.readline().startswith(first_line), p.stderr.read()
        finally:
            p.terminate()
            assert p.wait(30) == 0

    with Router([ep]):
        first = Bridge(load_mission(cfg), clock="realtime", vehicles=[1], zenoh_endpoint=ep).start()
        try:
            second = bridge()
            _, err = second.communicate(timeout=30)
            assert second.returncode == 2, err
            assert err.strip() == ("sim_bridge: error: vehicle 1: another sim_bridge serves this mock on the "
                                   "mission's router (liveliness token sprayswarm/tools/uav/1/mock); refusing to "
                                   "start a second one"), err
            starts("2", "vehicle 2 (ardupilot")
        finally:
            first.stop()
        starts("1", "vehicle 1 (px4")
