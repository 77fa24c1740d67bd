"""Is the pump doing what the agent commands? The output read back from the autopilot.

A spray command's COMMAND_ACK says only that the autopilot took the command. What reaches the
pump is the output itself, which both autopilots report in ``SERVO_OUTPUT_RAW`` (µs) once that
stream is asked for: ArduPilot's ``SERVOn`` (``spray.servo_output``), PX4's output wired to
"Peripheral via Actuator Set n" (``spray.px4_pump_output``). :class:`PumpCheck` compares the two
and says when they disagree for longer than the output may lag. Pure state, no I/O: the agent
feeds it commands and reports with the time of each.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["PumpCheck"]


@dataclass
class PumpCheck:
    """``command(expected_us, now_s)`` after each spray command, ``observe(output_us, now_s)``
    on each output report; :attr:`state` is ``"unknown"`` (nothing commanded or reported yet),
    ``"confirmed"`` (within ``tolerance_us``), ``"pending"`` (a new command not yet followed,
    for less than ``settle_s``) or ``"mismatch"``."""

    tolerance_us: float = 10.0
    settle_s: float = 1.0
    expected_us: float | None = None
    commanded_at_s: float = 0.0
    confirmed: int = 0
    """Reports that matched the command."""
    mismatched: int = 0
    """Reports that disagreed after the settling time."""
    worst_error_us: float = 0.0
    state: str = "unknown"
    mismatch_since_s: float | None = None
    """When the reports began to disagree with the command, every one since (None: the last agreed
    or is still within the settling time)."""
    mismatch_run: int = 0
    """Reports in that run of disagreement."""
    last_output_us: float | None = None

    def off_for(self, now_s: float, reports: int = 2) -> float:
        """How long every report has disagreed with the command (0 unless at least ``reports``
        of them have): a pump that does not follow, stuck on or not spraying."""
        if self.mismatch_since_s is None or self.mismatch_run < reports:
            return 0.0
        return max(0.0, float(now_s) - self.mismatch_since_s)

    def command(self, expected_us: float | None, now_s: float) -> None:
        if expected_us is None:
            return
        if self.expected_us is None or abs(float(expected_us) - self.expected_us) > self.tolerance_us:
            self.commanded_at_s = float(now_s)
        self.expected_us = float(expected_us)

    def observe(self, output_us: float | None, now_s: float) -> str:
        """Fold one report; returns the new :attr:`state`."""
        if self.expected_us is None or output_us is None or not math.isfinite(output_us):
            return self.state
        self.last_output_us = float(output_us)
        err = abs(float(output_us) - self.expected_us)
        if err <= self.tolerance_us:
            self.confirmed += 1
            self.state = "confirmed"
        elif now_s - self.commanded_at_s <= self.settle_s:
            self.state = "pending"
        else:
            self.mismatched += 1
            self.worst_error_us = max(self.worst_error_us, err)
            self.state = "mismatch"
        if self.state == "mismatch":
            if self.mismatch_since_s is None:
                self.mismatch_since_s = float(now_s)
            self.mismatch_run += 1
        else:
            self.mismatch_since_s, self.mismatch_run = None, 0
        return self.state
