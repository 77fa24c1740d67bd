"""Byte-level tests of the wire schema (sprayswarm.wire) and the key layout (sprayswarm.keys)."""

from __future__ import annotations

import logging
import math

import msgspec
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sprayswarm import keys, wire
from sprayswarm.wire import (
    MAX_MESSAGE_BYTES,
    BadMagic,
    ClockTick,
    Command,
    Event,
    MalformedMessage,
    MissionConfig,
    OversizedMessage,
    Ready,
    SensorReading,
    TruncatedMessage,
    UavCell,
    UavState,
    UavStatus,
    UnexpectedMessage,
    VehicleTruth,
    VersionMismatch,
    WireError,
)

# ----------------------------------------------------------------------------- strategies

finite = st.floats(allow_nan=False, allow_infinity=False)
nonneg = st.floats(min_value=0.0, allow_nan=False, allow_infinity=False)
nonneg_or_inf = st.floats(min_value=0.0, allow_nan=False, allow_infinity=True)
finite_or_nan = st.one_of(finite, st.just(math.nan))
t_s = nonneg
vid = st.integers(1, 255)
tick = st.integers(0, 2**63 - 1)
label = st.text(max_size=64)
label1 = st.text(min_size=1, max_size=64)
text = st.text(max_size=300)
chunk = st.text(
    alphabet=st.characters(blacklist_categories=("Cs", "Zs", "Zl", "Zp", "Cc"), blacklist_characters="*$?#/"),
    min_size=1,
    max_size=20,
).filter(lambda s: not s.startswith("@") and not any(c.isspace() for c in s))

MESSAGES = {
    SensorReading: st.builds(
        SensorReading, st.integers(0, 2**32 - 1), finite, finite, finite, t_s, tick, st.integers(0, 2**63 - 1)
    ),
    wire.SensorBatch: st.integers(0, 50).flatmap(lambda n: st.builds(
        wire.SensorBatch, tick, t_s, st.integers(0, 2**32 - 1),
        st.lists(st.integers(0, 2**32 - 1), min_size=n, max_size=n).map(tuple),
        st.lists(finite, min_size=n, max_size=n).map(tuple))),
    ClockTick: st.builds(
        ClockTick,
        tick,
        t_s,
        st.floats(min_value=1e-9, allow_nan=False, allow_infinity=False),
        st.sampled_from(["lockstep", "realtime"]),
        st.sampled_from(["sense", "start", "end"]),
        st.lists(st.integers(0, 2**32 - 1), max_size=20).map(tuple),
    ),
    UavState: st.builds(UavState, vid, tick, t_s, finite, finite, finite, finite, finite),
    UavCell: st.integers(0, 12).flatmap(lambda n: st.builds(
        UavCell, vid, tick, t_s, finite, finite, finite, finite_or_nan, st.booleans(), nonneg,
        st.lists(st.integers(0, 2**31), min_size=n, max_size=n).map(tuple),
        st.lists(nonneg, min_size=n, max_size=n).map(tuple))),
    UavStatus: st.builds(
        UavStatus,
        vid,
        tick,
        t_s,
        label,
        st.booleans(),
        st.one_of(st.floats(0.0, 100.0), st.just(math.nan)),
        nonneg,
        nonneg_or_inf,
        finite,
        finite,
        st.integers(-(2**31), 2**31 - 1),
        nonneg_or_inf,
        label,
    ),
    VehicleTruth: st.builds(
        VehicleTruth, vid, tick, t_s, finite, finite, finite, finite, finite, nonneg, nonneg_or_inf, nonneg
    ),
    MissionConfig: st.builds(MissionConfig.from_toml, chunk, st.text(max_size=2000)),
    Event: st.builds(
        Event,
        t_s,
        label1,
        st.sampled_from(["info", "warning", "error", "critical"]),
        label1,
        text,
        st.one_of(st.none(), vid),
    ),
    Command: st.builds(Command, st.sampled_from(["abort", "stop"]), t_s, text),
    Ready: st.builds(Ready, vid, t_s, label1),
}
any_message = st.one_of(*MESSAGES.values())

# The documented msgpack array layout (docs/protocol.md). Changing it needs a PROTOCOL_VERSION bump.
FIELD_ORDER = {
    "SensorReading": ["sensor_id", "east_m", "north_m", "value", "t_s", "tick", "seq"],
    "ClockTick": ["tick", "t_s", "period_s", "mode", "phase", "silent"],
    "SensorBatch": ["tick", "t_s", "tile", "sensor_ids", "values"],
    "UavState": ["vehicle_id", "tick", "t_s", "east_m", "north_m", "alt_m", "vel_east_mps", "vel_north_mps"],
    "UavCell": [
        "vehicle_id", "tick", "t_s", "p_total", "centroid_east_m", "centroid_north_m",
        "mean_concentration", "in_area", "sprayed_total", "ledger_ticks", "ledger_totals",
    ],
    "UavStatus": [
        "vehicle_id", "tick", "t_s", "mode", "armed", "battery_pct", "spray_rate", "tank_left",
        "setpoint_east_m", "setpoint_north_m", "controller_mode", "link_age_s", "failsafe",
    ],
    "VehicleTruth": [
        "vehicle_id", "tick", "t_s", "east_m", "north_m", "alt_m", "vel_east_mps", "vel_north_mps",
        "spray_rate", "tank_left", "sprayed_total",
    ],
    "MissionConfig": ["mission", "toml", "sha256"],
    "Event": ["t_s", "source", "severity", "kind", "text", "vehicle_id"],
    "Command": ["kind", "t_s", "reason"],
    "Ready": ["vehicle_id", "t_s", "stage"],
}


def same(a: object, b: object) -> bool:
    """Field-wise equality where NaN equals NaN."""
    if type(a) is not type(b):
        return False
    for x, y in zip(msgspec.structs.astuple(a), msgspec.structs.astuple(b)):
        if isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y):
            continue
        if x != y or type(x) is not type(y) and not (isinstance(x, (int, float)) and isinstance(y, (int, float))):
            return False
    return True


def sample_reading() -> SensorReading:
    return SensorReading(sensor_id=7, east_m=12.5, north_m=-3.25, value=0.125, t_s=4.0, tick=8, seq=8)


def raw(*items: object) -> bytes:
    """A payload with a valid envelope around an arbitrary msgpack array."""
    return wire.MAGIC + bytes([wire.PROTOCOL_VERSION]) + msgspec.msgpack.encode(list(items))


# ----------------------------------------------------------------------------- round trips


def test_every_message_type_has_a_strategy_and_layout() -> None:
    assert set(MESSAGES) == set(wire.MESSAGE_TYPES)
    assert set(FIELD_ORDER) == set(wire.TAGS)
    for name, cls in wire.TAGS.items():
        assert list(cls.__struct_fields__) == FIELD_ORDER[name], name


@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow])
@given(any_message)
def test_roundtrip(msg: wire.WireMessage) -> None:
    data = wire.encode(msg)
    out = wire.decode(data)
    assert same(out, msg)
    if not any(isinstance(v, float) and math.isnan(v) for v in msgspec.structs.astuple(msg)):
        assert out == msg
    assert wire.encode(out) == data  # canonical: re-encoding gives the same bytes
    assert wire.decode(memoryview(data)) == out or same(wire.decode(memoryview(data)), out)
    assert same(wire.decode(bytearray(data)), out)


@settings(max_examples=200)
@given(any_message)
def test_envelope_and_array_layout(msg: wire.WireMessage) -> None:
    data = wire.encode(msg)
    assert data[:2] == b"SW" and data[2] == 1
    body = msgspec.msgpack.decode(data[3:])  # untyped: what a third party sees
    name = type(msg).__name__
    assert body[0] == name
    assert len(body) == 1 + len(FIELD_ORDER[name])
    for field, value in zip(FIELD_ORDER[name], body[1:]):
        expected = getattr(msg, field)
        if isinstance(expected, float) and math.isnan(expected):
            assert math.isnan(value)
        else:
            assert value == (list(expected) if isinstance(expected, tuple) else expected), field


@settings(max_examples=100)
@given(any_message, st.data())
def test_every_strict_prefix_is_truncated(msg: wire.WireMessage, data: st.DataObject) -> None:
    payload = wire.encode(msg)
    cut = data.draw(st.integers(0, len(payload) - 1))
    with pytest.raises(TruncatedMessage):
        wire.decode(payload[:cut])


# ----------------------------------------------------------------------------- typed errors


def test_header_errors() -> None:
    good = wire.encode(sample_reading())
    with pytest.raises(TruncatedMessage, match="3-byte header"):
        wire.decode(b"SW")
    with pytest.raises(TruncatedMessage):
        wire.decode(b"")
    with pytest.raises(TruncatedMessage):
        wire.decode(good[:3])  # header, no body
    with pytest.raises(BadMagic, match="expected b'SW'"):
        wire.decode(b"XW" + good[2:])
    for version in range(256):
        if version == wire.PROTOCOL_VERSION:
            continue
        with pytest.raises(VersionMismatch, match=f"version {version}, expected 1"):
            wire.decode(b"SW" + bytes([version]) + good[3:])


def test_oversized_is_checked_before_decoding() -> None:
    # Garbage (bad magic) longer than the limit is reported as oversized, not as bad magic.
    with pytest.raises(OversizedMessage, match="65536"):
        wire.decode(b"\xff" * (MAX_MESSAGE_BYTES + 1))
    with pytest.raises(OversizedMessage):
        wire.decode(wire.MAGIC + b"\x01" + b"\x00" * MAX_MESSAGE_BYTES)


def test_size_limit_boundary() -> None:
    base = len(wire.encode(MissionConfig.from_toml("m", "x" * 1000))) - 1000
    n = MAX_MESSAGE_BYTES - base
    at_limit = MissionConfig.from_toml("m", "x" * n)
    data = wire.encode(at_limit)
    assert len(data) == MAX_MESSAGE_BYTES
    assert wire.decode(data) == at_limit
    with pytest.raises(OversizedMessage, match="MissionConfig"):
        wire.encode(MissionConfig.from_toml("m", "x" * (n + 1)))


@pytest.mark.parametrize(
    "payload, exc, text",
    [
        (wire.MAGIC + b"\x01\xc1", MalformedMessage, "invalid msgpack"),
        (wire.MAGIC + b"\x01" + msgspec.msgpack.encode({"sensor_id": 1}), MalformedMessage, "array"),
        (raw(), MalformedMessage, "empty array"),
        (raw(3, 1), MalformedMessage, "str tag"),
        (raw("Bogus", 1, 2), MalformedMessage, "unknown tag 'Bogus'"),
        (raw("SensorReading", "7", 1.0, 2.0, 3.0, 4.0, 5, 6), MalformedMessage, "SensorReading.sensor_id"),
        (raw("SensorReading", 7, 1.0, 2.0, math.nan, 4.0, 5, 6), MalformedMessage, "SensorReading.value"),
        (raw("SensorReading", 7, 1.0, math.inf, 1.0, 4.0, 5, 6), MalformedMessage, "SensorReading.north_m"),
        (raw("SensorReading", 7, 1.0, 2.0, 3.0, -1.0, 5, 6), MalformedMessage, "SensorReading.t_s"),
        (raw("SensorReading", 7, 1.0, 2.0, 3.0, 4.0, -5, 6), MalformedMessage, "SensorReading.tick"),
        (raw("SensorReading", 7, 1.0, 2.0, 3.0), MalformedMessage, "expected 7 fields"),
        (raw("SensorReading", 7, 1.0, 2.0, 3.0, 4.0, 5, 6, 7), MalformedMessage, "expected 7 fields"),
        (raw("UavState", 0, 1, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0), MalformedMessage, "UavState.vehicle_id"),
        (raw("UavState", 65536, 1, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0), MalformedMessage, "1..65535"),
        (raw("UavCell", 1, 1, 1.0, 1.0, 1.0, 1.0, 1.0, 1, 0.0), MalformedMessage, "UavCell.in_area"),
        (raw("UavCell", 1, 1, 1.0, 1.0, 1.0, 1.0, 1.0, True, -1.0), MalformedMessage, "UavCell.sprayed_total"),
        (raw("UavCell", 1, 1, 1.0, 1.0, 1.0, 1.0, 1.0, True, 0.0, [0], [0.0, 0.5]), MalformedMessage,
         "UavCell.ledger_totals: expected as many entries as ledger_ticks"),
        (raw("UavCell", 1, 1, 1.0, 1.0, 1.0, 1.0, 1.0, True, 0.0, [0, -1], [0.0, 0.5]), MalformedMessage,
         "UavCell.ledger_ticks"),
        (raw("UavCell", 1, 1, 1.0, 1.0, 1.0, 1.0, 1.0, True, 0.0, [0, 1], [0.0, math.nan]), MalformedMessage,
         "UavCell.ledger_totals: expected finite floats >= 0"),
        (raw("ClockTick", 1, 1.0, 1.0, "warp", "start"), MalformedMessage, "ClockTick.mode"),
        (raw("ClockTick", 1, 1.0, 0.0, "lockstep", "start"), MalformedMessage, "ClockTick.period_s"),
        (raw("UavStatus", 1, 1, 1.0, "AUTO", True, 101.0, 0.0, 1.0, 0.0, 0.0, 0, 0.0, ""),
         MalformedMessage, "UavStatus.battery_pct"),
        (raw("MissionConfig", "m", "a = 1", "0" * 64), MalformedMessage, "MissionConfig.sha256"),
        (raw("MissionConfig", "a/b", "", MissionConfig.from_toml("m", "").sha256), MalformedMessage,
         "MissionConfig.mission"),
        (raw("Event", 1.0, "gs", "fatal", "k", "t", None), MalformedMessage, "Event.severity"),
        (raw("Command", "launch", 1.0, ""), MalformedMessage, "Command.kind"),
        (raw("Ready", 3, 1.0, ""), MalformedMessage, "Ready.stage"),
    ],
)
def test_malformed_payloads(payload: bytes, exc: type, text: str) -> None:
    with pytest.raises(exc, match=text.replace("(", r"\(").replace(".", r"\.")) as info:
        wire.decode(payload)
    assert "\n" not in str(info.value)


def test_expected_filters_types() -> None:
    data = wire.encode(sample_reading())
    assert wire.decode(data, SensorReading) == sample_reading()
    assert wire.decode(data, (ClockTick, SensorReading)) == sample_reading()
    with pytest.raises(UnexpectedMessage, match="SensorReading: expected ClockTick or UavState"):
        wire.decode(data, (ClockTick, UavState))
    with pytest.raises(TypeError, match="expected="):
        wire.decode(data, int)  # type: ignore[arg-type]


def test_error_hierarchy() -> None:
    for exc in (TruncatedMessage, OversizedMessage, VersionMismatch, BadMagic, MalformedMessage, UnexpectedMessage):
        assert issubclass(exc, WireError) and issubclass(exc, ValueError)


def test_encode_rejects_non_messages() -> None:
    with pytest.raises(TypeError, match="encode: expected one of"):
        wire.encode({"sensor_id": 1})  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="bytes"):
        wire.decode("SW\x01")  # type: ignore[arg-type]


def test_construction_validates() -> None:
    with pytest.raises(MalformedMessage, match="SensorReading.value"):
        SensorReading(1, 0.0, 0.0, math.nan, 0.0, 0, 0)
    with pytest.raises(MalformedMessage, match="UavState.vehicle_id"):
        UavState(65536, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    with pytest.raises(MalformedMessage, match="UavState.tick"):
        UavState(1, True, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # type: ignore[arg-type]
    with pytest.raises(MalformedMessage, match="VehicleTruth.tank_left"):
        VehicleTruth(1, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -math.inf, 0.0)
    with pytest.raises(MalformedMessage, match="Event.vehicle_id"):
        Event(0.0, "gs", "info", "k", "", 0)
    with pytest.raises(MalformedMessage, match="UavStatus.mode: expected at most 64"):
        UavStatus(1, 0, 0.0, "x" * 65, False, 50.0, 0.0, 1.0, 0.0, 0.0, 0, 0.0, "")
    # documented exceptions to "finite": NaN mean concentration / battery, +inf tank / link age
    UavCell(1, 0, 0.0, 0.0, 0.0, 0.0, math.nan, False, 0.0)
    # a cell without a ledger (no swarm budget, or an older sender) decodes with empty ones
    old = wire.decode(raw("UavCell", 1, 1, 1.0, 1.0, 1.0, 1.0, 1.0, True, 0.0))
    assert old.ledger_ticks == () and old.ledger_totals == ()
    led = UavCell(1, 2, 0.2, 0.0, 0.0, 0.0, 0.1, False, 0.0, (0, 2), (0.0, 0.3))
    assert wire.decode(wire.encode(led)) == led
    UavStatus(1, 0, 0.0, "HOLD", False, math.nan, 0.0, math.inf, 0.0, 0.0, 0, math.inf, "")


def test_messages_are_frozen() -> None:
    msg = sample_reading()
    with pytest.raises(AttributeError):
        msg.value = 1.0  # type: ignore[misc]


@settings(max_examples=1000)
@given(st.binary(max_size=200))
def test_fuzz_random_bytes(data: bytes) -> None:
    for payload in (data, wire.MAGIC + bytes([wire.PROTOCOL_VERSION]) + data):
        try:
            msg = wire.decode(payload)
        except WireError as err:
            assert "\n" not in str(err)
        else:
            assert isinstance(msg, wire.MESSAGE_TYPES)


@settings(max_examples=500)
@given(any_message, st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)), min_size=1, max_size=4))
def test_fuzz_mutated_messages(msg: wire.WireMessage, edits: list[tuple[int, int]]) -> None:
    payload = bytearray(wire.encode(msg))
    for pos, byte in edits:
        payload[pos % len(payload)] = byte
    try:
        out = wire.decode(payload)
    except WireError:
        return
    # Anything accepted satisfies the invariants, so it re-encodes and round-trips.
    assert same(wire.decode(wire.encode(out)), out)


# ----------------------------------------------------------------------------- decode_or_count


def test_decode_or_count_drops_counts_and_logs_once(caplog: pytest.LogCaptureFixture) -> None:
    counter = wire.DropCounter()
    lg = logging.getLogger("test.wire.subscriber")
    good = wire.encode(sample_reading())
    with caplog.at_level(logging.DEBUG, logger="test.wire.subscriber"):
        assert wire.decode_or_count(b"garbage", counter, lg, key="k/1") is None
        assert wire.decode_or_count(b"garbage!", counter, lg) is None
        assert wire.decode_or_count(good[:-2], counter, lg) is None
        assert wire.decode_or_count(good, counter, lg, expected=ClockTick) is None
        assert wire.decode_or_count(good, counter, lg, expected=SensorReading) == sample_reading()
    assert counter.as_dict() == {"BadMagic": 2, "TruncatedMessage": 1, "UnexpectedMessage": 1}
    assert counter["BadMagic"] == 2 and counter["VersionMismatch"] == 0 and counter.total == 4
    levels = [(r.levelno, r.getMessage()) for r in caplog.records if r.name == "test.wire.subscriber"]
    assert [lv for lv, _ in levels] == [logging.WARNING, logging.DEBUG, logging.WARNING, logging.WARNING]
    assert "k/1" in levels[0][1] and "BadMagic" in levels[0][1]


# ----------------------------------------------------------------------------- keys


def test_key_builders() -> None:
    m = "trial-7"
    assert keys.sensor(m, 12) == "sprayswarm/trial-7/sensor/12"
    assert keys.sensor_all(m) == "sprayswarm/trial-7/sensor/*"
    assert keys.uav_state(m, 3) == "sprayswarm/trial-7/uav/3/state"
    assert keys.uav_cell(m, 3) == "sprayswarm/trial-7/uav/3/cell"
    assert keys.uav_status(m, 3) == "sprayswarm/trial-7/uav/3/status"
    assert keys.uav_truth(m, 3) == "sprayswarm/trial-7/uav/3/truth"
    assert keys.uav_alive(m, 3) == "sprayswarm/trial-7/uav/3/alive"
    assert keys.ready(m, 3) == "sprayswarm/trial-7/uav/3/ready"
    assert keys.uav_all(m, "state") == "sprayswarm/trial-7/uav/*/state/**"  # zoned or not
    assert keys.uav_all(m, "uav_cell") == "sprayswarm/trial-7/uav/*/cell/**"
    assert keys.uav_all(m, "status") == "sprayswarm/trial-7/uav/*/status"
    assert keys.uav_state(m, 3, keys.zone(4, 12)) == "sprayswarm/trial-7/uav/3/state/z4_12"
    assert keys.uav_zone(m, "cell", "z0_1") == "sprayswarm/trial-7/uav/*/cell/z0_1"
    assert keys.uav_prefix(m, 3) == "sprayswarm/trial-7/uav/3/**"
    assert keys.clock(m) == "sprayswarm/trial-7/clock"
    assert keys.config(m) == "sprayswarm/trial-7/config"
    assert keys.events(m) == "sprayswarm/trial-7/events"
    assert keys.command(m) == "sprayswarm/trial-7/command"
    assert keys.mission_all(m) == "sprayswarm/trial-7/**"


@pytest.mark.parametrize("bad", ["", "a*b", "a/b", "a$", "a?", "a#", "a b", "@admin", 5, None])
def test_key_builders_reject_bad_mission(bad: object) -> None:
    with pytest.raises(ValueError, match="mission"):
        keys.uav_state(bad, 1)  # type: ignore[arg-type]


@pytest.mark.parametrize("bad", [0, 65536, -1, True, "3", 1.0])
def test_key_builders_reject_bad_vehicle_id(bad: object) -> None:
    with pytest.raises(ValueError, match="vehicle_id"):
        keys.uav_cell("m", bad)  # type: ignore[arg-type]


@pytest.mark.parametrize("bad", ["", "z", "z1", "z1_", "z-1_2", "z01_2", "z1_2/x", "*", "z1_2*", 3])
def test_zoned_keys_reject_bad_zone(bad: object) -> None:
    with pytest.raises(ValueError, match="zone"):
        keys.uav_state("m", 1, bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="zone"):
        keys.uav_zone("m", "state", bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        keys.parse(f"sprayswarm/m/uav/1/state/{bad}")


def test_zone_chunk_and_zoned_kinds_only() -> None:
    assert keys.zone(0, 9999) == "z0_9999"
    for bad in (-1, 10000, True, 1.0):
        with pytest.raises(ValueError, match="zone"):
            keys.zone(bad, 0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="kind"):
        keys.uav_zone("m", "status", "z0_0")
    with pytest.raises(ValueError):
        keys.parse("sprayswarm/m/uav/1/status/z0_0")


def test_key_builders_reject_bad_sensor_id_and_kind() -> None:
    with pytest.raises(ValueError, match="sensor_id"):
        keys.sensor("m", -1)
    with pytest.raises(ValueError, match="kind"):
        keys.uav_all("m", "position")


UAV_BUILDERS = [keys.uav_state, keys.uav_cell, keys.uav_status, keys.uav_truth, keys.uav_alive, keys.uav_event,
                keys.ready]
MISSION_BUILDERS = [keys.clock, keys.config, keys.events, keys.command]


@given(chunk, vid, st.integers(0, 10**9))
def test_parse_roundtrip(mission: str, vehicle_id: int, sensor_id: int) -> None:
    for build in UAV_BUILDERS:
        assert keys.parse(build(mission, vehicle_id)) == (build.__name__, vehicle_id)
        assert keys.parse(build(mission, vehicle_id), mission=mission).id == vehicle_id
    zone = keys.zone(sensor_id % 10000, (sensor_id // 7) % 10000)
    for build in (keys.uav_state, keys.uav_cell):
        assert keys.parse(build(mission, vehicle_id, zone)) == (build.__name__, vehicle_id)
    for build in MISSION_BUILDERS:
        assert keys.parse(build(mission)) == (build.__name__, None)
    assert keys.parse(keys.sensor(mission, sensor_id)) == ("sensor", sensor_id)


@pytest.mark.parametrize(
    "bad",
    [
        "other/m/clock",
        "sprayswarm/m",
        "sprayswarm/m/uav/3",
        "sprayswarm/m/uav/3/position",
        "sprayswarm/m/uav/0/state",
        "sprayswarm/m/uav/65536/state",
        "sprayswarm/m/uav/03/state",
        "sprayswarm/m/uav/*/state",
        "sprayswarm/m/sensor/x",
        "sprayswarm/m/sensor/1/2",
        "sprayswarm/m/clock/extra",
        "sprayswarm/*/clock",
    ],
)
def test_parse_rejects(bad: str) -> None:
    with pytest.raises(ValueError, match="key"):
        keys.parse(bad)


def test_parse_checks_mission() -> None:
    with pytest.raises(ValueError, match="expected mission 'a'"):
        keys.parse(keys.clock("b"), mission="a")


def test_trailing_default_fields_may_be_omitted() -> None:
    """A third-party clock without the optional ``silent`` list still decodes (to empty)."""
    import msgspec

    data = wire.MAGIC + bytes([wire.PROTOCOL_VERSION]) + msgspec.msgpack.encode(
        ["ClockTick", 3, 0.3, 0.1, "lockstep", "sense"])
    assert wire.decode(data) == ClockTick(3, 0.3, 0.1, "lockstep", "sense", ())


def test_sensor_batch_rejects_mismatched_and_non_finite_readings() -> None:
    with pytest.raises(MalformedMessage, match="SensorBatch.values"):
        wire.SensorBatch(1, 0.1, 0, (1, 2), (0.5,))
    with pytest.raises(MalformedMessage, match="SensorBatch.values"):
        wire.SensorBatch(1, 0.1, 0, (1,), (math.nan,))
    with pytest.raises(MalformedMessage, match="SensorBatch.sensor_ids"):
        wire.SensorBatch(1, 0.1, 0, (-1,), (0.5,))
