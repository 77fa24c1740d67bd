"""What the autopilot links share: the tlog writer (:class:`sprayswarm.tlog.TlogWriter`, shared
with the MAVSDK tap and the mocks; appended to, so a restarted agent's tlog covers both lives)
and the UDP receive buffer. The links' threads are in :mod:`.link_loop`.
"""

from __future__ import annotations

import logging
import socket

from sprayswarm.tlog import TlogWriter

__all__ = ["UDP_RCVBUF_BYTES", "TlogWriter", "widen_receive_buffer"]

log = logging.getLogger(__name__)

UDP_RCVBUF_BYTES = 1 << 20
"""Receive buffer asked for on a UDP link's socket (the kernel caps it at ``net.core.rmem_max``).
The default (about 208 kB) overflowed in the agent hosts of a 256-UAV software run while their
receiver was starved at start-up: the kernel dropped telemetry and COMMAND_ACKs alike, and
agents gave up on SET_MESSAGE_INTERVAL after every retry. A companion computer's link has the
same bursts on a busy CPU."""


def widen_receive_buffer(sock: socket.socket, what: object) -> None:
    """Ask for :data:`UDP_RCVBUF_BYTES` on ``sock`` (best effort: a link works with the
    default); ``what`` names the link in the debug log."""
    try:
        if sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) < UDP_RCVBUF_BYTES:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_RCVBUF_BYTES)
        log.debug("%s: UDP receive buffer %d bytes", what, sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
    except OSError as e:
        log.debug("%s: could not widen the UDP receive buffer: %s", what, e)
