"""Fault injection the mock autopilot consults: message loss, delay, arming refusal,
link loss, a low battery and a refused spray command. Change the attributes at run time (they are read on
every message); randomness comes from a seeded ``numpy.random.Generator``."""

from __future__ import annotations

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
    ``spray_refusal``: a STATUSTEXT reason with which every spray command is refused (DENIED),
    the pump keeping its last rate (None = accepted).
    """

    drop_out: float = 0.0
    drop_in: float = 0.0
    delay_s: float = 0.0
    arm_refusal: str | None = None
    link_lost: bool = False
    battery_low: bool = False
    spray_refusal: str | None = None
    seed: int = 0
    _rng: np.random.Generator = field(init=False, repr=False)
    _lock: threading.Lock = field(init=False, repr=False, default_factory=threading.Lock)

    def __post_init__(self) -> None:
        for name in ("drop_out", "drop_in"):
            v = getattr(self, name)
            if not 0.0 <= v < 1.0:
                raise FaultError(f"{name}: expected a probability in [0, 1), got {v!r}")
        if not self.delay_s >= 0.0:
            raise FaultError(f"delay_s: expected >= 0 seconds, got {self.delay_s!r}")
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
