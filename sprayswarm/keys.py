"""Zenoh key expressions of one mission, built and parsed in one place.

Every key lives under ``sprayswarm/<mission>/``::

    sprayswarm/<mission>/sensor/<sensor_id>        SensorReading
    sprayswarm/<mission>/uav/<vehicle_id>/state    UavState     (phase A)
    sprayswarm/<mission>/uav/<vehicle_id>/cell     UavCell      (phase A2)
    sprayswarm/<mission>/uav/<vehicle_id>/state/z<x>_<y>   UavState, zoned (see below)
    sprayswarm/<mission>/uav/<vehicle_id>/cell/z<x>_<y>    UavCell, zoned
    sprayswarm/<mission>/uav/<vehicle_id>/status   UavStatus    (monitoring)
    sprayswarm/<mission>/uav/<vehicle_id>/truth    VehicleTruth (mock autopilot)
    sprayswarm/<mission>/uav/<vehicle_id>/ready    Ready        (start-up progress)
    sprayswarm/<mission>/uav/<vehicle_id>/mock_ready  Ready     (its mock on mission time, from the bridge)
    sprayswarm/<mission>/uav/<vehicle_id>/alive    liveliness token (no payload)
    sprayswarm/<mission>/uav/<vehicle_id>/mock     liveliness token of the bridge serving its mock
    sprayswarm/<mission>/uav/<vehicle_id>/event    Event        (from that vehicle's agent)
    sprayswarm/<mission>/clock                     ClockTick
    sprayswarm/<mission>/config                    MissionConfig (queryable)
    sprayswarm/<mission>/events                    Event        (ground station)
    sprayswarm/<mission>/command                   Command (ground station -> all)

With a communication range shorter than the domain, states and cells carry the zone
(a cell of a grid over the domain, :func:`zone`) the UAV is in as a last chunk, so an agent
subscribes to the zones within its range and the router delivers it nothing from farther
away. ``uav_all(m, "state")`` matches both forms.

Builders validate their inputs (``ValueError`` with a one-line message) so that
a bad mission name never turns into a wildcard or an extra key chunk.
:func:`parse` is the inverse used by subscribers on wildcard keys; its kind
names equal the builder names (``parse(uav_cell(m, 3)) == ("uav_cell", 3)``).
"""

from __future__ import annotations

import re
from typing import NamedTuple

__all__ = [
    "ROOT",
    "UAV_KINDS",
    "MAX_VEHICLE_ID",
    "KeyInfo",
    "validate_chunk",
    "mission_prefix",
    "mission_all",
    "sensor",
    "sensor_tile",
    "sensor_all",
    "uav_state",
    "uav_cell",
    "uav_status",
    "uav_truth",
    "uav_alive",
    "uav_mock",
    "uav_event",
    "ready",
    "mock_ready",
    "uav_all",
    "uav_zone",
    "zone",
    "ZONED_KINDS",
    "uav_prefix",
    "clock",
    "config",
    "events",
    "command",
    "parse",
]

ROOT = "sprayswarm"
MAX_VEHICLE_ID = 65535
"""Vehicle ids are 1..65535 (up to 250 also the default MAVLink system id)."""

UAV_KINDS: dict[str, str] = {
    "state": "uav_state",
    "cell": "uav_cell",
    "status": "uav_status",
    "truth": "uav_truth",
    "alive": "uav_alive",
    "mock": "uav_mock",
    "event": "uav_event",
    "ready": "ready",
    "mock_ready": "mock_ready",
}
"""Last key chunk under ``uav/<id>/`` -> kind name returned by :func:`parse`."""

_FORBIDDEN = re.compile(r"[*$?#/\s]")
_MISSION_KINDS = {"clock", "config", "events", "command"}


class KeyInfo(NamedTuple):
    """Result of :func:`parse`: ``kind`` is a builder name, ``id`` the sensor or vehicle id."""

    kind: str
    id: int | None


def validate_chunk(value: object, what: str) -> str:
    """Return ``value`` if it is a valid single key chunk, else raise ``ValueError``.

    A chunk is a non-empty ``str`` without ``* $ ? # /`` or whitespace and not
    starting with ``@`` (Zenoh's verbatim-chunk marker).
    """
    if not isinstance(value, str):
        raise ValueError(f"{what}: expected a str key chunk, got {type(value).__name__}")
    if not value:
        raise ValueError(f"{what}: expected a non-empty key chunk, got ''")
    m = _FORBIDDEN.search(value)
    if m:
        raise ValueError(
            f"{what}: {value!r} contains {m.group()!r}; key chunks may not contain "
            "'*', '$', '?', '#', '/' or whitespace"
        )
    if value.startswith("@"):
        raise ValueError(f"{what}: {value!r} starts with '@', which Zenoh reserves")
    return value


def _int_id(value: object, what: str, lo: int, hi: int | None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{what}: expected an int, got {type(value).__name__} {value!r}")
    if value < lo or (hi is not None and value > hi):
        rng = f"{lo}..{hi}" if hi is not None else f">= {lo}"
        raise ValueError(f"{what}: expected {rng}, got {value}")
    return value


def _vid(vehicle_id: object) -> int:
    return _int_id(vehicle_id, "vehicle_id", 1, MAX_VEHICLE_ID)


def mission_prefix(mission: str) -> str:
    """``sprayswarm/<mission>``."""
    return f"{ROOT}/{validate_chunk(mission, 'mission')}"


def mission_all(mission: str) -> str:
    """``sprayswarm/<mission>/**``: every key of the mission."""
    return f"{mission_prefix(mission)}/**"


def sensor(mission: str, sensor_id: int) -> str:
    """``sprayswarm/<mission>/sensor/<sensor_id>`` (sensor ids are ints >= 0)."""
    return f"{mission_prefix(mission)}/sensor/{_int_id(sensor_id, 'sensor_id', 0, None)}"


def sensor_tile(mission: str, tile: int) -> str:
    """``sprayswarm/<mission>/sensor_tile/<tile>``: one ``SensorBatch`` per tick for the sensors
    of a tile (a mesh gateway's view), the ``sensors.transport = "tiles"`` alternative."""
    return f"{mission_prefix(mission)}/sensor_tile/{_int_id(tile, 'tile', 0, None)}"


def sensor_all(mission: str) -> str:
    """``sprayswarm/<mission>/sensor/*``: every sensor of the mission."""
    return f"{mission_prefix(mission)}/sensor/*"


def _uav(mission: str, vehicle_id: int, chunk: str) -> str:
    return f"{mission_prefix(mission)}/uav/{_vid(vehicle_id)}/{chunk}"


ZONED_KINDS = ("state", "cell")
"""The UAV kinds whose keys may end in a zone chunk (neighbour exchange)."""

_ZONE = re.compile(r"z(0|[1-9][0-9]{0,3})_(0|[1-9][0-9]{0,3})")


def zone(zx: int, zy: int) -> str:
    """The key chunk ``z<zx>_<zy>`` of zone column ``zx`` and row ``zy`` (ints 0..9999)."""
    for name, v in (("zx", zx), ("zy", zy)):
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 9999:
            raise ValueError(f"zone {name}: expected an int in 0..9999, got {v!r}")
    return f"z{zx}_{zy}"


def _zoned(mission: str, vehicle_id: int, chunk: str, zone_chunk: str | None) -> str:
    key = _uav(mission, vehicle_id, chunk)
    if zone_chunk is None:
        return key
    if not isinstance(zone_chunk, str) or not _ZONE.fullmatch(zone_chunk):
        raise ValueError(f"zone: expected a chunk 'z<x>_<y>' (see keys.zone), got {zone_chunk!r}")
    return f"{key}/{zone_chunk}"


def uav_state(mission: str, vehicle_id: int, zone_chunk: str | None = None) -> str:
    """``sprayswarm/<mission>/uav/<vehicle_id>/state`` (``…/state/<zone>`` when zoned)."""
    return _zoned(mission, vehicle_id, "state", zone_chunk)


def uav_cell(mission: str, vehicle_id: int, zone_chunk: str | None = None) -> str:
    """``sprayswarm/<mission>/uav/<vehicle_id>/cell`` (``…/cell/<zone>`` when zoned)."""
    return _zoned(mission, vehicle_id, "cell", zone_chunk)


def uav_zone(mission: str, kind: str, zone_chunk: str) -> str:
    """``sprayswarm/<mission>/uav/*/<kind>/<zone>``: every UAV's state or cell in one zone."""
    if kind not in ZONED_KINDS:
        raise ValueError(f"kind: expected one of {list(ZONED_KINDS)}, got {kind!r}")
    return _zoned(mission, 1, kind, zone_chunk).replace("/uav/1/", "/uav/*/", 1)


def uav_status(mission: str, vehicle_id: int) -> str:
    """``sprayswarm/<mission>/uav/<vehicle_id>/status``."""
    return _uav(mission, vehicle_id, "status")


def uav_truth(mission: str, vehicle_id: int) -> str:
    """``sprayswarm/<mission>/uav/<vehicle_id>/truth``."""
    return _uav(mission, vehicle_id, "truth")


def uav_alive(mission: str, vehicle_id: int) -> str:
    """``sprayswarm/<mission>/uav/<vehicle_id>/alive``: the agent's liveliness token."""
    return _uav(mission, vehicle_id, "alive")


def uav_mock(mission: str, vehicle_id: int) -> str:
    """``sprayswarm/<mission>/uav/<vehicle_id>/mock``: the liveliness token of the ``sim_bridge``
    serving this vehicle's mock autopilot (a second bridge for it refuses to start)."""
    return _uav(mission, vehicle_id, "mock")


def uav_event(mission: str, vehicle_id: int) -> str:
    """``sprayswarm/<mission>/uav/<vehicle_id>/event``: Event from that vehicle's agent (under
    its own prefix, so the ACL lets no vehicle speak for another)."""
    return _uav(mission, vehicle_id, "event")


def ready(mission: str, vehicle_id: int) -> str:
    """``sprayswarm/<mission>/uav/<vehicle_id>/ready``: agent start-up progress."""
    return _uav(mission, vehicle_id, "ready")


MOCK_STAGES = ("lockstep",)
"""The :class:`~sprayswarm.wire.Ready` stages a ``sim_bridge`` puts (on :func:`mock_ready`)."""


def mock_ready(mission: str, vehicle_id: int) -> str:
    """``sprayswarm/<mission>/uav/<vehicle_id>/mock_ready``: the ``sim_bridge``'s Ready for its
    mock of this vehicle (:data:`MOCK_STAGES`), a key of its own, so that the ACL lets the bridge
    put that and none of the agent's start-up stages."""
    return _uav(mission, vehicle_id, "mock_ready")


def uav_all(mission: str, kind: str) -> str:
    """``sprayswarm/<mission>/uav/*/<kind>`` with ``kind`` one of :data:`UAV_KINDS`.

    ``kind`` may be given as the key chunk (``"state"``) or the kind name (``"uav_state"``).
    """
    chunk = kind
    if kind not in UAV_KINDS:
        by_name = {v: k for k, v in UAV_KINDS.items()}
        if kind not in by_name:
            raise ValueError(f"kind: expected one of {sorted(UAV_KINDS)}, got {kind!r}")
        chunk = by_name[kind]
    tail = "/**" if chunk in ZONED_KINDS else ""  # with or without a zone chunk
    return f"{mission_prefix(mission)}/uav/*/{chunk}{tail}"


def uav_prefix(mission: str, vehicle_id: int) -> str:
    """``sprayswarm/<mission>/uav/<vehicle_id>/**``: what vehicle ``i`` alone may publish (ACLs)."""
    return _uav(mission, vehicle_id, "**")


def clock(mission: str) -> str:
    """``sprayswarm/<mission>/clock``: ClockTick from the ground station; also its queryable,
    which answers with the newest tick sent (an error reply before the start)."""
    return f"{mission_prefix(mission)}/clock"


def config(mission: str) -> str:
    """``sprayswarm/<mission>/config``: the MissionConfig queryable."""
    return f"{mission_prefix(mission)}/config"


def events(mission: str) -> str:
    """``sprayswarm/<mission>/events``: Event from the ground station (agents use :func:`uav_event`)."""
    return f"{mission_prefix(mission)}/events"


def command(mission: str) -> str:
    """``sprayswarm/<mission>/command``: ground-station Command (abort, stop)."""
    return f"{mission_prefix(mission)}/command"


def _parse_int(text: str, what: str, key: str) -> int:
    if not text.isdigit() or (len(text) > 1 and text[0] == "0"):
        raise ValueError(f"key {key!r}: {what} chunk {text!r} is not a canonical decimal id")
    return int(text)


def parse(key: object, mission: str | None = None) -> KeyInfo:
    """Parse a concrete key of the layout above into ``(kind, id)``.

    ``key`` may be a ``str`` or anything whose ``str()`` is the key (a
    ``zenoh.KeyExpr``). With ``mission`` given, a key of another mission is
    rejected. Raises ``ValueError`` for any key outside the layout.
    """
    text = str(key)
    parts = text.split("/")
    if len(parts) < 3 or parts[0] != ROOT:
        raise ValueError(f"key {text!r}: expected 'sprayswarm/<mission>/...'")
    validate_chunk(parts[1], f"key {text!r}: mission")
    if mission is not None and parts[1] != mission:
        raise ValueError(f"key {text!r}: expected mission {mission!r}, got {parts[1]!r}")
    rest = parts[2:]
    if len(rest) == 1 and rest[0] in _MISSION_KINDS:
        return KeyInfo(rest[0], None)
    if len(rest) == 2 and rest[0] == "sensor":
        return KeyInfo("sensor", _parse_int(rest[1], "sensor_id", text))
    if len(rest) == 2 and rest[0] == "sensor_tile":
        return KeyInfo("sensor_tile", _parse_int(rest[1], "tile", text))
    if len(rest) == 4 and rest[0] == "uav" and rest[2] in ZONED_KINDS and _ZONE.fullmatch(rest[3]):
        rest = rest[:3]
    if len(rest) == 3 and rest[0] == "uav" and rest[2] in UAV_KINDS:
        vid = _parse_int(rest[1], "vehicle_id", text)
        if not 1 <= vid <= MAX_VEHICLE_ID:
            raise ValueError(f"key {text!r}: vehicle_id expected 1..{MAX_VEHICLE_ID}, got {vid}")
        return KeyInfo(UAV_KINDS[rest[2]], vid)
    raise ValueError(f"key {text!r}: not a sprayswarm key (see sprayswarm.keys)")
