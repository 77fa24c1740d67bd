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
