"""Small helpers shared by the real-peer tests."""

import socket
import time


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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
