"""Structured fuzz inputs (pure functions of a seeded ``numpy.random.Generator``).

- :func:`mavlink_frame`: a well-formed MAVLink 2 frame of a random message type of the
  ardupilotmega dialect (every type, ~300), every field random within its C type: integers
  over their whole range, floats including NaN, ±inf and huge values, random bytes in char
  arrays. Packed with a real pymavlink encoder, so the CRC is right and the frame parses.
- :func:`wire_payload`: a wire message of a random type with random field values, sometimes
  valid, often of the wrong type or out of range, in the real envelope (``b"SW" 1`` + msgpack
  array), so it reaches the schema validation rather than failing on the magic bytes.

The fuzzer never produces a *valid* abort or end-of-mission (``Command``, ``ClockTick`` of
phase start/end): those are legitimate orders, not bad input, and ``--security`` restricts
them to the ground station.
"""

from __future__ import annotations

import os

import msgspec
import numpy as np

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import ardupilotmega as mav  # noqa: E402

from sprayswarm import wire  # noqa: E402

__all__ = ["MESSAGE_CLASSES", "mavlink_frame", "wire_payload", "random_field"]

MESSAGE_CLASSES = sorted(mav.mavlink_map.values(), key=lambda c: c.id)
"""Every message type of the dialect."""

_INT = {"int8_t": (-2**7, 2**7), "uint8_t": (0, 2**8), "int16_t": (-2**15, 2**15), "uint16_t": (0, 2**16),
        "int32_t": (-2**31, 2**31), "uint32_t": (0, 2**32), "int64_t": (-2**63, 2**63), "uint64_t": (0, 2**64),
        "uint8_t_mavlink_version": (0, 2**8)}
_SPECIAL_FLOATS = (float("nan"), float("inf"), -float("inf"), 0.0, -0.0, 1e38, -1e38, 1e-45)


def random_field(rng: np.random.Generator, ctype: str):
    if ctype in ("float", "double"):
        if rng.random() < 0.3:
            return float(_SPECIAL_FLOATS[rng.integers(len(_SPECIAL_FLOATS))])
        return float(rng.normal(0, 10.0 ** rng.integers(0, 8)))
    lo, hi = _INT[ctype]
    if rng.random() < 0.2:
        return int((lo, hi - 1, 0)[rng.integers(3)])
    return int(rng.integers(lo, hi, dtype=np.uint64 if hi > 2**63 else np.int64))


def mavlink_frame(rng: np.random.Generator, encoder: "mav.MAVLink", cls=None) -> bytes:
    """One packed frame; ``encoder`` sets the source system/component (and signs, if set up)."""
    cls = cls if cls is not None else MESSAGE_CLASSES[rng.integers(len(MESSAGE_CLASSES))]
    values = []
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))  # array_lengths is in wire order
    for name, ctype in zip(cls.fieldnames, cls.fieldtypes):
        n = lengths[name]
        if ctype == "char":
            values.append(bytes(rng.integers(0, 256, size=int(rng.integers(0, n + 1)), dtype=np.uint8)))
        elif n:
            values.append([random_field(rng, ctype) for _ in range(n)])
        else:
            values.append(random_field(rng, ctype))
    msg = cls(*values)
    return bytes(msg.pack(encoder, force_mavlink1=False))


def _random_value(rng: np.random.Generator, hint):
    """A value for a field typed ``hint``: right type most of the time, sometimes wrong."""
    r = rng.random()
    if r < 0.15:  # the wrong type
        choices = [None, "x" * int(rng.integers(0, 80)), -1, 2**70, 1.5, float("nan"), True, [1, 2], {"a": 1}, b"\x00"]
        return choices[rng.integers(len(choices))]
    if hint is int:
        return int(rng.integers(-5, 300)) if rng.random() < 0.8 else int(rng.integers(-2**40, 2**40))
    if hint is float:
        return float(rng.normal(0, 2)) if rng.random() < 0.8 else float(_SPECIAL_FLOATS[rng.integers(8)])
    if hint is bool:
        return bool(rng.integers(2))
    if hint is str:
        return "".join(chr(int(c)) for c in rng.integers(32, 0x2FF, size=int(rng.integers(0, 20))))
    origin = getattr(hint, "__origin__", None)
    args = getattr(hint, "__args__", ())
    if origin is tuple:
        inner = args[0] if args else int
        return [_random_value(rng, inner) for _ in range(int(rng.integers(0, 6)))]
    if args:  # Literal / Union
        pick = args[rng.integers(len(args))]
        if isinstance(pick, str):
            return pick if rng.random() < 0.5 else "bogus"
        return _random_value(rng, pick if isinstance(pick, type) else type(pick))
    return None


def _is_order(tag: str, fields: list) -> bool:
    """A valid Command (abort/stop) or a clock start/end: legitimate orders, never fuzzed."""
    try:
        msg = wire.decode(wire.MAGIC + bytes([wire.PROTOCOL_VERSION]) + msgspec.msgpack.encode([tag, *fields]))
    except (wire.WireError, TypeError, OverflowError):
        return False
    return isinstance(msg, wire.Command) or (isinstance(msg, wire.ClockTick) and msg.phase != "sense")


def wire_payload(rng: np.random.Generator) -> bytes:
    """One payload of a random wire message type with random (often invalid) field values."""
    cls = wire.MESSAGE_TYPES[rng.integers(len(wire.MESSAGE_TYPES))]
    hints = {f.name: f.type for f in msgspec.structs.fields(cls)}
    names = list(cls.__struct_fields__)
    n = len(names) if rng.random() < 0.9 else int(rng.integers(0, len(names) + 2))  # sometimes a wrong count
    fields = [_random_value(rng, hints.get(names[i], int) if i < len(names) else int) for i in range(n)]
    if _is_order(cls.__name__, fields):
        fields[0] = "not-an-order"
    try:
        body = msgspec.msgpack.encode([cls.__name__, *fields])
    except (OverflowError, TypeError):
        body = msgspec.msgpack.encode([cls.__name__])
    return wire.MAGIC + bytes([wire.PROTOCOL_VERSION]) + body
