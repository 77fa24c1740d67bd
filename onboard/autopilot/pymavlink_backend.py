"""pymavlink backend of :class:`~onboard.autopilot.base.AutopilotLink` (PX4 and ArduPilot).

No thread of its own: every link of the process is read by one receiver thread (a
dispatch table, one try/except per message) and its keep-alive setpoint stream and GCS
heartbeat run on one timer thread (:mod:`.link_loop`). Writes, and reads (pymavlink's udpin
peer set), go through one lock (sequence numbers and signing timestamps stay monotonic). Every conversion goes through :mod:`sprayswarm.linkmodel` /
:class:`sprayswarm.geo.GeoFrame`, as the mock autopilot and ``sim`` do.
"""

from __future__ import annotations

import fcntl
import logging
import math
import os
import sys
import termios
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")  # must precede the first pymavlink import


def _import_mavutil():
    """``pymavlink.mavutil``, without the MAVLink 1 ``all`` dialect it imports for PyInstaller
    bundles (and tolerates the absence of): this link speaks MAVLink 2 only, and that module
    alone costs an agent's start-up about 35 ms of CPU. A ``None`` in ``sys.modules`` makes
    that one import fail; it is importable as usual right after."""
    v1_all = "pymavlink.dialects.v10.all"
    if "pymavlink.mavutil" in sys.modules or v1_all in sys.modules:
        from pymavlink import mavutil

        return mavutil
    sys.modules[v1_all] = None
    try:
        from pymavlink import mavutil
    finally:
        if v1_all in sys.modules and sys.modules[v1_all] is None:
            del sys.modules[v1_all]
    return mavutil


mavutil = _import_mavutil()

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # imported earlier without MAVLINK20
    os.environ["MAVLINK20"] = "1"
    mavutil.set_dialect("ardupilotmega")

from sprayswarm import linkmodel, localframe  # noqa: E402
from sprayswarm.geo import GeoFrame  # noqa: E402

from .base import (  # noqa: E402
    LatestSetpoint,
    MAV_RESULT_NAMES,
    NO_TICK_MS,
    AutopilotError,
    AutopilotLink,
    AutopilotTimeout,
    CommandFailed,
    position_steps,
    read_params_with,
    store_param,
    wait_position_resending,
    CommandTimeout,
    LinkCounters,
    PreflightSequences,
    Telemetry,
    TelemetryTracker,
)
from .flavours import MAV_CMD, MAV_CMD_NAMES, Flavour  # noqa: E402
from .link_io import TlogWriter, widen_receive_buffer  # noqa: E402
from ..logtag import agent_label, speaking_for  # noqa: E402
from .link_loop import TimerTask, receiver, timer  # noqa: E402
from .tlog_tap import serial_device  # noqa: E402

log = logging.getLogger(__name__)

__all__ = ["PymavlinkLink", "TYPE_MASK_POSITION", "FRAME_GLOBAL_INT", "FRAME_LOCAL_NED"]

TYPE_MASK_POSITION = 3576  # 0x0DF8: position only, z always sent
FRAME_LOCAL_NED = 1
FRAME_GLOBAL_INT = 5
MAV_TYPE_GCS = 6
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4
MAV_COMP_ID_MISSIONPLANNER = 190
_ACK_IN_PROGRESS = 5
_POSITION_MSG = {"global_int": "GLOBAL_POSITION_INT", "local_ned": "LOCAL_POSITION_NED"}

UNREAD_GRACE_S = 10.0
"""How long past a command's timeout its acknowledgement is still waited for while the link's
socket holds datagrams not yet read: a receiver starved of the CPU (a 256-UAV software
start-up on two cores) is late, and its autopilot is not silent for that."""


class PymavlinkLink(PreflightSequences, AutopilotLink):
    """Link to one autopilot over pymavlink (any mavutil URL: udpin:, udpout:, tcp:, serial).

    ``flavour`` comes from :data:`~onboard.autopilot.flavours.AUTOPILOTS`; ``geo`` maps the
    mission frame; ``spray_cfg`` is the mission ``spray`` section; ``setpoint_frame`` is
    ``"global_int"`` or ``"local_ned"``. ``gcs_sysid`` is the source system of everything we
    send (ArduPilot SYSID_MYGCS, default 255). ``signing_key`` (32 bytes) enables MAVLink 2
    signing: outgoing frames signed, unsigned/wrong-key incoming frames rejected and counted.
    """

    def __init__(
        self,
        *,
        url: str,
        sysid: int,
        compid: int,
        flavour: Flavour,
        geo: GeoFrame,
        spray_cfg: Any,
        pump_max_rate: float,
        setpoint_frame: str = "global_int",
        vehicle_id: int | None = None,
        gcs_sysid: int = 255,
        gcs_compid: int = MAV_COMP_ID_MISSIONPLANNER,
        signing_key: bytes | None = None,
        tlog_path: str | Path | None = None,
        clock: Callable[[], float] = time.monotonic,
        command_timeout_s: float = 1.0,
        command_retries: int = 3,
        on_status_text: Callable[[int, str], None] | None = None,
    ):
        if setpoint_frame not in _POSITION_MSG:
            raise ValueError(f"run.setpoint_frame: expected one of {sorted(_POSITION_MSG)}, got {setpoint_frame!r}")
        if signing_key is not None and len(signing_key) != 32:
            raise ValueError(f"signing_key: expected 32 bytes, got {len(signing_key)}")
        self.url = url
        self.sysid = int(sysid)
        self.compid = int(compid)
        self.vehicle_id = vehicle_id if vehicle_id is not None else self.sysid
        self.flavour = flavour
        self.geo = geo
        self.spray_cfg = spray_cfg
        self.pump_max_rate = float(pump_max_rate)
        self.setpoint_frame = setpoint_frame
        self.command_timeout_s = float(command_timeout_s)
        self.command_retries = int(command_retries)
        self._clock = clock
        self._counters = LinkCounters()
        self._warned_unknown: set[str] = set()
        self._tracker = TelemetryTracker(
            flavour.mode_name,
            self._decode_position,
            _POSITION_MSG[setpoint_frame],
            clock=clock,
            on_status_text=on_status_text,
            mission_alt0_m=geo.alt0_m,
            local_frame=localframe.for_flavour(flavour.name),
            counters=self._counters,
        )
        self._acks: dict[int, tuple[int, int]] = {}  # command -> (count, result)
        self._ack_count = 0
        self._ack_cond = threading.Condition()
        self._tick_ack: tuple[int, int, float] | None = None  # send_tick's command, ack count, sent at
        self._send_lock = threading.Lock()
        self._latest_setpoint = LatestSetpoint(self._build_setpoint, self._tracker, setpoint_frame, self.vehicle_id)
        self._stream: TimerTask | None = None
        self._stream_period_s = math.inf
        self._setpoint_sent_s = -math.inf  # (time.monotonic) the mission's last own setpoint (not the stream's)
        self._gcs_hb: TimerTask | None = None
        self.gcs_sysid, self.gcs_compid = int(gcs_sysid), int(gcs_compid)  # what we send as; our ACKs name it
        self._closed = False
        self.preflight_log: list[str] = []
        """Pre-arm refusals and other pre-flight events, in order."""

        device, baud = serial_device(url)
        try:
            self._conn = mavutil.mavlink_connection(
                device, baud=baud, source_system=gcs_sysid, source_component=gcs_compid, autoreconnect=True
            )
        except OSError as e:  # a port in use, a missing serial device: one line, not a traceback
            raise AutopilotError(f"vehicle {self.vehicle_id}: cannot open MAVLink connection {url!r}: "
                                 f"{e.strerror or e}") from None
        self._conn.robust_parsing = True
        self._conn.mav.robust_parsing = True
        if signing_key is not None:
            self._conn.setup_signing(bytes(signing_key), sign_outgoing=True, allow_unsigned_callback=None)
        self._datagrams = isinstance(self._conn, mavutil.mavudp)
        if self._datagrams:
            widen_receive_buffer(self._conn.port, f"vehicle {self.vehicle_id}")
        self._tlog = TlogWriter(tlog_path) if tlog_path is not None else None
        self._handlers: dict[str, Callable[[Any], None]] = {"COMMAND_ACK": self._on_ack,
                                                            "PARAM_VALUE": self._on_param_value}
        self._param_values: dict[str, float] = {}
        self._receiver = receiver()
        # the receiver and timer threads are shared by every link of the process: what they log
        # for this link names its agent (onboard.logtag)
        self._speaker = agent_label(self.vehicle_id)
        self._rx = self._receiver.register(lambda: self._conn.fd, speaking_for(self._speaker, self._on_readable))

    # ------------------------------------------------------------------ receive
    def _on_readable(self, budget: int) -> float:
        """Reads and dispatches up to ``budget`` messages (the receiver thread calls this when
        the link is readable); returns a pause in seconds after a socket error, else 0."""
        conn = self._conn
        lock = self._send_lock
        try:
            for _ in range(budget):
                # a udpin link's recv adds each sender to the set of peers its write iterates
                # (from another thread: "Set changed size during iteration")
                with lock:
                    msg = conn.recv_msg()
                if msg is None:
                    if self._datagrams:
                        self._drop_partial()
                    break
                self._dispatch(msg)
        except OSError as e:
            if not self._closed:
                log.warning("vehicle %s: receive error: %s", self.vehicle_id, e)
                return 0.1
        except Exception:  # never let one frame kill the link
            self._counters.bad_frames += 1
            log.exception("vehicle %s: receive loop error", self.vehicle_id)
        return 0.0

    def _unread_bytes(self) -> int:
        """Bytes waiting in a UDP link's socket, not yet read (0 for other links, or unknown)."""
        if not self._datagrams:
            return 0
        try:
            buf = fcntl.ioctl(self._conn.port.fileno(), termios.FIONREAD, b"\0\0\0\0")
            return int.from_bytes(buf, sys.byteorder)
        except (OSError, ValueError, AttributeError):
            return 0

    def _ack_may_be_unread(self, deadline: float) -> bool:
        """Past an ack's ``deadline``: whether it may still be among what has arrived and is not
        read yet (a starved receiver), so that the autopilot is not yet silent. True while the
        socket holds unread datagrams, for up to :data:`UNREAD_GRACE_S` past the deadline."""
        return self._clock() < deadline + UNREAD_GRACE_S and self._unread_bytes() > 0

    def _drop_partial(self) -> None:
        # UDP: a frame never spans datagrams, so bytes left once a datagram is parsed are a
        # truncated frame; drop them, or their header would swallow the next datagram's frame.
        mav = self._conn.mav
        if mav.buf_len() > 0:
            self._counters.bad_frames += 1
            mav.buf = bytearray()
            mav.buf_index = 0
            mav.expected_length = mavutil.mavlink.HEADER_LEN_V1 + 2

    def _dispatch(self, msg: Any) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            reason = str(getattr(msg, "reason", ""))
            if "signature" in reason.lower():
                self._counters.bad_signature += 1
            else:
                self._counters.bad_frames += 1
            log.debug("vehicle %s: bad frame (%s)", self.vehicle_id, reason)
            return
        if self._tlog is not None:
            self._tlog.write(msg.get_msgbuf())
        if msg.get_srcSystem() != self.sysid or msg.get_srcComponent() != self.compid:
            self._counters.foreign += 1
            return
        self._counters.received += 1
        try:
            handler = self._handlers.get(mtype)
            if handler is not None:
                handler(msg)
            elif self._tracker.handles(mtype):
                self._tracker.update(mtype, msg.to_dict())
            else:
                self._counters.unknown += 1
                if mtype not in self._warned_unknown:
                    self._warned_unknown.add(mtype)
                    log.debug("vehicle %s: no handler for %s (further ones not logged)", self.vehicle_id, mtype)
        except Exception as e:
            self._counters.handler_errors += 1
            log.warning("vehicle %s: handler for %s failed: %s", self.vehicle_id, mtype, e)

    def _decode_position(self, mtype: str, f: dict[str, Any], t: Telemetry) -> tuple[float, float] | None:
        if mtype == "GLOBAL_POSITION_INT":
            xy = linkmodel.decode_setpoint_global(self.geo, int(f["lat"]), int(f["lon"]))
        else:
            if not t.origin_set:
                return None
            xy = linkmodel.decode_setpoint_local(self.geo, self.flavour.name, f["x"], f["y"],
                                                 (t.origin_lat_e7, t.origin_lon_e7))
        return float(xy[0]), float(xy[1])

    def _on_ack(self, msg: Any) -> None:
        # an ACK the autopilot addressed to another system or component (a ground station on the
        # same link, through a MAVLink router) answers not ours: never take it for our command's
        target_sys, target_comp = int(getattr(msg, "target_system", 0)), int(getattr(msg, "target_component", 0))
        if (target_sys, target_comp) != (0, 0) and (target_sys, target_comp) != (self.gcs_sysid, self.gcs_compid):
            self._counters.foreign += 1
            return
        with self._ack_cond:
            self._ack_count += 1
            self._acks[int(msg.command)] = (self._ack_count, int(msg.result))
            self._ack_cond.notify_all()

    def _on_param_value(self, msg: Any) -> None:
        name = msg.param_id if isinstance(msg.param_id, str) else bytes(msg.param_id).decode("ascii", "replace")
        store_param(self._param_values, self._ack_cond, self.flavour, name, msg.param_value, msg.param_type)

    def read_params(self, names, timeout_s: float, done=None) -> dict[str, float]:
        """PARAM_REQUEST_READ for each of ``names`` (at once, and the missing ones again half way);
        the PARAM_VALUEs that came within ``timeout_s``."""
        def ask(which):
            self._send(*(self._conn.mav.param_request_read_encode(self.sysid, self.compid, n.encode(), -1)
                         for n in which))

        return read_params_with(ask, self._param_values, self._ack_cond, names, timeout_s, done, self._clock)

    # ------------------------------------------------------------------ send
    def _send(self, *msgs: Any) -> None:
        """Send ``msgs`` in one datagram (stream links: one write)."""
        mav = self._conn.mav
        with self._send_lock:
            bufs = []
            for msg in msgs:  # what MAVLink.send does per message: pack (signs), then sequence
                bufs.append(msg.pack(mav))
                mav.seq = (mav.seq + 1) % 256
                mav.total_packets_sent += 1
                mav.total_bytes_sent += len(bufs[-1])
            if self._tlog is not None:  # logged before it goes: a reply is never logged before it
                for msg in msgs:
                    self._tlog.write(msg.get_msgbuf())
            self._conn.write(b"".join(bufs))
            self._counters.sent += len(msgs)

    def _name(self, command: int) -> str:
        return MAV_CMD_NAMES.get(command, f"MAV_CMD {command}")

    def _rejected(self, name: str, result: int) -> CommandFailed:
        rname = MAV_RESULT_NAMES.get(result, str(result))
        return CommandFailed(f"vehicle {self.vehicle_id}: {name} rejected by sysid {self.sysid}: {rname}",
                             command=name, result=rname)

    def command_long(self, command: int, params: tuple[float, ...], name: str | None = None) -> None:
        """Send COMMAND_LONG, await its ACK; retry ``command_retries`` times on silence.

        Raises :class:`CommandFailed` (result != ACCEPTED) or :class:`CommandTimeout`.
        """
        name = name or self._name(command)
        p = list(params) + [0.0] * (7 - len(params))
        attempts = self.command_retries + 1
        for attempt in range(attempts):
            with self._ack_cond:
                seen = self._acks.get(command, (self._ack_count, None))[0]
                seen = max(seen, self._ack_count)
            if attempt:
                self._counters.command_retries += 1
            self._send(
                self._conn.mav.command_long_encode(self.sysid, self.compid, command, min(attempt, 255), *p[:7])
            )
            deadline = self._clock() + self.command_timeout_s
            with self._ack_cond:
                while True:
                    got = self._acks.get(command)
                    if got is not None and got[0] > seen:
                        result = got[1]
                        if result == _ACK_IN_PROGRESS:
                            seen = got[0]
                            deadline = self._clock() + self.command_timeout_s
                            continue
                        if result == 0:
                            return
                        raise self._rejected(name, result)
                    left = deadline - self._clock()
                    if left <= 0:
                        if self._ack_may_be_unread(deadline):
                            self._ack_cond.wait(0.05)
                            continue
                        break
                    self._ack_cond.wait(min(left, 0.05))
            log.debug("vehicle %s: no ack for %s (attempt %d/%d)", self.vehicle_id, name, attempt + 1, attempts)
        raise CommandTimeout(
            f"vehicle {self.vehicle_id}: no COMMAND_ACK for {name} from sysid {self.sysid} after {attempts} attempts",
            command=name,
            attempts=attempts,
        )

    def set_mode(self, mode: str) -> None:
        """DO_SET_MODE to a flavour mode name (e.g. ``"OFFBOARD"``, ``"GUIDED"``)."""
        self.command_long(MAV_CMD["DO_SET_MODE"], self.flavour.set_mode_params(mode), f"DO_SET_MODE {mode}")

    def arm(self) -> None:
        self.command_long(MAV_CMD["COMPONENT_ARM_DISARM"], (1.0,), "COMPONENT_ARM_DISARM arm")

    # ------------------------------------------------------------------ interface
    HEARTBEAT_ASK_AFTER_S = 0.1
    """How often :meth:`connect` looks whether the autopilot is heard, to ask for a heartbeat."""

    def connect(self, timeout_s: float) -> None:
        """Wait for the autopilot's heartbeat. An autopilot that streams from boot (PX4) is
        heard before its next 1 Hz heartbeat, which may be a second away: once a message of its
        own has come, the link asks for a heartbeat at once (MAV_CMD_REQUEST_MESSAGE, not waited
        for). An autopilot that sends nothing but heartbeats on a new link (ArduPilot) is never
        asked: until its first one comes, the link has nowhere to send."""
        beat = lambda t: math.isfinite(t.heartbeat_age_s)  # noqa: E731
        deadline = self._clock() + timeout_s
        asked = False
        while True:
            left = max(0.0, deadline - self._clock())
            t = self._tracker.wait_for(beat, left if asked else min(left, self.HEARTBEAT_ASK_AFTER_S))
            if t is not None or left <= 0:
                break
            if not asked and self._counters.received:
                self._send(self._conn.mav.command_long_encode(self.sysid, self.compid, self.REQUEST_MESSAGE, 0,
                                                              0.0, 0, 0, 0, 0, 0, 0))  # param1 0: HEARTBEAT
                asked = True
                log.debug("vehicle %s: heard, no heartbeat yet: asked for one", self.vehicle_id)
        if t is None:
            raise AutopilotTimeout(
                f"vehicle {self.vehicle_id}: no heartbeat from sysid {self.sysid} component {self.compid} "
                f"on {self.url} within {timeout_s:g} s"
            )
        self.flavour.check_heartbeat(t.autopilot, t.vehicle_type, f"vehicle {self.vehicle_id} on {self.url}")

    def set_rates(self, rates_hz: dict[str, float]) -> None:
        for name, rate in rates_hz.items():
            msg_id = getattr(mavutil.mavlink, f"MAVLINK_MSG_ID_{name.upper()}", None)
            if msg_id is None:
                raise ValueError(f"set_rates: unknown MAVLink message {name!r}")
            if not math.isfinite(rate):
                raise ValueError(f"set_rates: rate of {name} must be finite Hz, got {rate!r}")
            interval_us = -1.0 if rate < 0 else (0.0 if rate == 0 else 1e6 / rate)
            self.command_long(MAV_CMD["SET_MESSAGE_INTERVAL"], (float(msg_id), interval_us), f"SET_MESSAGE_INTERVAL {name}")

    def _build_setpoint(self, xy_mission, alt_m: float, time_boot_ms: int):
        xy = (float(xy_mission[0]), float(xy_mission[1]))
        if not (math.isfinite(xy[0]) and math.isfinite(xy[1]) and math.isfinite(alt_m)):
            raise ValueError(f"setpoint: expected finite east_m, north_m, alt_m, got {xy}, {alt_m!r}")
        tb = int(time_boot_ms) & 0xFFFFFFFF
        mav = self._conn.mav
        if self.setpoint_frame == "global_int":
            lat, lon = linkmodel.encode_setpoint_global(self.geo, xy)
            return mav.set_position_target_global_int_encode(
                tb, self.sysid, self.compid, FRAME_GLOBAL_INT, TYPE_MASK_POSITION,
                int(lat), int(lon), linkmodel.setpoint_alt_amsl(self.alt_ref_amsl_m, alt_m), 0, 0, 0, 0, 0, 0, 0, 0,
            )
        t = self._tracker.snapshot()
        if not t.origin_set:
            raise AutopilotError(
                f"vehicle {self.vehicle_id}: local_ned setpoint needs GPS_GLOBAL_ORIGIN, none received yet"
            )
        north, east = linkmodel.encode_setpoint_local(self.geo, self.flavour.name, xy, (t.origin_lat_e7, t.origin_lon_e7))
        down = linkmodel.setpoint_down_m(self.alt_ref_amsl_m, alt_m, t.origin_alt_mm)
        return mav.set_position_target_local_ned_encode(
            tb, self.sysid, self.compid, FRAME_LOCAL_NED, TYPE_MASK_POSITION,
            float(north), float(east), float(down), 0, 0, 0, 0, 0, 0, 0, 0,
        )

    def send_setpoint(self, xy_mission, alt_m: float, time_boot_ms: int = NO_TICK_MS) -> None:
        self._send(self._latest_setpoint.set(xy_mission, alt_m, time_boot_ms))
        self._setpoint_sent_s = time.monotonic()

    def _resend_setpoint(self) -> None:
        msg = self._latest_setpoint.message()  # (built again if the EKF origin moved)
        if msg is not None:
            self._send(msg)

    def _keepalive_setpoint(self) -> None:
        """The stream's beat: the last setpoint again, unless one went out within the stream's
        period. The mission's own setpoints (one a tick) then stand in for it, so the autopilot
        still hears one at least every two periods without getting each target twice: in a
        lockstep run on the mocks' 5x clock the stream alone was 50 setpoints a second a
        vehicle, beside the ticks' own, each parsed by the autopilot and the agent's host."""
        if self.keepalive_due() and time.monotonic() - self._setpoint_sent_s >= self._stream_period_s:
            self._resend_setpoint()

    def start_setpoint_stream(self, rate_hz: float) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"start_setpoint_stream: rate_hz must be > 0, got {rate_hz!r}")
        self.stop_setpoint_stream()
        self._stream_period_s = 1.0 / rate_hz
        self._stream = timer().every(f"setpoint-stream-{self.vehicle_id}", 1.0 / rate_hz,
                                    speaking_for(self._speaker, self._keepalive_setpoint))

    def stop_setpoint_stream(self) -> None:
        s, self._stream = self._stream, None
        if s is not None:
            s.stop()

    def set_spray(self, rate: float) -> None:
        cmd, params = self._spray_command(rate)
        self._settle_tick_ack()
        self.command_long(cmd, params)

    def _settle_tick_ack(self) -> None:
        """Before a spray command whose ACK is awaited: let the last one sent without waiting
        (a tick's, same command id) be answered or run out first. A COMMAND_ACK names only the
        command, so its late ACK, for rate X, would otherwise be taken for this one's, and a
        pump-off lost on a lossy link would count as accepted, the pump still at X. Its verdict
        goes to the log (a refusal of the old rate is not this command's)."""
        pending = self._tick_ack
        if pending is None:
            return
        try:
            while self.spray_ack_state() == "pending":
                with self._ack_cond:
                    self._ack_cond.wait(0.02)
        except CommandFailed as e:
            log.warning("vehicle %s: before the spray command: the last tick's was %s", self.vehicle_id, e)
        self._tick_ack = None  # superseded: this command's own ACK is awaited

    def _spray_command(self, rate: float) -> tuple[int, tuple[float, ...]]:
        if not math.isfinite(rate) or rate < 0:
            raise ValueError(f"set_spray: rate must be a finite non-negative units/s, got {rate!r}")
        return self.flavour.spray_command(rate, self.spray_cfg, self.pump_max_rate)

    def send_tick(self, rate: float, xy_mission, alt_m: float, time_boot_ms: int = NO_TICK_MS) -> None:
        """The spray COMMAND_LONG and the setpoint in one UDP datagram (two MAVLink frames, in
        that order), without waiting: the ACK of the previous tick's command is checked here
        (:class:`CommandFailed` if it was rejected; a missing one is counted, logged and made
        good by this tick's command). One datagram keeps the pair atomic: the vehicle never
        flies a setpoint without the spray command that goes with it."""
        self._check_tick_ack()
        spray, pending = self._spray_nowait(rate)
        sp = self._latest_setpoint.set(xy_mission, alt_m, time_boot_ms)
        self._send(spray, sp)
        self._setpoint_sent_s = time.monotonic()
        self._tick_ack = pending

    def _spray_nowait(self, rate: float):
        """The spray COMMAND_LONG for ``rate`` and what :attr:`_tick_ack` holds once it is sent."""
        cmd, params = self._spray_command(rate)
        p = list(params) + [0.0] * (7 - len(params))
        with self._ack_cond:
            seen = max(self._acks.get(cmd, (self._ack_count, None))[0], self._ack_count)
        return self._conn.mav.command_long_encode(self.sysid, self.compid, cmd, 0, *p[:7]), (cmd, seen, self._clock())

    def stop_spray_nowait(self) -> None:
        msg, pending = self._spray_nowait(0.0)
        self._send(msg)
        self._tick_ack = pending

    def spray_ack_state(self) -> str:
        pending = self._tick_ack
        if pending is None:
            return "none"
        cmd, seen, sent_at = pending
        deadline = sent_at + self.command_timeout_s
        with self._ack_cond:
            got = self._acks.get(cmd)
        if got is not None and got[0] > seen and got[1] != _ACK_IN_PROGRESS:
            self._tick_ack = None
            if got[1] != 0:
                raise self._rejected(self._name(cmd), got[1])
            return "acked"
        if self._clock() < deadline or self._ack_may_be_unread(deadline):
            return "pending"  # not yet due, or maybe not read yet
        self._tick_ack = None
        self._counters.command_retries += 1
        return "lost"

    def _check_tick_ack(self) -> None:
        """The verdict on the last spray command sent without waiting (a rejection raises); one
        still pending is superseded by the command about to go."""
        pending = self._tick_ack
        if self.spray_ack_state() == "lost":
            log.warning("vehicle %s: no COMMAND_ACK for %s within %.1f s (sent again with the next tick)",
                        self.vehicle_id, self._name(pending[0]), self.command_timeout_s)

    def hold(self) -> None:
        self.set_mode(self.flavour.hold_mode)

    def land(self) -> None:
        self.set_mode(self.flavour.land_mode)

    def rtl(self) -> None:
        self.set_mode(self.flavour.rtl_mode)

    def disarm(self) -> None:
        self.command_long(MAV_CMD["COMPONENT_ARM_DISARM"], (0.0,), "COMPONENT_ARM_DISARM disarm")

    def _gcs_heartbeat_once(self) -> None:
        if not self.keepalive_due():
            return
        # a GCS's, to either autopilot: ArduPilot's FS_GCS counts it, and PX4 sends STATUSTEXT (an arm
        # refusal's reason) only to a link that has heard a GCS heartbeat (an onboard controller's got
        # none, on PX4 SITL); so PX4's own data-link-loss failsafe (NAV_DLL_ACT) takes the agent for its GCS
        self._send(self._conn.mav.heartbeat_encode(MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE))

    def send_gcs_heartbeat(self, rate_hz: float = 1.0) -> None:
        if self._gcs_hb is None:
            self._gcs_hb = timer().every(f"gcs-heartbeat-{self.vehicle_id}", 1.0 / rate_hz,
                                   speaking_for(self._speaker, self._gcs_heartbeat_once))

    def telemetry(self) -> Telemetry:
        return self._tracker.snapshot()

    def wait_telemetry_after(self, time_boot_ms: int, timeout_s: float) -> Telemetry:
        return wait_position_resending(self, time_boot_ms, timeout_s, self._resend_setpoint)

    def telemetry_after_steps(self, time_boot_ms: int, timeout_s: float):
        # the re-send is one non-blocking sendto: the host loop's thread may make it
        return position_steps(self, time_boot_ms, timeout_s, self._resend_setpoint)

    @property
    def counters(self) -> LinkCounters:
        return self._counters

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.stop_setpoint_stream()
        hb, self._gcs_hb = self._gcs_hb, None
        if hb is not None:
            hb.stop()
        self._receiver.unregister(self._rx)
        try:
            self._conn.close()
        except OSError:
            pass
        if self._tlog is not None:
            self._tlog.close()


