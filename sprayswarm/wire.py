"""The Zenoh wire schema: typed, versioned messages shared by every process.

A payload is a 3-byte envelope followed by one MessagePack array::

    b"SW"  version:u8  msgpack([tag, field_1, field_2, ...])

``tag`` is the message class name (``"SensorReading"``, ...) and the fields
follow in declaration order (``msgspec`` ``array_like`` tagged structs). The
byte layout of every message is documented in ``docs/protocol.md``.

All times ``t_s`` are mission seconds (``t_k = k * period_s``); positions are
in the mission frame, ``east_m``/``north_m`` from the domain's south-west
corner; ``alt_m`` is metres above the geo origin. Floats must be finite
unless a field's docstring says otherwise (NaN = unknown, +inf = unlimited).

:func:`encode` and :func:`decode` are pure. Every decoding failure raises a
subclass of :class:`WireError` (itself a ``ValueError``) with a one-line message
naming the message/field and what was expected. Subscribers call
:func:`decode_or_count`, which drops, counts and logs bad payloads so that one
malformed sample never stops a process.
"""

from __future__ import annotations

import hashlib
import logging
import math
import re
import threading
from typing import Literal, Union

import msgspec

__all__ = [
    "PROTOCOL_VERSION",
    "MAGIC",
    "HEADER_LEN",
    "MAX_MESSAGE_BYTES",
    "WireError",
    "TruncatedMessage",
    "OversizedMessage",
    "VersionMismatch",
    "BadMagic",
    "MalformedMessage",
    "UnexpectedMessage",
    "WireMessage",
    "SensorReading",
    "ClockTick",
    "UavState",
    "UavCell",
    "UavStatus",
    "VehicleTruth",
    "MissionConfig",
    "Event",
    "Command",
    "Ready",
    "Message",
    "MESSAGE_TYPES",
    "TAGS",
    "encode",
    "decode",
    "DropCounter",
    "decode_or_count",
]

log = logging.getLogger(__name__)

PROTOCOL_VERSION = 1
MAGIC = b"SW"
HEADER_LEN = 3
MAX_MESSAGE_BYTES = 64 * 1024
"""Largest accepted payload, envelope included (bytes)."""

MAX_VEHICLE_ID = 65535
MAX_SENSOR_ID = 2**32 - 1
MAX_COUNTER = 2**63 - 1
MAX_LABEL_CHARS = 64
MAX_TEXT_CHARS = 4096


# --------------------------------------------------------------------------- errors


class WireError(ValueError):
    """Base of every wire decoding/validation error."""


class TruncatedMessage(WireError):
    """Shorter than the envelope, or the MessagePack body ends early."""


class OversizedMessage(WireError):
    """Payload longer than :data:`MAX_MESSAGE_BYTES` (checked before decoding)."""


class VersionMismatch(WireError):
    """The version byte is not :data:`PROTOCOL_VERSION`."""


class BadMagic(WireError):
    """The payload does not start with ``b"SW"``."""


class MalformedMessage(WireError):
    """Not valid MessagePack, unknown tag, wrong field count/type, or a value out of range."""


class UnexpectedMessage(WireError):
    """A valid message whose type is not among those the caller expected."""


# --------------------------------------------------------------------------- field checks


def _short(value: object, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _fail(obj: object, field: str, expected: str, value: object) -> None:
    raise MalformedMessage(f"{type(obj).__name__}.{field}: expected {expected}, got {_short(value)}")


def _int(obj: object, field: str, lo: int, hi: int) -> None:
    v = getattr(obj, field)
    if type(v) is int and lo <= v <= hi:  # the common case, checked first (hot path)
        return
    if isinstance(v, bool) or not isinstance(v, int):
        _fail(obj, field, "an int", v)
    if not lo <= v <= hi:
        _fail(obj, field, f"an int in {lo}..{hi}", v)


def _vid(obj: object, field: str = "vehicle_id") -> None:
    _int(obj, field, 1, MAX_VEHICLE_ID)


def _tick(obj: object) -> None:
    _int(obj, "tick", 0, MAX_COUNTER)


def _float(
    obj: object,
    field: str,
    *,
    lo: float = -math.inf,
    hi: float = math.inf,
    nan_ok: bool = False,
    inf_ok: bool = False,
) -> None:
    v = getattr(obj, field)
    if type(v) is float and lo <= v <= hi and (v - v == 0.0 or (inf_ok and v == math.inf)):
        return  # a finite float in range (hot path; NaN and ±inf fail `v - v == 0`)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        _fail(obj, field, "a float", v)
    try:
        v = float(v)
    except OverflowError:
        _fail(obj, field, "a float (int too large)", v)
    if math.isnan(v):
        if not nan_ok:
            _fail(obj, field, "a number (NaN not allowed)", v)
        return
    if math.isinf(v) and not (inf_ok and v > 0):
        _fail(obj, field, "a finite float" + (" or +inf" if inf_ok else ""), v)
    if not lo <= v <= hi:
        _fail(obj, field, f"a float in [{lo}, {hi}]", v)


def _finite(obj: object, *fields: str) -> None:
    for f in fields:
        v = getattr(obj, f)
        if type(v) is not float or v - v != 0.0:  # not a finite float: the full check says why
            _float(obj, f)


def _time(obj: object) -> None:
    _float(obj, "t_s", lo=0.0)


def _str(obj: object, field: str, max_chars: int, *, nonempty: bool = False) -> None:
    v = getattr(obj, field)
    if not isinstance(v, str):
        _fail(obj, field, "a str", v)
    if len(v) > max_chars:
        _fail(obj, field, f"at most {max_chars} characters", f"{len(v)} characters")
    if nonempty and not v:
        _fail(obj, field, "a non-empty str", v)


def _choice(obj: object, field: str, choices: tuple[str, ...]) -> None:
    v = getattr(obj, field)
    if v not in choices:
        _fail(obj, field, f"one of {list(choices)}", v)


def _bool(obj: object, field: str) -> None:
    v = getattr(obj, field)
    if not isinstance(v, bool):
        _fail(obj, field, "a bool", v)


# --------------------------------------------------------------------------- messages


class WireMessage(
    msgspec.Struct, tag=True, array_like=True, frozen=True, forbid_unknown_fields=True
):
    """Base of every message; the tag is the class name. Not itself sendable."""


class SensorReading(WireMessage):
    """One ground sensor's concentration reading ``ρ(x_s, t_k)`` at tick ``tick``.

    ``value`` is a concentration (pollutant units per m²), finite; a failed
    sensor does not publish. ``seq`` counts this sensor's publications from 0.
    """

    sensor_id: int
    east_m: float
    north_m: float
    value: float
    t_s: float
    tick: int
    seq: int

    def __post_init__(self) -> None:
        _int(self, "sensor_id", 0, MAX_SENSOR_ID)
        _finite(self, "east_m", "north_m", "value")
        _time(self)
        _tick(self)
        _int(self, "seq", 0, MAX_COUNTER)


MAX_BATCH = 4096


class SensorBatch(WireMessage):
    """The readings of one tile of the mesh at one tick, as a mesh gateway would forward them:
    ``values[i]`` is the concentration at sensor ``sensor_ids[i]`` (failed sensors are left out).
    Positions are the mission's sensor positions (the config)."""

    tick: int
    t_s: float
    tile: int
    sensor_ids: tuple[int, ...]
    values: tuple[float, ...]

    def __post_init__(self) -> None:
        _tick(self)
        _time(self)
        _int(self, "tile", 0, MAX_SENSOR_ID)
        if len(self.sensor_ids) != len(self.values):
            _fail(self, "values", f"one value per sensor id ({len(self.sensor_ids)})", len(self.values))
        if len(self.sensor_ids) > MAX_BATCH:
            _fail(self, "sensor_ids", f"at most {MAX_BATCH} readings", len(self.sensor_ids))
        if self.sensor_ids and not _sensor_ids_ok(self.sensor_ids):
            _fail(self, "sensor_ids", "sensor ids (ints >= 0)", self.sensor_ids)
        if self.values and not _finite_floats(self.values):
            _fail(self, "values", "finite floats", self.values)


def _sensor_ids_ok(ids: tuple) -> bool:
    # set() of the types and C-level min/max: ~20x faster than a per-item generator
    return set(map(type, ids)) == {int} and min(ids) >= 0 and max(ids) <= MAX_SENSOR_ID


def _finite_floats(values: tuple) -> bool:
    return set(map(type, values)) == {float} and all(map(math.isfinite, values))


CLOCK_MODES = ("lockstep", "realtime")
CLOCK_PHASES = ("sense", "start", "end")


class ClockTick(WireMessage):
    """Ground-station clock for tick ``tick`` at ``t_s = tick * period_s``.

    ``phase``: ``"start"`` the mission clock starts (once); ``"sense"`` every SensorReading
    of the tick has been published; ``"end"`` the mission is over (once).
    ``silent``: ids of the sensors that published nothing this tick (failed), so a lockstep
    agent knows exactly which readings to wait for (Zenoh does not order samples of
    different keys).
    """

    tick: int
    t_s: float
    period_s: float
    mode: Literal["lockstep", "realtime"]
    phase: Literal["sense", "start", "end"]
    silent: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        _tick(self)
        _time(self)
        _float(self, "period_s", lo=1e-9)
        _choice(self, "mode", CLOCK_MODES)
        if self.silent and not _sensor_ids_ok(self.silent):
            _fail(self, "silent", "sensor ids (ints >= 0)", self.silent)
        _choice(self, "phase", CLOCK_PHASES)


class UavState(WireMessage):
    """Phase A: an agent's own observed position (m) and velocity (m/s) at tick ``tick``."""

    vehicle_id: int
    tick: int
    t_s: float
    east_m: float
    north_m: float
    alt_m: float
    vel_east_mps: float
    vel_north_mps: float

    def __post_init__(self) -> None:
        _vid(self)
        _tick(self)
        _time(self)
        _finite(self, "east_m", "north_m", "alt_m", "vel_east_mps", "vel_north_mps")


class UavCell(WireMessage):
    """Phase A2: an agent's cell statistics over ``V_i ∩ C_i`` at tick ``tick``.

    ``p_total`` is the paper's ``P_total_i``; the centroid is in metres (equal
    to the agent's position for an empty cell); ``mean_concentration`` may be
    NaN when no valid sensor lies in the cell; ``sprayed_total`` is the
    cumulative neutralizer released (units, >= 0). With a swarm budget,
    ``ledger_ticks``/``ledger_totals`` carry the agent's spray ledger: for every
    vehicle of the mission, in mission order, the newest tick it has heard of and
    that vehicle's cumulative spray then (``onboard.control.ledger``); empty otherwise.
    """

    vehicle_id: int
    tick: int
    t_s: float
    p_total: float
    centroid_east_m: float
    centroid_north_m: float
    mean_concentration: float
    in_area: bool
    sprayed_total: float
    ledger_ticks: tuple[int, ...] = ()
    ledger_totals: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        _vid(self)
        _tick(self)
        _time(self)
        _finite(self, "p_total", "centroid_east_m", "centroid_north_m")
        _float(self, "mean_concentration", nan_ok=True)
        _bool(self, "in_area")
        _float(self, "sprayed_total", lo=0.0)
        if self.ledger_ticks or self.ledger_totals:
            if len(self.ledger_ticks) != len(self.ledger_totals) or len(self.ledger_ticks) > MAX_VEHICLE_ID:
                _fail(self, "ledger_totals", f"as many entries as ledger_ticks, at most {MAX_VEHICLE_ID}",
                      len(self.ledger_totals))
            if set(map(type, self.ledger_ticks)) != {int} or min(self.ledger_ticks) < 0:
                _fail(self, "ledger_ticks", "ints >= 0", self.ledger_ticks)
            if not _finite_floats(self.ledger_totals) or min(self.ledger_totals) < 0:
                _fail(self, "ledger_totals", "finite floats >= 0", self.ledger_totals)


class UavStatus(WireMessage):
    """Monitoring, published by each agent once per tick after planning.

    ``mode`` is the autopilot flight mode name; ``battery_pct`` in 0..100 or
    NaN (unknown); ``spray_rate`` commanded, units/s >= 0; ``tank_left`` units
    (+inf = unlimited); setpoint in metres; ``controller_mode`` the plan's
    integer mode; ``link_age_s`` seconds since the last autopilot message
    (+inf = never); ``failsafe`` empty when none is active.
    """

    vehicle_id: int
    tick: int
    t_s: float
    mode: str
    armed: bool
    battery_pct: float
    spray_rate: float
    tank_left: float
    setpoint_east_m: float
    setpoint_north_m: float
    controller_mode: int
    link_age_s: float
    failsafe: str

    def __post_init__(self) -> None:
        _vid(self)
        _tick(self)
        _time(self)
        _str(self, "mode", MAX_LABEL_CHARS)
        _bool(self, "armed")
        _float(self, "battery_pct", lo=0.0, hi=100.0, nan_ok=True)
        _float(self, "spray_rate", lo=0.0)
        _float(self, "tank_left", lo=0.0, inf_ok=True)
        _finite(self, "setpoint_east_m", "setpoint_north_m")
        _int(self, "controller_mode", -(2**31), 2**31 - 1)
        _float(self, "link_age_s", lo=0.0, inf_ok=True)
        _str(self, "failsafe", MAX_LABEL_CHARS)


class VehicleTruth(WireMessage):
    """The mock autopilot's true state after the step ending at ``t_s``.

    ``spray_rate`` is the actual mean rate over the last step (units/s),
    ``tank_left`` units (+inf = unlimited), ``sprayed_total`` cumulative units.
    """

    vehicle_id: int
    tick: int
    t_s: float
    east_m: float
    north_m: float
    alt_m: float
    vel_east_mps: float
    vel_north_mps: float
    spray_rate: float
    tank_left: float
    sprayed_total: float

    def __post_init__(self) -> None:
        _vid(self)
        _tick(self)
        _time(self)
        _finite(self, "east_m", "north_m", "alt_m", "vel_east_mps", "vel_north_mps")
        _float(self, "spray_rate", lo=0.0)
        _float(self, "tank_left", lo=0.0, inf_ok=True)
        _float(self, "sprayed_total", lo=0.0)


_SHA256_HEX = re.compile(r"[0-9a-f]{64}")
_CHUNK_BAD = re.compile(r"[*$?#/\s]")


class MissionConfig(WireMessage):
    """The mission TOML served by the config queryable; ``sha256`` is the lowercase
    hex SHA-256 of ``toml`` encoded as UTF-8 and is verified on construction/decoding."""

    mission: str
    toml: str
    sha256: str

    def __post_init__(self) -> None:
        _str(self, "mission", MAX_LABEL_CHARS, nonempty=True)
        if _CHUNK_BAD.search(self.mission) or self.mission.startswith("@"):
            _fail(self, "mission", "a key chunk (no '*$?#/', whitespace or leading '@')", self.mission)
        _str(self, "toml", MAX_MESSAGE_BYTES)
        _str(self, "sha256", 64)
        if not _SHA256_HEX.fullmatch(self.sha256):
            _fail(self, "sha256", "64 lowercase hex digits", self.sha256)
        actual = hashlib.sha256(self.toml.encode("utf-8")).hexdigest()
        if actual != self.sha256:
            _fail(self, "sha256", f"the SHA-256 of toml ({actual[:12]}...)", self.sha256[:12] + "...")

    @classmethod
    def from_toml(cls, mission: str, toml: str) -> "MissionConfig":
        """Build the message, computing ``sha256`` from ``toml``."""
        return cls(mission, toml, hashlib.sha256(toml.encode("utf-8")).hexdigest())


SEVERITIES = ("info", "warning", "error", "critical")


class Event(WireMessage):
    """A mission event for logs and operators. ``source`` names the process
    (``"ground_station"``, ``"agent"``, ...); ``vehicle_id`` is None when not about one UAV."""

    t_s: float
    source: str
    severity: Literal["info", "warning", "error", "critical"]
    kind: str
    text: str
    vehicle_id: Union[int, None]

    def __post_init__(self) -> None:
        _time(self)
        _str(self, "source", MAX_LABEL_CHARS, nonempty=True)
        _choice(self, "severity", SEVERITIES)
        _str(self, "kind", MAX_LABEL_CHARS, nonempty=True)
        _str(self, "text", MAX_TEXT_CHARS)
        if self.vehicle_id is not None:
            _vid(self)


COMMAND_KINDS = ("abort", "stop")


class Command(WireMessage):
    """Ground-station command to every agent: ``"abort"`` (failsafe now) or ``"stop"``
    (finish the current tick and land/hold)."""

    kind: Literal["abort", "stop"]
    t_s: float
    reason: str

    def __post_init__(self) -> None:
        _choice(self, "kind", COMMAND_KINDS)
        _time(self)
        _str(self, "reason", MAX_TEXT_CHARS)


class Ready(WireMessage):
    """Agent start-up progress: ``stage`` such as ``"config"``, ``"link"``, ``"armed"``, ``"ready"``."""

    vehicle_id: int
    t_s: float
    stage: str

    def __post_init__(self) -> None:
        _vid(self)
        _time(self)
        _str(self, "stage", MAX_LABEL_CHARS, nonempty=True)


MESSAGE_TYPES: tuple[type[WireMessage], ...] = (
    SensorReading,
    SensorBatch,
    ClockTick,
    UavState,
    UavCell,
    UavStatus,
    VehicleTruth,
    MissionConfig,
    Event,
    Command,
    Ready,
)
Message = Union[MESSAGE_TYPES]  # type: ignore[valid-type]  # every message type, for msgspec
TAGS: dict[str, type[WireMessage]] = {t.__name__: t for t in MESSAGE_TYPES}
"""Wire tag -> message class."""

_HEADER = MAGIC + bytes([PROTOCOL_VERSION])
_encoder = msgspec.msgpack.Encoder()
_decoder = msgspec.msgpack.Decoder(Message)


# --------------------------------------------------------------------------- codec


def encode(msg: WireMessage) -> bytes:
    """Envelope + MessagePack of ``msg``. Raises ``TypeError`` for a non-message and
    :class:`OversizedMessage` if the result would exceed :data:`MAX_MESSAGE_BYTES`."""
    if type(msg) not in TAGS.values():
        raise TypeError(
            f"encode: expected one of {sorted(TAGS)}, got {type(msg).__name__}"
        )
    data = _HEADER + _encoder.encode(msg)
    if len(data) > MAX_MESSAGE_BYTES:
        raise OversizedMessage(
            f"{type(msg).__name__}: encodes to {len(data)} bytes, "
            f"expected at most MAX_MESSAGE_BYTES={MAX_MESSAGE_BYTES}"
        )
    return data


def _as_view(data: object) -> memoryview:
    to_bytes = getattr(data, "to_bytes", None)  # zenoh.ZBytes
    if callable(to_bytes) and not isinstance(data, (bytes, bytearray, memoryview)):
        data = to_bytes()
    try:
        view = memoryview(data)  # type: ignore[arg-type]
    except TypeError:
        raise TypeError(
            f"decode: expected bytes, bytearray or memoryview, got {type(data).__name__}"
        ) from None
    if view.ndim != 1 or view.format != "B":
        view = memoryview(view.tobytes())
    return view


_AT = re.compile(r"\s*-\s*at\s*`\$(?:\[(\d+)\])?[^`]*`\s*$")


def _describe(body: memoryview, err: msgspec.ValidationError) -> str:
    """Turn a msgspec validation error into ``Tag.field: problem``."""
    text = str(err)
    try:
        raw = msgspec.msgpack.decode(body)
    except msgspec.MsgspecError:
        raw = None
    if not isinstance(raw, list):
        got = type(raw).__name__ if raw is not None else "nil"
        return f"message: expected a msgpack array [tag, fields...], got {got}"
    if not raw:
        return "message: expected a str tag as element 0, got an empty array"
    if not isinstance(raw[0], str):
        return f"message: expected a str tag as element 0, got {_short(raw[0])}"
    cls = TAGS.get(raw[0])
    if cls is None:
        return f"message: unknown tag {_short(raw[0], 40)}, expected one of {sorted(TAGS)}"
    fields = cls.__struct_fields__
    n_required = len(fields) - len(cls.__struct_defaults__)  # trailing defaults may be omitted
    if not n_required <= len(raw) - 1 <= len(fields):
        want = str(len(fields)) if n_required == len(fields) else f"{n_required} to {len(fields)}"
        return f"{cls.__name__}: expected {want} fields after the tag, got {len(raw) - 1}"
    m = _AT.search(text)
    if m and m.group(1) is not None:
        idx = int(m.group(1)) - 1
        name = fields[idx] if 0 <= idx < len(fields) else f"[{idx + 1}]"
        return f"{cls.__name__}.{name}: {text[: m.start()].strip()}"
    return text if text.startswith(cls.__name__) else f"{cls.__name__}: {text}"


def decode(
    data: bytes | bytearray | memoryview,
    expected: type[WireMessage] | tuple[type[WireMessage], ...] | None = None,
) -> Message:
    """Parse one payload. ``expected`` restricts the accepted message type(s).

    Raises :class:`OversizedMessage`, :class:`TruncatedMessage`, :class:`BadMagic`,
    :class:`VersionMismatch`, :class:`MalformedMessage` or :class:`UnexpectedMessage`
    (checked in that order); ``TypeError`` if ``data`` is not a bytes-like object.
    A ``zenoh.ZBytes`` payload is accepted too.
    """
    if expected is not None:
        exp = expected if isinstance(expected, tuple) else (expected,)
        for t in exp:
            if t not in MESSAGE_TYPES:
                raise TypeError(f"decode: expected= must be message classes, got {t!r}")
    view = _as_view(data)
    n = view.nbytes
    if n > MAX_MESSAGE_BYTES:
        raise OversizedMessage(
            f"payload: {n} bytes, expected at most MAX_MESSAGE_BYTES={MAX_MESSAGE_BYTES}"
        )
    if n < HEADER_LEN:
        raise TruncatedMessage(f"payload: {n} bytes, expected at least the {HEADER_LEN}-byte header")
    if view[:2] != MAGIC:
        raise BadMagic(f"payload: magic {bytes(view[:2])!r}, expected {MAGIC!r}")
    if view[2] != PROTOCOL_VERSION:
        raise VersionMismatch(
            f"payload: protocol version {view[2]}, expected {PROTOCOL_VERSION}"
        )
    body = view[HEADER_LEN:]
    try:
        msg = _decoder.decode(body)
    except msgspec.ValidationError as err:
        raise MalformedMessage(_describe(body, err)) from None
    except msgspec.DecodeError as err:
        if "truncated" in str(err):
            raise TruncatedMessage(f"payload: msgpack body truncated ({n} bytes)") from None
        raise MalformedMessage(f"payload: invalid msgpack ({err})") from None
    if expected is not None and not isinstance(msg, exp):
        names = [t.__name__ for t in exp]
        raise UnexpectedMessage(f"{type(msg).__name__}: expected {' or '.join(names)}")
    return msg


# --------------------------------------------------------------------------- subscriber helper


class DropCounter:
    """Thread-safe counts of dropped payloads per error kind (the WireError class name)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}

    def add(self, kind: str) -> int:
        """Count one drop of ``kind``; returns the new count for that kind."""
        with self._lock:
            n = self._counts.get(kind, 0) + 1
            self._counts[kind] = n
            return n

    def __getitem__(self, kind: str) -> int:
        with self._lock:
            return self._counts.get(kind, 0)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())

    def as_dict(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    def __repr__(self) -> str:
        return f"DropCounter({self.as_dict()})"


def decode_or_count(
    data: object,
    counter: DropCounter,
    logger: logging.Logger | None = None,
    expected: type[WireMessage] | tuple[type[WireMessage], ...] | None = None,
    *,
    key: object = None,
) -> Message | None:
    """:func:`decode`, or ``None`` after counting and logging a :class:`WireError`.

    The first drop of each kind is logged at WARNING, later ones at DEBUG.
    ``key`` (e.g. the sample's key expression) is only used in the log line.
    A non-bytes payload is counted as ``"TypeError"``.
    """
    lg = logger if logger is not None else log
    try:
        return decode(data, expected)  # type: ignore[arg-type]
    except (WireError, TypeError) as err:
        kind = type(err).__name__
        n = counter.add(kind)
        level = logging.WARNING if n == 1 else logging.DEBUG
        where = f" on {key}" if key is not None else ""
        lg.log(level, "dropped payload%s (%s #%d): %s", where, kind, n, err)
        return None
