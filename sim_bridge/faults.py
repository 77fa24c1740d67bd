"""Fault injection the mock autopilot consults: message loss, delay, arming refusal,
link loss, a low battery and a refused spray command. Change the attributes at run time (they are read on
every message); randomness comes from a seeded ``numpy.random.Generator``."""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Faults", "FaultError"]


class FaultError(ValueError):
    """A fault setting is out of range."""


@dataclass
class Faults:
    """Faults of one mock.

    ``drop_out``/``drop_in``: probability in [0, 1) of dropping each outgoing/incoming
    message; ``delay_s``: extra latency of every outgoing message, s; ``arm_refusal``:
    a STATUSTEXT reason with which arming is refused (None = allowed); ``link_lost``:
    send and receive nothing; ``battery_low``: battery reports ≤10 % and MAV_STATE_CRITICAL;
    ``health_failure``: a failed health check, in PX4's manner: its text goes out once, as a
    critical STATUSTEXT, when the mock first sees the fault, and each arm request is then
    refused with the flavour's own words (PX4: "Arming denied: Resolve system health failures
    first"; ArduPilot names it again: "PreArm: <text>"); ``spray_refusal``: a STATUSTEXT reason with which every spray command is refused (DENIED),
    the pump keeping its last rate (None = accepted); ``spray_unanswered``: every spray command
    goes unanswered (no COMMAND_ACK) and the pump keeps its last rate. ``delay_fraction``: the fraction of outgoing
    messages ``delay_s`` applies to (1 = all); ``delay_in_s``/``delay_in_fraction``: the same for
    incoming datagrams; ``duplicate_out``/``duplicate_in``: probability of a message sent, or a
    datagram handled, twice. ``muted``: MAVLink message names this mock never sends (a stream
    that does not reach the companion, e.g. ``{"EXTENDED_SYS_STATE"}``). ``refused_modes``: flight modes (the flavour's names, e.g. ``{"LAND"}``) that a mode change to
    is refused (the flavour's refusal result, "Flight mode change failed"). ``ceiling_m``: the
    vehicle climbs no higher than this, relative to home (a climb that stops short of its
    target, as PX4 SIH was seen to do). ``home_offset_m``: HOME_POSITION (and so
    GLOBAL_POSITION_INT's ``relative_alt``) puts home this far above the mission origin, where
    the EKF origin stays, as PX4 SIH's home was seen to move in the climb; relative-altitude
    setpoints and ArduPilot's take-off are converted through it, PX4's with PX4's formula.
    ``ekf_origin_offset_m``: the EKF origin sits this (north, east) from home, on the flavour's
    own map (:mod:`sprayswarm.localframe`), as where the EKF took its origin at a first fix far
    from the take-off point, or a companion moved it (PX4 takes SET_GPS_GLOBAL_ORIGIN at any
    time); HOME_POSITION then carries home's local x/y from it.
    """

    drop_out: float = 0.0
    drop_in: float = 0.0
    delay_s: float = 0.0
    arm_refusal: str | None = None
    health_failure: str | None = None
    link_lost: bool = False
    battery_low: bool = False
    spray_refusal: str | None = None
    spray_unanswered: bool = False
    delay_fraction: float = 1.0
    delay_in_s: float = 0.0
    delay_in_fraction: float = 1.0
    duplicate_out: float = 0.0
    duplicate_in: float = 0.0
    muted: frozenset[str] = frozenset()
    refused_modes: frozenset[str] = frozenset()
    ceiling_m: float = float("inf")
    home_offset_m: float = 0.0
    ekf_origin_offset_m: tuple[float, float] = (0.0, 0.0)
    seed: int = 0
    _rng: np.random.Generator = field(init=False, repr=False)
    _lock: threading.Lock = field(init=False, repr=False, default_factory=threading.Lock)

    def __post_init__(self) -> None:
        for name in ("drop_out", "drop_in", "duplicate_out", "duplicate_in"):
            v = getattr(self, name)
            if not 0.0 <= v < 1.0:
                raise FaultError(f"{name}: expected a probability in [0, 1), got {v!r}")
        for name in ("delay_fraction", "delay_in_fraction"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise FaultError(f"{name}: expected a fraction in [0, 1], got {v!r}")
        if not self.ceiling_m >= 0.0:
            raise FaultError(f"ceiling_m: expected >= 0 m, got {self.ceiling_m!r}")
        if not math.isfinite(self.home_offset_m):
            raise FaultError(f"home_offset_m: expected a finite offset in metres, got {self.home_offset_m!r}")
        off = self.ekf_origin_offset_m
        if not (len(off) == 2 and all(isinstance(v, (int, float)) and math.isfinite(v) for v in off)):
            raise FaultError(f"ekf_origin_offset_m: expected finite (north, east) metres, got {off!r}")
        for name in ("delay_s", "delay_in_s"):
            if not getattr(self, name) >= 0.0:
                raise FaultError(f"{name}: expected >= 0 seconds, got {getattr(self, name)!r}")
        self._rng = np.random.default_rng(self.seed)

    def _draw(self, p: float) -> bool:
        if p <= 0.0:
            return False
        with self._lock:
            return bool(self._rng.random() < p)

    def drop_outgoing(self) -> bool:
        """Whether to drop the next outgoing message."""
        return self._draw(self.drop_out)

    def drop_incoming(self) -> bool:
        """Whether to drop the next incoming message."""
        return self._draw(self.drop_in)

    def delay_outgoing(self) -> float:
        """Seconds to hold the next outgoing message (0: send now)."""
        return self.delay_s if self.delay_s > 0 and (self.delay_fraction >= 1.0 or self._draw(self.delay_fraction)) else 0.0

    def delay_incoming(self) -> float:
        """Seconds to hold the next incoming datagram (0: handle now)."""
        return self.delay_in_s if self.delay_in_s > 0 and (self.delay_in_fraction >= 1.0
                                                           or self._draw(self.delay_in_fraction)) else 0.0

    def duplicate_outgoing(self) -> bool:
        return self._draw(self.duplicate_out)

    def duplicate_incoming(self) -> bool:
        return self._draw(self.duplicate_in)

    def link(self, lf, on: bool = True) -> None:
        """Apply (``on``) or lift a mission's ``[link_faults]`` MAVLink part, both directions."""
        p = (lambda x: x) if on else (lambda x: 0.0)
        self.drop_out = self.drop_in = p(lf.mavlink_drop)
        self.duplicate_out = self.duplicate_in = p(lf.mavlink_duplicate)
        self.delay_fraction = self.delay_in_fraction = lf.mavlink_delay
        self.delay_s = self.delay_in_s = p(lf.mavlink_delay_s) if lf.mavlink_delay > 0 else 0.0
