"""The autopilot link interface used by the onboard agent, its typed errors and
the telemetry snapshot shared by every backend.

A backend (``pymavlink_backend``, ``mavsdk_backend``) talks to ONE autopilot
(system id + component id) and exposes a synchronous API. Positions cross this
interface in the mission frame: ``(east_m, north_m)`` from the mission origin,
altitudes in metres above the mission origin (relative altitude).

:class:`TelemetryTracker` is the part both backends share: it folds decoded
MAVLink messages (type name + field dict, already filtered by source) into a
:class:`Telemetry` snapshot and lets callers wait for lockstep stamps.
"""

from __future__ import annotations

import abc
import math
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

from sprayswarm.geo import offset_global_int

log = logging.getLogger(__name__)

__all__ = [
    "AutopilotError",
    "AutopilotTimeout",
    "CommandFailed",
    "CommandTimeout",
    "PreflightFailed",
    "UnsupportedAutopilot",
    "Telemetry",
    "LinkCounters",
    "TelemetryTracker",
    "AutopilotLink",
    "PreflightSequences",
    "MAV_RESULT_NAMES",
    "NO_TICK_MS",
    "LANDED_STATE_NAMES",
    "request_telemetry",
    "set_position_rate",
    "STARTUP_POSITION_HZ",
    "LOCKSTEP_POSITION_HZ",
]

NO_TICK_MS = 0xFFFFFFFF
"""time_boot_ms of setpoints that are not a lockstep tick (pre-flight, hold): a lockstep mock
advances only on a setpoint stamped with its current mission ms, which this never is."""

MAV_RESULT_NAMES = {
    0: "ACCEPTED",
    1: "TEMPORARILY_REJECTED",
    2: "DENIED",
    3: "UNSUPPORTED",
    4: "FAILED",
    5: "IN_PROGRESS",
    6: "CANCELLED",
    7: "COMMAND_LONG_ONLY",
    8: "COMMAND_INT_ONLY",
    9: "COMMAND_UNSUPPORTED_MAV_FRAME",
}
LANDED_STATE_NAMES = {0: "undefined", 1: "on_ground", 2: "in_air", 3: "takeoff", 4: "landing"}


# --------------------------------------------------------------------------- errors
class AutopilotError(RuntimeError):
    """Base of every autopilot-link error. Messages are one line."""


class AutopilotTimeout(AutopilotError, TimeoutError):
    """The autopilot did not answer (no heartbeat, not ready, no telemetry) in time."""


class CommandTimeout(AutopilotError, TimeoutError):
    """A COMMAND_LONG got no COMMAND_ACK after all retries."""

    def __init__(self, message: str, command: str = "", attempts: int = 0):
        super().__init__(message)
        self.command = command
        self.attempts = attempts


class CommandFailed(AutopilotError):
    """A COMMAND_LONG was acknowledged with a result other than ACCEPTED."""

    def __init__(self, message: str, command: str = "", result: str = ""):
        super().__init__(message)
        self.command = command
        self.result = result


class PreflightFailed(AutopilotError):
    """The pre-flight sequence did not end airborne in the control mode."""


class UnsupportedAutopilot(AutopilotError, ValueError):
    """The backend cannot drive this autopilot flavour or feature."""


# --------------------------------------------------------------------------- telemetry
@dataclass(frozen=True)
class Telemetry:
    """One snapshot of what the agent knows about its vehicle.

    ``position_xy_m`` is ``p_i`` in the mission frame (east_m, north_m), decoded from
    GLOBAL_POSITION_INT (setpoint_frame global_int) or LOCAL_POSITION_NED + the
    vehicle's EKF origin (local_ned); ``position_time_boot_ms`` is that message's stamp
    (mission ms in lockstep). ``velocity_xy_mps`` is ``ṗ_i`` (east, north) from
    LOCAL_POSITION_NED float32.
    """

    position_xy_m: tuple[float, float] | None = None
    position_time_boot_ms: int | None = None
    velocity_xy_mps: tuple[float, float] | None = None
    velocity_time_boot_ms: int | None = None
    alt_m: float | None = None
    """Altitude above the mission origin / home, metres (relative_alt or −z)."""
    mode: str = "UNKNOWN"
    custom_mode: int | None = None
    armed: bool = False
    landed_state: str = "undefined"
    battery_pct: float | None = None
    sys_status_seen: bool = False
    """A SYS_STATUS arrived (the battery, and the health the checklist reads)."""
    gps_fix: int = 0
    """GPS_RAW_INT fix_type (3 = 3D fix)."""
    home_set: bool = False
    home_alt_amsl_m: float | None = None
    home_lat_e7: int | None = None
    home_lon_e7: int | None = None
    origin_set: bool = False
    origin_lat_e7: int | None = None
    origin_lon_e7: int | None = None
    origin_alt_mm: int | None = None
    origin_source: str = ""
    """Where the EKF origin came from: "GPS_GLOBAL_ORIGIN", or "HOME_POSITION" (home's lat/lon
    less its local x/y/z: PX4 sends GPS_GLOBAL_ORIGIN only when the origin changes)."""
    servo_raw_us: tuple[int, ...] = ()
    """SERVO_OUTPUT_RAW servo1..16 (µs), index 0 = output 1."""
    actuator_outputs: tuple[float, ...] = ()
    """ACTUATOR_OUTPUT_STATUS actuator values, index 0 = output 1."""
    outputs_time_s: float | None = None
    """Clock time (``clock()``) of the newest output report."""
    heartbeat_age_s: float = float("inf")
    status_texts: tuple[str, ...] = ()
    """The most recent STATUSTEXT messages, oldest first."""


@dataclass
class LinkCounters:
    """Link health counters. Every bad frame is counted here, never raised."""

    received: int = 0
    sent: int = 0
    bad_frames: int = 0
    bad_signature: int = 0
    foreign: int = 0
    """Messages from another system/component (ignored)."""
    unknown: int = 0
    """Messages of a type without a handler."""
    handler_errors: int = 0
    command_retries: int = 0
    setpoint_resends: int = 0
    """Lockstep: the stamped setpoint sent again while its step's telemetry was overdue."""

    def snapshot(self) -> dict[str, int]:
        return dict(self.__dict__)


ModeDecoder = Callable[[int, int], str]
PositionDecoder = Callable[[str, dict[str, Any], Telemetry], tuple[float, float] | None]


class TelemetryTracker:
    """Thread-safe fold of decoded messages into a :class:`Telemetry` snapshot.

    ``decode_mode(base_mode, custom_mode) -> name`` comes from the flavour;
    ``decode_position(msg_type, fields, telem)`` returns the mission-frame position
    if ``msg_type`` is the frame's position message (else ``None``). ``clock`` is a
    monotonic seconds source (injected).
    """

    POSITION_TYPES = ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED")

    def __init__(
        self,
        decode_mode: ModeDecoder,
        decode_position: PositionDecoder,
        position_msg: str,
        clock: Callable[[], float] = time.monotonic,
        max_status_texts: int = 32,
        on_status_text: Callable[[int, str], None] | None = None,
    ):
        self._decode_mode = decode_mode
        self._decode_position = decode_position
        self.position_msg = position_msg
        self._clock = clock
        self._t = Telemetry()
        self._last_hb: float | None = None
        self._texts: deque[str] = deque(maxlen=max_status_texts)
        self._chunks: dict[int, dict[int, str]] = {}  # STATUSTEXT id -> chunk_seq -> text
        self._cond = threading.Condition()
        self._on_status_text = on_status_text
        self._handlers: dict[str, Callable[[dict[str, Any]], dict[str, Any]]] = {
            "HEARTBEAT": self._heartbeat,
            "GLOBAL_POSITION_INT": self._global_position,
            "LOCAL_POSITION_NED": self._local_position,
            "GPS_GLOBAL_ORIGIN": self._origin,
            "HOME_POSITION": self._home,
            "GPS_RAW_INT": lambda f: {"gps_fix": int(f["fix_type"])},
            "SERVO_OUTPUT_RAW": self._servo_outputs,
            "ACTUATOR_OUTPUT_STATUS": self._actuator_outputs,
            "SYS_STATUS": self._sys_status,
            "BATTERY_STATUS": self._battery_status,
            "EXTENDED_SYS_STATE": self._ext_state,
            "STATUSTEXT": self._statustext,
        }

    # -- folding -------------------------------------------------------------
    def handles(self, msg_type: str) -> bool:
        return msg_type in self._handlers

    def update(self, msg_type: str, fields: dict[str, Any]) -> None:
        """Fold one message (from the right source) into the snapshot. May raise
        ``KeyError``/``ValueError`` for a malformed field dict (the caller counts it)."""
        handler = self._handlers[msg_type]
        with self._cond:
            changes = handler(fields)
            if changes:
                self._t = replace(self._t, **changes)
            if msg_type in self.POSITION_TYPES:
                pos = self._decode_position(msg_type, fields, self._t)
                if pos is not None and msg_type == self.position_msg:
                    self._t = replace(
                        self._t, position_xy_m=pos, position_time_boot_ms=int(fields["time_boot_ms"])
                    )
            self._cond.notify_all()

    def _heartbeat(self, f: dict[str, Any]) -> dict[str, Any]:
        self._last_hb = self._clock()
        base_mode = int(f["base_mode"])
        custom = int(f["custom_mode"])
        return {
            "mode": self._decode_mode(base_mode, custom),
            "custom_mode": custom,
            "armed": bool(base_mode & 128),  # MAV_MODE_FLAG_SAFETY_ARMED
        }

    @staticmethod
    def _global_position(f: dict[str, Any]) -> dict[str, Any]:
        return {"alt_m": int(f["relative_alt"]) / 1000.0}

    @staticmethod
    def _local_position(f: dict[str, Any]) -> dict[str, Any]:
        # NED: vx north, vy east (float32 on the wire; already float here)
        return {
            "velocity_xy_mps": (float(f["vy"]), float(f["vx"])),
            "velocity_time_boot_ms": int(f["time_boot_ms"]),
        }

    @staticmethod
    def _lat_lon(lat_e7: int, lon_e7: int, what: str) -> tuple[int, int]:
        """``(lat_e7, lon_e7)`` if they are a place on Earth; ``ValueError`` otherwise (the
        message is dropped and counted, and the snapshot keeps its last good origin)."""
        if not (abs(lat_e7) <= 900_000_000 and abs(lon_e7) <= 1_800_000_000):
            raise ValueError(f"{what}: latitude/longitude {lat_e7}/{lon_e7} (1e-7 deg) "
                             "outside ±90/±180 degrees")
        return lat_e7, lon_e7

    @classmethod
    def _origin(cls, f: dict[str, Any]) -> dict[str, Any]:
        lat, lon = cls._lat_lon(int(f["latitude"]), int(f["longitude"]), "GPS_GLOBAL_ORIGIN")
        return {
            "origin_set": True,
            "origin_lat_e7": lat,
            "origin_lon_e7": lon,
            "origin_alt_mm": int(f["altitude"]),
            "origin_source": "GPS_GLOBAL_ORIGIN",
        }

    def _home(self, f: dict[str, Any]) -> dict[str, Any]:
        lat, lon = self._lat_lon(int(f["latitude"]), int(f["longitude"]), "HOME_POSITION")
        alt_mm = int(f["altitude"])
        out: dict[str, Any] = {"home_set": True, "home_alt_amsl_m": alt_mm / 1000.0,
                               "home_lat_e7": lat, "home_lon_e7": lon}
        if self._t.origin_source != "GPS_GLOBAL_ORIGIN":
            # home sits at local (x north, y east, z down) from the EKF origin
            x, y, z = float(f["x"]), float(f["y"]), float(f["z"])
            if all(map(math.isfinite, (x, y, z))):
                # a local x/y that puts the origin off the globe (fuzzed, or corrupt) is dropped
                o_lat, o_lon = self._lat_lon(*offset_global_int(lat, lon, -x, -y), "HOME_POSITION's origin")
                out.update(origin_set=True, origin_lat_e7=o_lat, origin_lon_e7=o_lon,
                           origin_alt_mm=int(round(alt_mm + 1000.0 * z)), origin_source="HOME_POSITION")
        return out

    def _servo_outputs(self, f: dict[str, Any]) -> dict[str, Any]:
        if int(f.get("port", 0)) != 0:
            return {}
        raw = tuple(int(f.get(f"servo{k}_raw", 0)) for k in range(1, 17))
        return {"servo_raw_us": raw, "outputs_time_s": self._clock()}

    def _actuator_outputs(self, f: dict[str, Any]) -> dict[str, Any]:
        n = int(f["active"]).bit_length()
        return {"actuator_outputs": tuple(float(v) for v in list(f["actuator"])[:n]),
                "outputs_time_s": self._clock()}

    @staticmethod
    def _sys_status(f: dict[str, Any]) -> dict[str, Any]:
        pct = int(f["battery_remaining"])
        return {"battery_pct": float(pct), "sys_status_seen": True} if pct >= 0 else {"sys_status_seen": True}

    @staticmethod
    def _battery_status(f: dict[str, Any]) -> dict[str, Any]:
        pct = int(f["battery_remaining"])
        return {"battery_pct": float(pct)} if pct >= 0 else {}

    @staticmethod
    def _ext_state(f: dict[str, Any]) -> dict[str, Any]:
        return {"landed_state": LANDED_STATE_NAMES.get(int(f["landed_state"]), "undefined")}

    STATUSTEXT_LEN = 50
    """Characters in one STATUSTEXT; a longer text comes in chunks with one ``id``."""

    def _statustext(self, f: dict[str, Any]) -> dict[str, Any]:
        text = f["text"]
        if isinstance(text, (bytes, bytearray)):
            text = bytes(text).split(b"\0", 1)[0].decode("utf-8", "replace")
        text = str(text).rstrip("\0")
        sid = int(f.get("id", 0) or 0)
        if sid:  # MAVLink 2 chunks (PX4's long texts): join them; a short chunk ends the text
            parts = self._chunks.setdefault(sid, {})
            parts[int(f.get("chunk_seq", 0) or 0)] = text
            if len(text) >= self.STATUSTEXT_LEN and len(parts) < 16:
                while len(self._chunks) > 8:  # a text whose last chunk was lost
                    self._chunks.pop(next(iter(self._chunks)))
                return {}
            text = "".join(parts[k] for k in sorted(parts))
            del self._chunks[sid]
        text = text.rstrip()  # PX4 ends texts that are also events with a tab
        severity = int(f.get("severity", 6))
        self._texts.append(text)
        log.info("autopilot: %s", text, extra={"severity": severity})
        if self._on_status_text is not None:
            try:
                self._on_status_text(severity, text)
            except Exception:  # a user callback must not kill the receive thread
                log.exception("status-text callback failed")
        return {"status_texts": tuple(self._texts)}

    # -- reading -------------------------------------------------------------
    def snapshot(self) -> Telemetry:
        with self._cond:
            age = float("inf") if self._last_hb is None else self._clock() - self._last_hb
            return replace(self._t, heartbeat_age_s=age)

    def wait_for(self, predicate: Callable[[Telemetry], bool], timeout_s: float) -> Telemetry | None:
        """Block until ``predicate(snapshot)`` holds; ``None`` on timeout."""
        deadline = self._clock() + timeout_s
        with self._cond:
            while True:
                t = self.snapshot()
                if predicate(t):
                    return t
                left = deadline - self._clock()
                if left <= 0:
                    return None
                self._cond.wait(min(left, 0.05))

    def wait_after(self, time_boot_ms: int, timeout_s: float) -> Telemetry | None:
        """Block until position AND velocity stamped ``>= time_boot_ms`` arrived."""

        def fresh(t: Telemetry) -> bool:
            return (
                t.position_time_boot_ms is not None
                and t.position_time_boot_ms >= time_boot_ms
                and t.velocity_time_boot_ms is not None
                and t.velocity_time_boot_ms >= time_boot_ms
            )

        return self.wait_for(fresh, timeout_s)


# --------------------------------------------------------------------------- interface
class AutopilotLink(abc.ABC):
    """One agent's link to its autopilot. Synchronous; thread-safe where noted.

    Mission-frame arguments: ``xy_mission = (east_m, north_m)`` from the mission origin,
    ``alt_m`` above the mission origin. Every command waits for its COMMAND_ACK and
    raises :class:`CommandFailed` / :class:`CommandTimeout`.
    """

    @abc.abstractmethod
    def connect(self, timeout_s: float) -> None:
        """Wait for a HEARTBEAT from the configured sysid/compid, else :class:`AutopilotTimeout`."""

    @abc.abstractmethod
    def set_rates(self, rates_hz: dict[str, float]) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL (511) per message name → rate (Hz; 0 = default, <0 = off)."""

    @abc.abstractmethod
    def wait_ready(self, timeout_s: float) -> Telemetry:
        """Wait for a 3D GPS fix, the EKF origin (GPS_GLOBAL_ORIGIN) and HOME_POSITION."""

    @abc.abstractmethod
    def preflight(
        self, takeoff_alt_m: float, hold_xy: tuple[float, float], stream_setpoint: bool = True
    ) -> Telemetry:
        """Flavour's pre-flight: ends armed, airborne at ``takeoff_alt_m`` (relative), in the
        position-control mode, holding ``hold_xy``. ``stream_setpoint`` keeps the keep-alive
        setpoint stream running afterwards (PX4 proof of life)."""

    @abc.abstractmethod
    def send_setpoint(self, xy_mission: tuple[float, float], alt_m: float, time_boot_ms: int = NO_TICK_MS) -> None:
        """Send one position target in the mission frame (frame from ``run.setpoint_frame``).

        In lockstep, ``time_boot_ms`` is the tick's mission ms (the mock steps once on it); the
        keep-alive stream re-sends the same stamp, which never matches a later tick."""

    @abc.abstractmethod
    def start_setpoint_stream(self, rate_hz: float) -> None:
        """Re-send the latest setpoint at ``rate_hz`` from a thread until stopped."""

    @abc.abstractmethod
    def stop_setpoint_stream(self) -> None:
        """Stop the keep-alive stream (idempotent)."""

    @abc.abstractmethod
    def set_spray(self, rate: float) -> None:
        """Command the pump to ``rate`` neutralizer units/s (positive; ``u_i`` of the paper)."""

    def stop_spray(self) -> None:
        """Spray rate 0."""
        self.set_spray(0.0)

    def send_tick(self, rate: float, xy_mission: tuple[float, float], alt_m: float,
                  time_boot_ms: int = NO_TICK_MS) -> None:
        """One control tick's outputs: the spray command for ``rate``, then the setpoint.

        This default waits for the spray command's ACK (:meth:`set_spray`). A backend may
        instead send both at once and check the ACK on the next call (see the pymavlink one)."""
        self.set_spray(rate)
        self.send_setpoint(xy_mission, alt_m, time_boot_ms)

    @abc.abstractmethod
    def hold(self) -> None:
        """Hold position (PX4 AUTO.LOITER, ArduPilot BRAKE)."""

    @abc.abstractmethod
    def land(self) -> None:
        """Land at the current position."""

    @abc.abstractmethod
    def rtl(self) -> None:
        """Return to launch."""

    @abc.abstractmethod
    def disarm(self) -> None:
        """Disarm (the autopilot refuses in flight)."""

    @abc.abstractmethod
    def send_gcs_heartbeat(self, rate_hz: float = 1.0) -> None:
        """Start the GCS HEARTBEAT thread (MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID)."""

    @abc.abstractmethod
    def telemetry(self) -> Telemetry:
        """The latest snapshot (thread-safe)."""

    @abc.abstractmethod
    def wait_telemetry_after(self, time_boot_ms: int, timeout_s: float) -> Telemetry:
        """Block until position and velocity stamped ``>= time_boot_ms`` arrived."""

    @property
    @abc.abstractmethod
    def counters(self) -> LinkCounters:
        """Link health counters."""

    @abc.abstractmethod
    def close(self) -> None:
        """Stop threads and close the connection (idempotent)."""

    def __enter__(self) -> "AutopilotLink":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def request_telemetry(link: "AutopilotLink", position_hz: float) -> None:
    """Ask for every stream the agent reads, each ACK checked (:class:`CommandFailed` /
    :class:`CommandTimeout` if one is refused): ArduPilot sends nothing on a new link but
    HEARTBEAT and STATUSTEXT until asked. Streams the agent does not read are switched off
    (interval -1), as a companion computer should, since parsing them costs CPU; an autopilot
    that refuses that is only logged."""
    link.set_rates({"GPS_RAW_INT": 1, "LOCAL_POSITION_NED": position_hz, "GLOBAL_POSITION_INT": position_hz,
                    "SYS_STATUS": 2, "HOME_POSITION": 1, "EXTENDED_SYS_STATE": 2,
                    link.flavour.output_message: 2})
    for name in ("ATTITUDE", "VFR_HUD"):
        try:
            link.set_rates({name: -1})
        except AutopilotError as e:
            log.warning("%s (that stream stays on)", e)


def set_position_rate(link: "AutopilotLink", position_hz: float) -> None:
    """Change the rate of the two position streams :func:`request_telemetry` asked for; a
    refusal is only logged (the streams go on at the rate asked before)."""
    try:
        link.set_rates({"LOCAL_POSITION_NED": position_hz, "GLOBAL_POSITION_INT": position_hz})
    except AutopilotError as e:
        log.warning("%s (the position streams stay at their rate)", e)


STARTUP_POSITION_HZ = 10.0
"""A lockstep agent's position streams until the mission starts: the pre-flight checks, the
climb and the mission's start each wait for a position report, at most 0.1 s late."""
LOCKSTEP_POSITION_HZ = 2.0
"""... and once it runs: the mock sends the position right after each step, so the periodic
stream only keeps the link alive (each report costs every agent a parse)."""

RESEND_AFTER_S = 0.25
"""``wait_telemetry_after`` sends the latest setpoint again after this long without it (s)."""


def wait_position_resending(link, time_boot_ms: int, timeout_s: float, resend: Callable[[], None]) -> Telemetry:
    """The lockstep wait of both backends: position and velocity stamped ``>= time_boot_ms``;
    every :data:`RESEND_AFTER_S` without them, ``resend()`` the latest (stamped) setpoint.
    Over UDP either half of a step can be lost: a lost setpoint makes the autopilot step when
    the copy arrives, lost telemetry makes the mock send it again (a repeat of the stamp it
    just stepped on), so a lost datagram costs ``RESEND_AFTER_S``, not the whole timeout of
    every agent waiting on this one. :class:`AutopilotTimeout` after ``timeout_s``."""
    deadline = link._clock() + timeout_s
    while True:
        t = link._tracker.wait_after(time_boot_ms, max(0.0, min(RESEND_AFTER_S, deadline - link._clock())))
        if t is not None:
            return t
        if link._clock() >= deadline:
            raise AutopilotTimeout(
                f"vehicle {link.vehicle_id}: no position stamped >= {time_boot_ms} ms within {timeout_s:g} s")
        link._counters.setpoint_resends += 1
        resend()


# --------------------------------------------------------------------------- pre-flight
class PreflightSequences:
    """The flavours' pre-flight sequences, shared by every backend.

    Needs from the backend: ``set_mode(name)``, ``arm()``, ``command_long(cmd, params, name)``,
    ``send_setpoint``, ``start_setpoint_stream``, ``stop_setpoint_stream``, ``_tracker``,
    ``_clock``, ``flavour``, ``vehicle_id`` and a ``preflight_log`` list.
    """

    NAV_TAKEOFF = 22
    REQUEST_MESSAGE = 512
    MSG_ID = {"HOME_POSITION": 242, "GPS_GLOBAL_ORIGIN": 49}
    READY_REQUEST_EVERY_S = 2.0

    def ready_missing(self, t: Telemetry) -> list[str]:
        """What :meth:`wait_ready` still waits for. The EKF origin matters only to local NED
        setpoints; with global ones the vehicle's own origin never enters the mission frame."""
        missing = [n for n, ok in (("3D GPS fix (GPS_RAW_INT)", t.gps_fix >= 3), ("HOME_POSITION", t.home_set),
                                   ("SYS_STATUS", t.sys_status_seen)) if not ok]
        if self.setpoint_frame == "local_ned" and not t.origin_set:
            missing.append("EKF origin (GPS_GLOBAL_ORIGIN or HOME_POSITION)")
        return missing

    def wait_ready(self, timeout_s: float) -> Telemetry:
        """Wait for a 3D fix, HOME_POSITION and a SYS_STATUS (the checklist reads the battery from
        it), and the EKF origin for local NED setpoints.

        Streams must have been asked for (:meth:`set_rates`): ArduPilot sends nothing unasked.
        HOME_POSITION (and GPS_GLOBAL_ORIGIN) is also asked for with MAV_CMD_REQUEST_MESSAGE
        every :data:`READY_REQUEST_EVERY_S` while missing: an autopilot that sends them only when
        they change (PX4's origin) has sent them long before a companion computer that rebooted
        connects. The origin then comes from HOME_POSITION's lat/lon less its local x/y/z."""
        deadline = self._clock() + timeout_s
        while True:
            t = self._tracker.snapshot()
            missing = self.ready_missing(t)
            if not missing:
                return t
            left = deadline - self._clock()
            if left <= 0:
                raise AutopilotTimeout(
                    f"vehicle {self.vehicle_id}: not ready within {timeout_s:g} s, missing {', '.join(missing)}")
            name = ("HOME_POSITION" if not t.home_set else
                    "GPS_GLOBAL_ORIGIN" if self.setpoint_frame == "local_ned" and not t.origin_set else None)
            if name is not None:
                try:
                    self.command_long(self.REQUEST_MESSAGE, (float(self.MSG_ID[name]),), f"REQUEST_MESSAGE {name}")
                except AutopilotError as e:  # refused before the fix, or unsupported: the stream may still come
                    log.debug("vehicle %s: %s", self.vehicle_id, e)
            self._tracker.wait_for(lambda t: not self.ready_missing(t),
                                   min(self.READY_REQUEST_EVERY_S, max(0.0, deadline - self._clock())))

    def _wait_airborne(self, alt_m: float, mode: str | None, timeout_s: float) -> Telemetry:
        tol = max(0.3, 0.05 * alt_m)

        def up(t: Telemetry) -> bool:
            return t.armed and (mode is None or t.mode == mode) and t.alt_m is not None and t.alt_m >= alt_m - tol

        t = self._tracker.wait_for(up, timeout_s)
        if t is None:
            s = self._tracker.snapshot()
            raise PreflightFailed(
                f"vehicle {self.vehicle_id}: not airborne at {alt_m:g} m in {mode or 'any mode'} within "
                f"{timeout_s:g} s (mode {s.mode}, armed {s.armed}, alt {s.alt_m})"
            )
        return t

    REASON_WINDOW = 8
    """STATUSTEXTs before a refusal that may carry its reason (PX4 reports its failed checks
    when they fail, and answers an arm request only "Resolve system health failures first")."""

    def _retry_refused(self, step: str, fn: Callable[[], None], deadline: float, retry_s: float) -> None:
        """Run ``fn`` until accepted; each refusal's STATUSTEXT reasons are logged and kept. A
        command that goes unanswered is sent again the same way, until ``deadline``; the error
        then carries the autopilot's own words, not only the result code."""
        reasons: list[str] = []
        while True:
            texts = self._tracker.snapshot().status_texts
            before = list(texts[-self.REASON_WINDOW:])
            try:
                fn()
                return
            except (CommandFailed, CommandTimeout) as e:
                time.sleep(0.2)  # the STATUSTEXT reason follows the ack
                now_texts = list(self._tracker.snapshot().status_texts)
                new = now_texts[len(texts):] if len(now_texts) >= len(texts) else now_texts
                reasons = [r for r in dict.fromkeys(before + new) if r] or [getattr(e, "result", "") or str(e)]
                for r in new or [reasons[-1]]:
                    self.preflight_log.append(f"{step} refused: {r}")
                    log.warning("vehicle %s: %s refused: %s", self.vehicle_id, step, r)
                if self._clock() + retry_s > deadline:
                    raise PreflightFailed(
                        f"vehicle {self.vehicle_id}: {step} refused until timeout; the autopilot said: "
                        + "; ".join(reasons[-4:])) from None
                time.sleep(retry_s)

    def _takeoff(self, alt_m: float) -> None:
        home = self._tracker.snapshot().home_alt_amsl_m
        p7 = self.flavour.takeoff_param7(alt_m, home)
        self.command_long(self.NAV_TAKEOFF, (0.0, 0.0, 0.0, float("nan"), 0.0, 0.0, p7), "NAV_TAKEOFF")
        self.preflight_log.append(f"takeoff param7 {p7:g}")

    def preflight(
        self,
        takeoff_alt_m: float,
        hold_xy: tuple[float, float],
        stream_setpoint: bool = True,
        *,
        stream_rate_hz: float = 10.0,
        timeout_s: float = 30.0,
        retry_s: float = 0.5,
    ) -> Telemetry:
        """Run the flavour's pre-flight (see :meth:`AutopilotLink.preflight`).

        PX4 ("offboard"): stream the hold setpoint, at the take-off altitude, at >= 5 Hz for
        1.2 s, OFFBOARD, then arm (each retried while refused: "heading estimate not stable"
        comes first on a fresh PX4). Armed in OFFBOARD, PX4 climbs to the streamed setpoint.
        No NAV_TAKEOFF: PX4's navigator reads finite param5/6 as the take-off latitude and
        longitude, and AUTO.TAKEOFF would need OFFBOARD again afterwards.
        ArduPilot ("guided"): GUIDED and arm, each retried while refused (EKF origin, pre-arm
        checks), NAV_TAKEOFF with a relative param7, then the hold setpoint.
        """
        if not (math.isfinite(takeoff_alt_m) and takeoff_alt_m > 0):
            raise ValueError(f"preflight: takeoff_alt_m must be > 0 m, got {takeoff_alt_m!r}")
        deadline = self._clock() + timeout_s
        mode = self.flavour.control_mode
        left = lambda: max(1.0, deadline - self._clock())  # noqa: E731
        if self.flavour.preflight_kind == "offboard":
            self.send_setpoint(hold_xy, takeoff_alt_m, NO_TICK_MS)
            self.start_setpoint_stream(max(stream_rate_hz, 5.0))
            t_end = self._clock() + 1.2
            while self._clock() < t_end:
                time.sleep(0.05)
            self._retry_refused("mode", lambda: self.set_mode(mode), deadline, retry_s)
            self.preflight_log.append(f"mode {mode}")
            self._retry_refused("arm", self.arm, deadline, retry_s)
            self.preflight_log.append("armed")
            t = self._wait_airborne(takeoff_alt_m, mode, left())
        elif self.flavour.preflight_kind == "guided":
            self._retry_refused("mode", lambda: self.set_mode(mode), deadline, retry_s)
            self.preflight_log.append(f"mode {mode}")
            self._retry_refused("arm", self.arm, deadline, retry_s)
            self.preflight_log.append("armed")
            self._takeoff(takeoff_alt_m)
            t = self._wait_airborne(takeoff_alt_m, mode, left())
            self.send_setpoint(hold_xy, takeoff_alt_m, NO_TICK_MS)
            if stream_setpoint:
                self.start_setpoint_stream(stream_rate_hz)
        else:
            raise PreflightFailed(f"vehicle {self.vehicle_id}: unknown pre-flight kind {self.flavour.preflight_kind!r}")
        if not stream_setpoint:
            self.stop_setpoint_stream()
        self.preflight_log.append("airborne")
        return t
