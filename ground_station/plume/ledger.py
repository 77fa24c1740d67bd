"""Mass ledger of the plume: every unit of pollutant is accounted for.

``expected() = initial + injected − neutralized + clipped``, where ``clipped`` is the (tiny,
roundoff-level) mass added when negative roundoff values are set to zero after a
transport step. ``balance_error(actual)`` compares the field's mass with it.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from .grid import PlumeInputError

__all__ = ["Ledger"]

log = logging.getLogger(__name__)

_TINY = 1e-300


@dataclass
class Ledger:
    """Running totals (pollutant units). Per-UAV arrays are sized on the first sink record."""

    initial: float = 0.0
    injected: float = 0.0
    neutralized: float = 0.0
    wasted_total: float = 0.0
    clipped: float = 0.0
    neutralized_per_uav: np.ndarray = field(default_factory=lambda: np.zeros(0))
    wasted_per_uav: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def record_injection(self, mass: float) -> None:
        """Add source mass released into the domain."""
        if not math.isfinite(mass) or mass < 0:
            raise PlumeInputError(f"ledger injection: expected a finite mass >= 0, got {mass!r}")
        self.injected += float(mass)

    def record_sinks(self, removed, wasted) -> None:
        """Add per-UAV pollutant removed and neutralizer wasted in one step."""
        removed = np.asarray(removed, dtype=float).reshape(-1)
        wasted = np.asarray(wasted, dtype=float).reshape(-1)
        if removed.shape != wasted.shape:
            raise PlumeInputError(f"ledger sinks: removed {removed.shape} and wasted {wasted.shape} differ in shape")
        n = removed.shape[0]
        if self.neutralized_per_uav.shape[0] == 0 and n > 0:
            self.neutralized_per_uav = np.zeros(n)
            self.wasted_per_uav = np.zeros(n)
        elif n and n != self.neutralized_per_uav.shape[0]:
            raise PlumeInputError(f"ledger sinks: expected {self.neutralized_per_uav.shape[0]} UAVs, got {n}")
        if n == 0:
            return
        self.neutralized_per_uav = self.neutralized_per_uav + removed
        self.wasted_per_uav = self.wasted_per_uav + wasted
        self.neutralized += float(removed.sum())
        self.wasted_total += float(wasted.sum())

    def record_clip(self, mass: float) -> None:
        """Add the mass created by clipping negative roundoff to zero (≥ 0)."""
        self.clipped += float(mass)

    def expected(self) -> float:
        """Mass the field should hold: ``initial + injected − neutralized + clipped``."""
        return self.initial + self.injected - self.neutralized + self.clipped

    def scale(self) -> float:
        """Mass scale for relative errors: everything that ever entered the domain."""
        return self.initial + self.injected + self.clipped

    def balance_error(self, actual_mass: float) -> float:
        """``|actual − expected| / max(scale, |actual|, tiny)``; should stay ≤ 1e-10."""
        denom = max(self.scale(), abs(actual_mass), _TINY)
        return abs(actual_mass - self.expected()) / denom

    def as_dict(self) -> dict:
        """Plain-data snapshot (for outputs)."""
        return {
            "initial": self.initial,
            "injected": self.injected,
            "neutralized": self.neutralized,
            "wasted": self.wasted_total,
            "clipped": self.clipped,
            "neutralized_per_uav": self.neutralized_per_uav.tolist(),
            "wasted_per_uav": self.wasted_per_uav.tolist(),
            "expected": self.expected(),
        }
