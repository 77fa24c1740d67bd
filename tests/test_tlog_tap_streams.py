"""The MAVSDK backend's tap over byte streams: TCP and a serial port (a pseudo-terminal).

The mock autopilot speaks UDP, so each test puts a stream peer in front of it: a TCP port
(as SITL's 5760 or a radio's TCP bridge) or the far end of a pty (the flight controller's
TELEM port on the other side of the cable). The peer cuts the stream into frames with
pymavlink's own parser, never the tap's, and passes them to the mock as datagrams.
"""

import os
import selectors
import socket
import subprocess
import sys
import threading
import tty
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

pytest.importorskip("mavsdk")
pytest.importorskip("serial")

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as dialect  # noqa: E402

from onboard.autopilot.base import request_telemetry  # noqa: E402
from onboard.autopilot import AutopilotError, open_autopilot  # noqa: E402
from onboard.autopilot.tlog_tap import FrameStream, parse_link_url  # noqa: E402
from sim_bridge import MockAutopilot  # noqa: E402
from tests.helpers import ack_frames, free_udp_port, wait_until  # noqa: E402
from tests.test_autopilot_mavsdk import ALT, mission_for  # noqa: E402

pytestmark = pytest.mark.timeout(60)


class StreamPeer:
    """Bytes between a stream (a TCP connection or a pty master) and the mock's UDP port.

    The mock sends to ``udp_port`` (as to an agent); what it sends goes to the stream, and
    every whole frame read from the stream goes back to the mock as one datagram."""

    def __init__(self, udp_port: int, *, tcp: bool):
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp.bind(("127.0.0.1", udp_port))
        self.mock_addr = None
        self.bad = 0
        self._parser = dialect.MAVLink(None)
        self._parser.robust_parsing = True
        self._stop = threading.Event()
        if tcp:
            self.server = socket.create_server(("127.0.0.1", 0))
            self.url = f"tcp:127.0.0.1:{self.server.getsockname()[1]}"
            self.master = None
        else:
            self.server = None
            self.master, self._slave = os.openpty()
            tty.setraw(self._slave)  # no echo, no line discipline: a cable, not a terminal
            self.url = f"{os.ttyname(self._slave)}:921600"
        self.conn = None
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _stream_write(self, data: bytes) -> None:
        if self.master is not None:
            os.write(self.master, data)
        elif self.conn is not None:
            self.conn.sendall(data)

    def _stream_in(self, data: bytes) -> None:
        for msg in self._parser.parse_buffer(data) or []:
            if msg.get_type() == "BAD_DATA":
                self.bad += 1
            elif self.mock_addr is not None:
                self.udp.sendto(bytes(msg.get_msgbuf()), self.mock_addr)

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self.udp, selectors.EVENT_READ, "udp")
        sel.register(self.server if self.server is not None else self.master, selectors.EVENT_READ, "stream")
        while not self._stop.is_set():
            for key, _ in sel.select(0.1):
                try:
                    if key.data == "udp":
                        data, self.mock_addr = self.udp.recvfrom(65535)
                        self._stream_write(data)
                    elif key.fileobj is self.server:  # the tap connects (again)
                        self.conn, _ = self.server.accept()
                        sel.register(self.conn, selectors.EVENT_READ, "stream")
                    else:
                        data = os.read(self.master, 65536) if self.master is not None else self.conn.recv(65536)
                        if not data:
                            sel.unregister(key.fileobj)
                            continue
                        self._stream_in(data)
                except OSError:
                    pass
        sel.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        for s in (self.udp, self.server, self.conn):
            if s is not None:
                s.close()
        if self.master is not None:
            os.close(self.master)
            os.close(self._slave)


@pytest.fixture
def over_stream(tmp_path):
    """``make(mission, tcp)``: the mock of ``mission``'s vehicle 3 behind a stream peer, and a
    connected link to it over TCP or the pty with a tlog; everything stopped afterwards."""
    made = []

    def make(m, tcp: bool):
        peer = StreamPeer(m.vehicles[0].port, tcp=tcp)
        made.append(peer.close)
        mock = MockAutopilot.from_mission(m, 3).start()
        made.append(mock.stop)
        link = open_autopilot(m.vehicles[0], m, url=peer.url, tlog_path=str(tmp_path / "uav3.tlog"))
        made.append(link.close)
        link.connect(10)
        request_telemetry(link, 20)  # as the agent does: ArduPilot streams nothing unasked
        link.wait_ready(5)
        return peer, mock, link

    yield make
    for fn in reversed(made):
        fn()


def _fly(link, target=(0.9, 0.7)) -> None:
    """Pre-flight, then one setpoint, reached."""
    link.preflight(ALT, (0.3, 0.4))
    link.send_setpoint(target, ALT)
    assert wait_until(lambda: np.hypot(*(np.array(link.telemetry().position_xy_m) - target)) < 0.02, 5.0)


def _tlog_frames(path) -> list:
    mlog = mavutil.mavlink_connection(str(path))
    frames = []
    while (msg := mlog.recv_msg()) is not None:
        frames.append(msg)
    assert frames and all(f.get_type() != "BAD_DATA" for f in frames)
    return frames


@pytest.mark.parametrize("tcp", [True, False], ids=["tcp", "serial"])
def test_mavsdk_flies_through_a_stream_tap_with_tlog_and_signing(tmp_path, over_stream, tcp):
    """Over TCP and over a serial port, the tap signs MAVSDK's frames and checks the mock's;
    the vehicle takes off and flies an offboard setpoint, and the tlog holds whole signed
    frames both ways that mavlogdump reads."""
    key = tmp_path / "link.key"
    key.write_bytes(bytes(range(32)))
    peer, mock, link = over_stream(mission_for(free_udp_port(), extra=f'signing_key_file = "{key}"'), tcp)
    link.set_spray(2.0)
    _fly(link)
    assert mock.mode == "OFFBOARD" and mock.armed
    assert mock.counters["bad_signature"] == 0 and link._tap.rejected == 0 and peer.bad == 0
    link.close()
    frames = _tlog_frames(tmp_path / "uav3.tlog")
    assert len(frames) > 20 and all(bytes(f.get_msgbuf())[2] & 0x01 for f in frames)  # signed, both ways
    assert {f.get_srcSystem() for f in frames} == {3, 255}
    mavlogdump = Path(sys.executable).parent / "mavlogdump.py"
    d = subprocess.run([sys.executable, str(mavlogdump), "--types", "COMMAND_LONG,SET_POSITION_TARGET_GLOBAL_INT",
                        str(tmp_path / "uav3.tlog")], capture_output=True, text=True, timeout=60)
    assert d.returncode == 0 and "SET_POSITION_TARGET_GLOBAL_INT" in d.stdout, d.stderr


@pytest.mark.parametrize("tcp", [True, False], ids=["tcp", "serial"])
@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_pymavlink_backend_flies_over_tcp_and_serial(tmp_path, over_stream, tcp, flavour):
    """The pymavlink backend over a TCP port (SITL's ``tcp:127.0.0.1:5760`` form) and over a
    serial port: pre-flight, an offboard/guided setpoint, and a tlog of whole frames."""
    peer, mock, link = over_stream(mission_for(free_udp_port(), flavour=flavour, backend="pymavlink"), tcp)
    _fly(link)
    assert mock.armed and mock.mode == ("GUIDED" if flavour == "ardupilot" else "OFFBOARD")
    assert peer.bad == 0
    link.close()
    types = {f.get_type() for f in _tlog_frames(tmp_path / "uav3.tlog")}
    assert {"HEARTBEAT", "GLOBAL_POSITION_INT", "COMMAND_ACK"} <= types, types


def test_tcp_tap_reconnects_when_the_autopilot_drops_the_connection(over_stream):
    """A TCP autopilot that closes the connection (a reboot, a radio bridge restarting) is
    connected to again, and frames flow again."""
    peer, mock, link = over_stream(mission_for(free_udp_port()), tcp=True)
    assert wait_until(lambda: peer.conn is not None, 2.0)
    first = peer.conn
    first.shutdown(socket.SHUT_RDWR)  # the autopilot's side goes away
    assert wait_until(lambda: peer.conn is not None and peer.conn is not first, 5.0)
    n = link._tap.frames
    assert wait_until(lambda: link._tap.frames > n + 10, 5.0)  # frames flow again
    _fly(link)


def test_stream_tap_errors_are_one_line(tmp_path):
    m = mission_for(free_udp_port())
    with socket.socket() as s:  # a TCP port nobody listens on
        s.bind(("127.0.0.1", 0))
        closed = s.getsockname()[1]
    with pytest.raises(AutopilotError, match=f"cannot open MAVLink connection 'tcp:127.0.0.1:{closed}'") as ei:
        open_autopilot(m.vehicles[0], m, url=f"tcp:127.0.0.1:{closed}", tlog_path=str(tmp_path / "x.tlog"))
    assert "\n" not in str(ei.value)
    with pytest.raises(AutopilotError, match="cannot open MAVLink connection '/dev/no-such-tty:57600'") as ei:
        open_autopilot(m.vehicles[0], m, url="/dev/no-such-tty:57600", tlog_path=str(tmp_path / "y.tlog"))
    assert "\n" not in str(ei.value)


@pytest.mark.parametrize("url, want", [
    ("udpin:0.0.0.0:14541", ("udpin", "0.0.0.0", 14541, "", 0)),
    ("udpout://10.0.0.2:14550", ("udpout", "10.0.0.2", 14550, "", 0)),
    ("tcp:127.0.0.1:5760", ("tcp", "127.0.0.1", 5760, "", 0)),
    ("tcpout://127.0.0.1:5760", ("tcp", "127.0.0.1", 5760, "", 0)),
    ("tcpin:0.0.0.0:5761", ("tcpin", "0.0.0.0", 5761, "", 0)),
    ("/dev/ttyAMA0:921600", ("serial", "", 0, "/dev/ttyAMA0", 921600)),
    ("serial:///dev/ttyUSB0:57600", ("serial", "", 0, "/dev/ttyUSB0", 57600)),
    ("/dev/ttyACM0", ("serial", "", 0, "/dev/ttyACM0", 57600)),
])
def test_link_urls(url, want):
    u = parse_link_url(url)
    assert (u.kind, u.host, u.port, u.device, u.baud) == want


@pytest.mark.parametrize("url", ["mock", "udpin:14541", "http://x:1", "tcp:host:port"])
def test_bad_link_urls_name_what_is_accepted(url):
    with pytest.raises(ValueError, match="expected udpin:/udpout:/tcp:/tcpin:HOST:PORT or /dev/DEVICE"):
        parse_link_url(url)


@given(st.lists(st.tuples(st.integers(0, 255), st.booleans()), min_size=1, max_size=8),
       st.lists(st.integers(1, 40), min_size=1, max_size=30), st.binary(max_size=4))
def test_frame_stream_reassembles_frames_cut_anywhere(frames, cuts, junk):
    """Frames (some signed) fed in pieces cut at arbitrary points come out whole, in order,
    each exactly once; junk before them is skipped and counted."""
    want = ack_frames(frames)
    junk = bytes(b for b in junk if b not in (0xFD, 0xFE))
    data = junk + b"".join(want)
    fs, got, i, c = FrameStream(), [], 0, 0
    while i < len(data):
        step = cuts[c % len(cuts)]
        got += fs.feed(data[i:i + step])
        i, c = i + step, c + 1
    assert got == want and fs.skipped == len(junk)



def test_serial_device_that_goes_away_is_logged_and_costs_no_spin(tmp_path, caplog):
    """The serial adapter vanishes (the pty's far side closes, as an unplugged USB adapter
    does): the tap logs it once and waits to open the port again, without spinning on it."""
    from onboard.autopilot.tlog_tap import TlogTap

    master, slave = os.openpty()
    tty.setraw(slave)
    tap = TlogTap(f"{os.ttyname(slave)}:57600", tmp_path / "t.tlog")
    try:
        os.write(master, ack_frames([(1, False)])[0])
        assert wait_until(lambda: tap.frames == 1, 2.0)
        os.close(master)
        with caplog.at_level("WARNING", logger="onboard.autopilot.tlog_tap"):
            assert wait_until(lambda: "failed" in caplog.text, 3.0), caplog.text
        stat = Path(f"/proc/self/task/{tap._thread.native_id}/stat")
        cpu = lambda: sum(int(x) for x in stat.read_text().rsplit(")", 1)[1].split()[11:13])  # noqa: E731
        before = cpu()
        threading.Event().wait(1.5)
        assert cpu() - before <= 20, "the tap spins on a vanished device"  # clock ticks: 0.2 s of 1.5
        assert tap._thread.is_alive()
    finally:
        tap.close()
        os.close(slave)
