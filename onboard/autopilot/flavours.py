"""What differs between PX4 and ArduPilot (ArduCopter), as data plus pure functions.

Registry: ``AUTOPILOTS = {"px4": PX4, "ardupilot": ArduPilot}``, keyed by
``vehicles[i].flavour``. Backends never branch on the flavour's name; they ask
the flavour for mode numbers, command encodings and which pre-flight sequence
to run (``preflight_kind``: ``"offboard"`` for PX4, ``"guided"`` for ArduPilot).

Facts (docs/AUTOPILOTS.md): PX4 HEARTBEAT custom_mode holds the main mode in
bits 16–23 and the sub-mode in bits 24–31; OFFBOARD = main 6; NAV_TAKEOFF param7
is AMSL. ArduCopter custom_mode is the mode number (GUIDED 4); NAV_TAKEOFF
param7 is relative to home. PX4 sprays through DO_SET_ACTUATOR (187), ArduPilot
through DO_SET_SERVO (183) on a plain servo output.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from sprayswarm import linkmodel

__all__ = [
    "Flavour",
    "PX4",
    "ArduPilot",
    "AUTOPILOTS",
    "get_flavour",
    "MAV_CMD",
    "PX4_MAIN_MODES",
    "PX4_AUTO_SUB_MODES",
    "COPTER_MODES",
    "px4_custom_mode",
]

MAV_CMD = {
    "NAV_RETURN_TO_LAUNCH": 20,
    "NAV_LAND": 21,
    "NAV_TAKEOFF": 22,
    "DO_SET_MODE": 176,
    "DO_SET_SERVO": 183,
    "DO_SET_ACTUATOR": 187,
    "COMPONENT_ARM_DISARM": 400,
    "SET_MESSAGE_INTERVAL": 511,
}
MAV_CMD_NAMES = {v: k for k, v in MAV_CMD.items()}
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12

PX4_MAIN_MODES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED", 8: "RATTITUDE"}
PX4_AUTO_SUB_MODES = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND", 8: "FOLLOW_TARGET", 9: "PRECLAND"}
COPTER_MODES = {
    0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL", 7: "CIRCLE",
    9: "LAND", 11: "DRIFT", 13: "SPORT", 14: "FLIP", 15: "AUTOTUNE", 16: "POSHOLD", 17: "BRAKE",
    18: "THROW", 20: "GUIDED_NOGPS", 21: "SMART_RTL",
}

NAN = float("nan")


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4 HEARTBEAT custom_mode from main mode and sub-mode (bits 16–23, 24–31)."""
    return (main & 0xFF) << 16 | (sub & 0xFF) << 24


MULTIROTOR_TYPES = frozenset({2, 3, 4, 13, 14, 15, 29, 35, 43})
"""MAV_TYPE of the vehicles the agent flies: QUADROTOR, COAXIAL, HELICOPTER, HEXAROTOR, OCTOROTOR,
TRICOPTER, DODECAROTOR, DECAROTOR, GENERIC_MULTIROTOR (a Plane, Rover or VTOL numbers its modes
otherwise)."""

AUTOPILOT_NAMES = {3: "ArduPilot", 12: "PX4", 0: "a generic autopilot", 8: "no autopilot (MAV_AUTOPILOT_INVALID)"}


@dataclass(frozen=True)
class Flavour:
    """One autopilot flavour. ``modes`` maps a mode name to DO_SET_MODE (param2, param3)."""

    name: str
    mav_autopilot: int
    control_mode: str
    """Mode in which the agent flies position targets (OFFBOARD / GUIDED)."""
    preflight_kind: str
    """"offboard" (PX4: stream, switch, arm, climb on setpoint) or "guided" (ArduPilot)."""
    hold_mode: str
    land_mode: str
    rtl_mode: str
    takeoff_alt_is_amsl: bool
    modes: dict[str, tuple[int, int]] = field(default_factory=dict)

    # -- modes ----------------------------------------------------------------
    def mode_name(self, base_mode: int, custom_mode: int) -> str:
        raise NotImplementedError

    def set_mode_params(self, mode: str) -> tuple[float, ...]:
        """DO_SET_MODE params 1–7 for ``mode`` (a name from :attr:`modes`)."""
        try:
            p2, p3 = self.modes[mode]
        except KeyError:
            raise ValueError(f"{self.name}: unknown mode {mode!r}, expected one of {sorted(self.modes)}") from None
        return (float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(p2), float(p3), 0.0, 0.0, 0.0, 0.0)

    param_bytewise: bool = False
    """PARAM_VALUE carries an integer parameter's bytes in its float (PX4), not the integer
    cast to a float (ArduPilot)."""

    def decode_param(self, raw: float, param_type: int) -> float:
        """The number in a PARAM_VALUE's ``param_value`` of MAV_PARAM_TYPE ``param_type``."""
        return linkmodel.param_from_wire(raw, param_type, self.param_bytewise)

    def check_heartbeat(self, autopilot: int | None, vehicle_type: int | None, who: str) -> None:
        """Raise :class:`~onboard.autopilot.errors.WrongAutopilot` unless the heartbeat's
        ``autopilot`` is this flavour's and its ``vehicle_type`` a multirotor (``None``: not
        reported, not checked). ``who`` names the vehicle and its link."""
        from .errors import WrongAutopilot

        if autopilot is not None and autopilot != self.mav_autopilot:
            raise WrongAutopilot(
                f"{who}: the autopilot is {AUTOPILOT_NAMES.get(autopilot, f'MAV_AUTOPILOT {autopilot}')}, but the "
                f"mission's flavour is {self.name!r} ({AUTOPILOT_NAMES[self.mav_autopilot]}): expected the "
                "vehicle's flavour to match its autopilot")
        if vehicle_type is not None and vehicle_type not in MULTIROTOR_TYPES:
            raise WrongAutopilot(
                f"{who}: the vehicle is MAV_TYPE {vehicle_type}, not a multirotor: expected a copter "
                f"(MAV_TYPE {sorted(MULTIROTOR_TYPES)}), whose modes the agent flies")

    # -- take-off ---------------------------------------------------------------
    def takeoff_param7(self, alt_rel_m: float, home_alt_amsl_m: float | None) -> float:
        """NAV_TAKEOFF param7 for a take-off to ``alt_rel_m`` above home.

        PX4 wants AMSL (home AMSL + alt), ArduPilot the relative altitude.
        """
        if not self.takeoff_alt_is_amsl:
            return float(alt_rel_m)
        if home_alt_amsl_m is None or not math.isfinite(home_alt_amsl_m):
            raise ValueError(f"{self.name}: NAV_TAKEOFF needs the home AMSL altitude (HOME_POSITION), none received")
        return float(home_alt_amsl_m + alt_rel_m)

    # -- spray ------------------------------------------------------------------
    output_message: str = "SERVO_OUTPUT_RAW"
    """The stream that reports the pump's output (µs), asked for by the agent."""

    def spray_command(self, rate: float, spray_cfg, pump_max_rate: float) -> tuple[int, tuple[float, ...]]:
        """(MAV_CMD id, params 1–7) commanding spray ``rate`` (units/s)."""
        raise NotImplementedError

    def pump_output_index(self, spray_cfg) -> int:
        """1-based output (SERVO_OUTPUT_RAW servo n) wired to the pump."""
        raise NotImplementedError

    def pump_expected_us(self, rate: float, spray_cfg, pump_max_rate: float) -> float:
        """The pump output (µs) that the spray command for ``rate`` should produce."""
        raise NotImplementedError

    def pump_output_us(self, telem, spray_cfg) -> float | None:
        """The pump output reported in ``telem.servo_raw_us`` (µs), or None before any report."""
        k = self.pump_output_index(spray_cfg)
        raw = telem.servo_raw_us
        return float(raw[k - 1]) if len(raw) >= k else None


class _PX4(Flavour):
    def mode_name(self, base_mode: int, custom_mode: int) -> str:
        if not base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return "UNKNOWN"
        main = (custom_mode >> 16) & 0xFF
        sub = (custom_mode >> 24) & 0xFF
        name = PX4_MAIN_MODES.get(main, f"MODE_{main}")
        if main == 4:
            return f"AUTO.{PX4_AUTO_SUB_MODES.get(sub, str(sub))}"
        return name

    def spray_command(self, rate: float, spray_cfg, pump_max_rate: float) -> tuple[int, tuple[float, ...]]:
        value = float(linkmodel.spray_to_actuator(rate, pump_max_rate))
        params = [NAN] * 6 + [0.0]  # NaN = leave that output unchanged; param7 = actuator set 0
        params[spray_cfg.actuator_index - 1] = value
        return MAV_CMD["DO_SET_ACTUATOR"], tuple(params)

    def pump_output_index(self, spray_cfg) -> int:
        return int(spray_cfg.px4_pump_output)

    def pump_expected_us(self, rate: float, spray_cfg, pump_max_rate: float) -> float:
        # PX4 maps an actuator-set value in [-1, 1] onto the output's PWM min..max, 1000..2000 µs by default
        return 1500.0 + 500.0 * float(linkmodel.spray_to_actuator(rate, pump_max_rate))


class _ArduPilot(Flavour):
    def mode_name(self, base_mode: int, custom_mode: int) -> str:
        return COPTER_MODES.get(custom_mode, f"MODE_{custom_mode}")

    def spray_command(self, rate: float, spray_cfg, pump_max_rate: float) -> tuple[int, tuple[float, ...]]:
        pwm = int(linkmodel.spray_to_pwm(rate, pump_max_rate, spray_cfg.pwm_min_us, spray_cfg.pwm_max_us))
        return MAV_CMD["DO_SET_SERVO"], (float(spray_cfg.servo_output), float(pwm), 0.0, 0.0, 0.0, 0.0, 0.0)

    def pump_output_index(self, spray_cfg) -> int:
        return int(spray_cfg.servo_output)

    def pump_expected_us(self, rate: float, spray_cfg, pump_max_rate: float) -> float:
        return float(linkmodel.spray_to_pwm(rate, pump_max_rate, spray_cfg.pwm_min_us, spray_cfg.pwm_max_us))


PX4 = _PX4(
    name="px4",
    mav_autopilot=MAV_AUTOPILOT_PX4,
    control_mode="OFFBOARD",
    preflight_kind="offboard",
    hold_mode="AUTO.LOITER",
    land_mode="AUTO.LAND",
    rtl_mode="AUTO.RTL",
    takeoff_alt_is_amsl=True,
    param_bytewise=True,
    modes={
        "MANUAL": (1, 0),
        "POSCTL": (3, 0),
        "OFFBOARD": (6, 0),
        "AUTO.TAKEOFF": (4, 2),
        "AUTO.LOITER": (4, 3),
        "AUTO.RTL": (4, 5),
        "AUTO.LAND": (4, 6),
    },
)

ArduPilot = _ArduPilot(
    name="ardupilot",
    mav_autopilot=MAV_AUTOPILOT_ARDUPILOTMEGA,
    control_mode="GUIDED",
    preflight_kind="guided",
    hold_mode="BRAKE",
    land_mode="LAND",
    rtl_mode="RTL",
    takeoff_alt_is_amsl=False,
    modes={name: (num, 0) for num, name in COPTER_MODES.items()},
)

AUTOPILOTS: dict[str, Flavour] = {"px4": PX4, "ardupilot": ArduPilot}


def get_flavour(name: str) -> Flavour:
    """Registry lookup with a one-line error."""
    try:
        return AUTOPILOTS[name]
    except KeyError:
        raise ValueError(f"vehicles.flavour: expected one of {sorted(AUTOPILOTS)}, got {name!r}") from None
