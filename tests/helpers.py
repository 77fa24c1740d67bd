"""Small helpers shared by the real-peer tests."""

import contextlib
import random
import signal
import socket
import subprocess
import time


FREE_UDP_PORTS = range(10000, 14500)
"""Where :func:`free_udp_port` looks: below the mocks' default ports (14540 + id), below
``run --auto-ports``' 20000-32000, and below the kernel's ephemeral range (32768 and up here).
A port handed out by binding port 0 went back to that range, so the next socket bound to port 0
(a mock's own) could be given it: a mock then heard another mock's telemetry, and the link
meant for that port found it taken."""
_port_rng = random.Random()


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that is free right now, from :data:`FREE_UDP_PORTS`."""
    for _ in range(500):
        port = _port_rng.choice(FREE_UDP_PORTS)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError(f"no free UDP port on 127.0.0.1 in {FREE_UDP_PORTS.start}-{FREE_UDP_PORTS.stop - 1}")


def wait_until(pred, timeout_s: float = 5.0, every=None) -> bool:
    """Poll ``pred`` every 20 ms until it holds or ``timeout_s`` passes; returns its last value.
    ``every`` (e.g. a re-publish) is called before each poll."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if every is not None:
            every()
        if pred():
            return True
        time.sleep(0.02)
    return pred()


@contextlib.contextmanager
def child(cmd, **popen_kw):
    """``subprocess.Popen(cmd, **popen_kw)``, killed and reaped on the way out if it still runs
    (a test that failed before it ended it)."""
    p = subprocess.Popen(cmd, **popen_kw)
    try:
        yield p
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()


def interrupt(p: subprocess.Popen, timeout_s: float = 60.0) -> str:
    """Ctrl-C (SIGINT) to ``p``, then its stderr once it has exited (``stderr=PIPE``)."""
    p.send_signal(signal.SIGINT)
    return p.communicate(timeout=timeout_s)[1]


def ack_frames(frames) -> list[bytes]:
    """MAVLink 2 COMMAND_ACK frames, one per ``(seq, signed)``; a signed one carries the
    signed flag and 13 (zero) signature bytes. For tests that cut frames out of bytes."""
    from pymavlink.dialects.v20 import common as mavlink2

    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    out = []
    for seq, signed in frames:
        mav.seq = seq
        buf = bytearray(mav.command_ack_encode(400, 0, 0, 0, 255, 190).pack(mav))
        if signed:
            buf[2] |= 0x01
            buf += bytes(13)
        out.append(bytes(buf))
    return out
