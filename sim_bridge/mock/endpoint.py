"""The mock's MAVLink endpoint: its UDP socket, framing and signing, the tlog, and the
fault injection that acts on frames (drop, duplicate, delay, a lost link).

:class:`MavlinkEndpoint` is a mixin of :class:`sim_bridge.mock.MockAutopilot`; the state it
uses (``_sock``, ``_dest``, ``_peers``, ``tx``/``rx``, the delay heaps, ``faults``,
``counters``, the locks) is set up by ``MockAutopilot.__init__`` and ``start``. Inbound
messages go through the dispatch table ``_handlers`` (:mod:`sim_bridge.mock.commands`), each
handler isolated: a bad frame or a failing handler is counted and logged, never fatal.
"""

from __future__ import annotations

import heapq
import logging
import os
import socket

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import ardupilotmega as mav  # noqa: E402

from sprayswarm.signing import enable_signing  # noqa: E402

log = logging.getLogger("sim_bridge.mock")  # one logger for the whole mock, as before the split

__all__ = ["MavlinkEndpoint"]


class _Writer:
    """File-like sink for the tx MAVLink object: faults, delay, UDP, tlog."""

    def __init__(self, mock: "MavlinkEndpoint"):
        self.m = mock

    def write(self, buf: bytes) -> None:
        self.m._emit(bytes(buf))


class MavlinkEndpoint:
    """Socket, framing, signing, tlog and frame-level faults (see module doc)."""

    def _open_mavlink(self, signing_key: bytes | None) -> None:
        """The tx (packs, signs, writes through faults) and rx (parses, checks signatures)
        MAVLink objects."""
        self.tx = mav.MAVLink(_Writer(self), srcSystem=self.sysid, srcComponent=self.compid)
        self.rx = mav.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
        self.rx.robust_parsing = True
        self.signing_key = signing_key
        self._text_id = 0  # the id of the last chunked STATUSTEXT
        if signing_key is not None:
            enable_signing(signing_key, self.tx, self.rx)

    @property
    def url(self) -> str:
        """MAVSDK-style URL a ground station uses to reach this vehicle."""
        return f"udpin://{self.host}:{self.port}"

    @property
    def local_address(self) -> tuple[str, int]:
        """The mock's own socket address (where replies arrive)."""
        assert self._sock is not None
        return self._sock.getsockname()

    def statustext(self, text: str, severity: int = mav.MAV_SEVERITY_INFO) -> None:
        """One STATUSTEXT; a text longer than its 50 bytes goes in chunks, as PX4 sends them
        (MAVLink 2 ``id`` and ``chunk_seq``; a shorter chunk, empty if need be, ends it)."""
        if self.flavour.statustext_needs_gcs and not self.gcs_heard:
            return  # PX4: STATUSTEXT goes only to a link that has heard a GCS heartbeat
        raw = text.encode()
        if len(raw) <= 50:
            self.send(self.tx.statustext_encode(severity, raw))
            return
        self._text_id = self._text_id % 65535 + 1
        chunks = [raw[i:i + 50] for i in range(0, len(raw), 50)]
        if len(raw) % 50 == 0:
            chunks.append(b"")
        for seq, chunk in enumerate(chunks):
            self.send(self.tx.statustext_encode(severity, chunk, self._text_id, seq))

    def _warn_once(self, key: str, msg: str, *args) -> None:
        if key not in self._warned:
            self._warned.add(key)
            log.warning(msg, *args)

    def send(self, msg) -> None:
        """Pack (sign) and send one message through faults, delay and tlog."""
        if self.faults.muted and msg.get_type() in self.faults.muted:
            return
        with self._tx_lock:
            self.tx.send(msg)

    def _emit(self, buf: bytes) -> None:
        f = self.faults
        if f.link_lost or f.drop_outgoing():
            self.counters["dropped_out"] += 1
            return
        for _ in range(2 if f.duplicate_outgoing() else 1):
            delay = f.delay_outgoing()
            if delay > 0:
                self._delay_seq += 1
                heapq.heappush(self._delayed, (self._now() + delay, self._delay_seq, buf))
            else:
                self._sendto(buf)

    def _sendto(self, buf: bytes) -> None:
        sock = self._sock
        if sock is None:
            return
        for addr in {self._dest} | self._peers:
            try:
                sock.sendto(buf, addr)
            except OSError:
                self.counters["send_error"] += 1
        self.counters["sent"] += 1
        self._write_tlog(buf)

    def _write_tlog(self, buf: bytes) -> None:
        if self._tlog is not None:
            self._tlog.write(buf)  # (a closed writer drops it)

    def _rx_loop(self) -> None:
        while not self._stop.is_set():
            if self._sock is None or not self.receive_one():
                if self._sock is None or self._stop.is_set():
                    return

    def receive_one(self) -> bool:
        """Receive and handle one datagram if there is one (blocking up to the socket's
        timeout when it has one). Returns False when the socket is closed or failed."""
        sock = self._sock
        if sock is None:
            return False
        try:
            data, addr = sock.recvfrom(65535)
        except (socket.timeout, BlockingIOError):
            return True
        except OSError:
            return False
        if self.faults.link_lost:
            self.counters["dropped_in"] += 1
            return True
        if addr != self._dest:
            self._peers.add(addr)
        delay = self.faults.delay_incoming()
        if delay > 0:
            self._delay_seq += 1
            heapq.heappush(self._delayed_in, (self._now() + delay, self._delay_seq, data))
            return True
        for _ in range(2 if self.faults.duplicate_incoming() else 1):
            self._handle_datagram(data)
        return True

    def _handle_datagram(self, data: bytes) -> None:
        with self._rx_lock:  # the receive thread, and the tick thread for delayed datagrams
            self._parse_and_dispatch(data)

    def _parse_and_dispatch(self, data: bytes) -> None:
        try:
            msgs = self.rx.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - the parser must never kill the loop
            msgs = []
            self.counters["bad_frame"] += 1
        if self.rx.buf_len() > 0:  # a truncated frame: UDP datagrams carry whole frames
            self.counters["bad_frame"] += 1
            self.rx.buf = bytearray()
            self.rx.buf_index = 0
            self.rx.expected_length = mav.HEADER_LEN_V1 + 2
        prev_bad = False
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                reason = str(getattr(m, "reason", ""))
                if "signature" in reason.lower():
                    self.counters["signing_rejected"] += 1
                elif not prev_bad:
                    self.counters["bad_frame"] += 1
                prev_bad = True
                continue
            prev_bad = False
            if self.faults.drop_incoming():
                self.counters["dropped_in"] += 1
                continue
            self.counters["received"] += 1
            self._write_tlog(bytes(m.get_msgbuf()))
            self._dispatch(m)

    def _dispatch(self, m) -> None:
        t = m.get_type()
        handler = self._handlers.get(t)
        if handler is None:
            self.counters["unknown_type"] += 1
            self._warn_once(f"type:{t}", "mock %d: no handler for %s (ignored; warned once)", self.vehicle_id, t)
            return
        try:
            with self._lock:
                handler(m)
        except Exception:  # noqa: BLE001 - isolate each message
            self.counters["handler_error"] += 1
            log.exception("mock %d: handler for %s failed", self.vehicle_id, t)

    def _flush_delayed(self, now: float) -> None:
        while self._delayed and self._delayed[0][0] <= now:
            _, _, buf = heapq.heappop(self._delayed)
            self._sendto(buf)
        while self._delayed_in and self._delayed_in[0][0] <= now:
            _, _, data = heapq.heappop(self._delayed_in)
            self._handle_datagram(data)
