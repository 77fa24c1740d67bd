"""The telemetry snapshot shared by every backend, and :class:`TelemetryTracker`, which folds
decoded MAVLink messages (type name + field dict, already filtered by source) into it and lets
callers wait for lockstep stamps."""

from __future__ import annotations

import math
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from dataclasses import fields as dataclass_fields
from typing import Any

from sprayswarm import localframe


log = logging.getLogger(__name__)

MAV_SEVERITY_WARNING = 4

NO_TICK_MS = 0xFFFFFFFF
"""time_boot_ms of setpoints that are not a lockstep tick (pre-flight, hold): a lockstep mock
advances only on a setpoint stamped with its current mission ms, which this never is."""

LANDED_STATE_NAMES = {0: "undefined", 1: "on_ground", 2: "in_air", 3: "takeoff", 4: "landing"}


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
    """Altitude above the link's altitude reference, metres: GLOBAL_POSITION_INT's AMSL ``alt``
    less the reference (:meth:`TelemetryTracker.set_alt_reference`; the mission origin's
    altitude until one is set). Without a reference (a bare tracker), ``relative_alt``: above
    home, which PX4 moves in flight."""
    alt_amsl_m: float | None = None
    """GLOBAL_POSITION_INT's AMSL altitude, metres."""
    mode: str = "UNKNOWN"
    custom_mode: int | None = None
    armed: bool = False
    autopilot: int | None = None  # the heartbeat's MAV_AUTOPILOT
    vehicle_type: int | None = None  # the heartbeat's MAV_TYPE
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
    problem_texts: tuple[tuple[str, float], ...] = ()
    """The distinct STATUSTEXTs of severity WARNING or worse, with the clock time each was last
    seen, oldest first: PX4 names a failed health check once, when it starts failing, and then
    refuses to arm with only "Resolve system health failures first"."""


_TELEMETRY_FIELDS = frozenset(f.name for f in dataclass_fields(Telemetry))


def _with(t: Telemetry, changes: dict[str, Any]) -> Telemetry:
    """``dataclasses.replace(t, **changes)`` without its ``__init__`` call: a snapshot is made
    for every message and every wake of a wait (about 17 µs against 2.5 µs here). ``changes``
    may only name fields (a typo raises ``TypeError``, as ``replace`` does)."""
    bad = changes.keys() - _TELEMETRY_FIELDS
    if bad:
        raise TypeError(f"Telemetry has no field(s) {sorted(bad)}")
    new = object.__new__(Telemetry)
    d = new.__dict__
    d.update(t.__dict__)
    d.update(changes)
    return new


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
    no_position: int = 0
    """GLOBAL_POSITION_INT reports of all zeros passed over (ArduCopter's before its first fix)."""

    def snapshot(self) -> dict[str, int]:
        return dict(self.__dict__)


ModeDecoder = Callable[[int, int], str]
PositionDecoder = Callable[[str, dict[str, Any], Telemetry], tuple[float, float] | None]


class TelemetryTracker:
    """Thread-safe fold of decoded messages into a :class:`Telemetry` snapshot.

    ``decode_mode(base_mode, custom_mode) -> name`` comes from the flavour;
    ``decode_position(msg_type, fields, telem)`` returns the mission-frame position
    if ``msg_type`` is the frame's position message (else ``None``). ``clock`` is a
    monotonic seconds source (injected). ``mission_alt0_m`` is the mission origin's AMSL
    altitude (``geo.origin_alt_m``), which :attr:`Telemetry.alt_m` is measured from until
    :meth:`set_alt_reference` sets another. ``local_frame`` is the autopilot's own map
    (:func:`sprayswarm.localframe.for_flavour`), on which an EKF origin is found from
    HOME_POSITION when GPS_GLOBAL_ORIGIN has not come. ``counters``: the link's, where the
    reports passed over are counted (a tracker of its own without one).
    """

    POSITION_TYPES = ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED")
    MAX_PROBLEM_TEXTS = 16

    def __init__(
        self,
        decode_mode: ModeDecoder,
        decode_position: PositionDecoder,
        position_msg: str,
        clock: Callable[[], float] = time.monotonic,
        max_status_texts: int = 32,
        on_status_text: Callable[[int, str], None] | None = None,
        mission_alt0_m: float | None = None,
        *,
        local_frame: localframe.LocalFrame,
        counters: LinkCounters | None = None,
    ):
        self._decode_mode = decode_mode
        self._alt_ref_m = None if mission_alt0_m is None else float(mission_alt0_m)
        self._decode_position = decode_position
        self.position_msg = position_msg
        self._clock = clock
        self._local_frame = local_frame  # the autopilot's map, to find its EKF origin from HOME_POSITION
        self._t = Telemetry()
        self._last_hb: float | None = None
        self._texts: deque[str] = deque(maxlen=max_status_texts)
        self._problems: dict[str, float] = {}  # text -> last seen (clock), oldest first
        self._chunks: dict[int, dict[int, str]] = {}  # STATUSTEXT id -> chunk_seq -> text
        self._cond = threading.Condition()
        self._waiting: list[Callable[[Telemetry], bool]] = []
        """The predicates of the waits under way: a message wakes them only when one holds."""
        self._watchers: list[tuple[Callable[[Telemetry], bool], Callable[[], None]]] = []
        """(predicate, wake) of the non-blocking waits under way (:meth:`watch`)."""
        self._on_status_text = on_status_text
        self._counters = counters if counters is not None else LinkCounters()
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
        if msg_type == "GLOBAL_POSITION_INT" and fields.get("lat") == fields.get("lon") == fields.get("alt") == 0:
            # ArduCopter's "no position yet": it streams all zeros until its first GPS fix
            # (SITL: 10 s). Taken as a place, it is latitude 0, longitude 0, 0 m AMSL: the
            # geofence check would see a vehicle 4000 km away, and a take-off altitude
            # reference latched from it would be the sea
            self._counters.no_position += 1
            return
        with self._cond:
            changes = handler(fields)
            if changes:
                self._t = _with(self._t, changes)
            if msg_type in self.POSITION_TYPES:
                pos = self._decode_position(msg_type, fields, self._t)
                if pos is not None and msg_type == self.position_msg:
                    self._t = _with(self._t, {"position_xy_m": pos,
                                              "position_time_boot_ms": int(fields["time_boot_ms"])})
            if self._waiting and self._any_satisfied():
                self._cond.notify_all()
            if self._watchers:
                self._wake_watchers()

    def _wake_watchers(self) -> None:
        t = self.snapshot()
        keep = []
        for pred, wake in self._watchers:
            try:
                hit = pred(t)
            except Exception:  # noqa: BLE001 - the watcher sees it raise itself
                hit = True
            if hit:
                wake()
            else:
                keep.append((pred, wake))
        self._watchers = keep

    def watch(self, predicate: Callable[[Telemetry], bool], wake: Callable[[], None] | None) -> Telemetry | None:
        """The snapshot if ``predicate`` holds now; else None, and (with ``wake``) ``wake()``
        is called once a message makes it hold (the non-blocking :meth:`wait_for`, for
        :class:`onboard.steps.HostLoop`). A predicate watched again replaces its old watch."""
        with self._cond:
            self._watchers = [w for w in self._watchers if w[0] is not predicate]
            t = self.snapshot()
            if predicate(t):
                return t
            if wake is not None:
                self._watchers.append((predicate, wake))
            return None

    def unwatch(self, predicate: Callable[[Telemetry], bool]) -> None:
        with self._cond:
            self._watchers = [w for w in self._watchers if w[0] is not predicate]

    def _any_satisfied(self) -> bool:
        """Whether a wait under way can return now. A wake-up that finds its predicate false
        is not free: the woken thread takes the GIL from the receiver, and with many agents in
        one process these hand-offs were the receiver's largest cost."""
        t = self.snapshot()
        for p in self._waiting:
            try:
                if p(t):
                    return True
            except Exception:  # noqa: BLE001 - the waiter sees it raise itself
                return True
        return False

    def _heartbeat(self, f: dict[str, Any]) -> dict[str, Any]:
        self._last_hb = self._clock()
        base_mode = int(f["base_mode"])
        custom = int(f["custom_mode"])
        out = {
            "mode": self._decode_mode(base_mode, custom),
            "custom_mode": custom,
            "armed": bool(base_mode & 128),  # MAV_MODE_FLAG_SAFETY_ARMED
        }
        if "autopilot" in f:
            out["autopilot"] = int(f["autopilot"])
        if "type" in f:
            out["vehicle_type"] = int(f["type"])
        return out

    def _global_position(self, f: dict[str, Any]) -> dict[str, Any]:
        # above the reference, from the AMSL altitude: relative_alt is above home, and PX4
        # moves its home in flight (it was seen to wander by 2 m while the vehicle held)
        if self._alt_ref_m is None:  # a bare tracker: no reference, the autopilot's own
            out = {"alt_m": int(f["relative_alt"]) / 1000.0}
            if "alt" in f:
                out["alt_amsl_m"] = int(f["alt"]) / 1000.0
            return out
        alt_mm = int(f["alt"])
        return {"alt_m": self._above_ref(alt_mm), "alt_amsl_m": alt_mm / 1000.0}

    def _above_ref(self, alt_mm: float) -> float:
        return (alt_mm - 1000.0 * self._alt_ref_m) / 1000.0

    @property
    def alt_reference_m(self) -> float | None:
        """What :attr:`Telemetry.alt_m` is measured from (AMSL m), None for a bare tracker."""
        return self._alt_ref_m

    def set_alt_reference(self, amsl_m: float) -> None:
        """Measure :attr:`Telemetry.alt_m` from ``amsl_m`` (AMSL metres) from now on; the
        snapshot's altitude is converted at once."""
        with self._cond:
            self._alt_ref_m = float(amsl_m)
            if self._t.alt_amsl_m is not None:
                self._t = _with(self._t, {"alt_m": self._above_ref(round(self._t.alt_amsl_m * 1000.0))})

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
                o_lat, o_lon = self._lat_lon(*localframe.origin_e7_of(self._local_frame, lat, lon, x, y),
                                             "HOME_POSITION's origin")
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
        changes: dict[str, Any] = {"status_texts": tuple(self._texts)}
        if severity <= MAV_SEVERITY_WARNING and text:
            self._problems.pop(text, None)
            self._problems[text] = self._clock()
            while len(self._problems) > self.MAX_PROBLEM_TEXTS:
                self._problems.pop(next(iter(self._problems)))
            changes["problem_texts"] = tuple(self._problems.items())
        log.info("autopilot: %s", text, extra={"severity": severity})
        if self._on_status_text is not None:
            try:
                self._on_status_text(severity, text)
            except Exception:  # a user callback must not kill the receive thread
                log.exception("status-text callback failed")
        return changes

    # -- reading -------------------------------------------------------------
    def snapshot(self) -> Telemetry:
        with self._cond:
            age = float("inf") if self._last_hb is None else self._clock() - self._last_hb
            return _with(self._t, {"heartbeat_age_s": age})

    def wait_for(self, predicate: Callable[[Telemetry], bool], timeout_s: float) -> Telemetry | None:
        """Block until ``predicate(snapshot)`` holds; ``None`` on timeout."""
        deadline = self._clock() + timeout_s
        with self._cond:
            self._waiting.append(predicate)
            try:
                while True:
                    t = self.snapshot()
                    if predicate(t):
                        return t
                    left = deadline - self._clock()
                    if left <= 0:
                        return None
                    self._cond.wait(min(left, 0.05))  # (the slice: a predicate on the clock as well)
            finally:
                self._waiting.remove(predicate)

    def wait_after(self, time_boot_ms: int, timeout_s: float) -> Telemetry | None:
        """Block until position AND velocity stamped ``>= time_boot_ms`` arrived."""
        return self.wait_for(_fresh_after(time_boot_ms), timeout_s)


def _fresh_after(time_boot_ms: int) -> Callable[[Telemetry], bool]:
    def fresh(t: Telemetry) -> bool:
        return (
            t.position_time_boot_ms is not None
            and t.position_time_boot_ms >= time_boot_ms
            and t.velocity_time_boot_ms is not None
            and t.velocity_time_boot_ms >= time_boot_ms
        )

    return fresh


class PositionWait:
    """A wait for position and velocity stamped ``>= time_boot_ms`` (a step of
    :mod:`onboard.steps`); its value: the telemetry, or None after ``timeout_s`` of ``clock``
    (the tracker's, monotonic seconds)."""

    __slots__ = ("tracker", "time_boot_ms", "timeout_s", "clock", "deadline", "_fresh", "_end")

    def __init__(self, tracker: TelemetryTracker, time_boot_ms: int, timeout_s: float,
                 clock: Callable[[], float] = time.monotonic):
        self.tracker, self.time_boot_ms, self.timeout_s, self.clock = tracker, time_boot_ms, timeout_s, clock
        self._end = clock() + timeout_s
        self.deadline = time.monotonic() + timeout_s
        self._fresh = _fresh_after(time_boot_ms)

    def attempt(self, wake):
        late = self.clock() >= self._end
        t = self.tracker.watch(self._fresh, None if late else wake)
        return (t is not None or late), t

    def cancel(self) -> None:
        self.tracker.unwatch(self._fresh)

    def block(self) -> Telemetry | None:
        return self.tracker.wait_for(self._fresh, self.timeout_s)
