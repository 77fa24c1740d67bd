"""What differs between the PX4 and ArduPilot (ArduCopter) mock autopilots.

One class per flavour; the mock calls these hooks and never branches on a
flavour name. Registry: :data:`FLAVOURS` ``{"px4": PX4(), "ardupilot": ArduPilot()}``.

Mode roles used by the mock: ``guided`` (position targets obeyed: PX4 OFFBOARD,
ArduPilot GUIDED), ``hold``, ``rtl``, ``land``, ``takeoff`` (PX4 AUTO.TAKEOFF;
ArduPilot takes off inside GUIDED), ``initial``.
"""

from __future__ import annotations

import math
import os
from typing import TYPE_CHECKING

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import ardupilotmega as mav  # noqa: E402

from sprayswarm import linkmodel  # noqa: E402

if TYPE_CHECKING:  # pragma: no cover
    from sim_bridge.mock import MockAutopilot

__all__ = ["Flavour", "PX4", "ArduPilot", "FLAVOURS", "px4_custom_mode"]

R = mav  # MAV_RESULT_* live in the dialect module

POS_MASK = 0b111  # type_mask bits 0..2: x, y, z ignored
Z_MASK = 0b100


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4 HEARTBEAT custom_mode: main mode in bits 16–23, sub-mode in bits 24–31."""
    return (main << 16) | (sub << 24)


class Flavour:
    """Base: hooks the mock calls. Subclasses override what their autopilot does."""

    name: str = ""
    autopilot: int = mav.MAV_AUTOPILOT_GENERIC
    mav_type: int = mav.MAV_TYPE_QUADROTOR
    modes: dict[str, int] = {}
    roles: dict[str, str] = {}
    armable_modes: frozenset[str] = frozenset()
    param_encoding: str = "c_cast"
    output_message: str = "SERVO_OUTPUT_RAW"
    statustext_needs_gcs: bool = False
    """PX4 sends STATUSTEXT only on a link that has heard a heartbeat of MAV_TYPE_GCS (its
    ``is_gcs_connected``; seen on PX4 SIH: none to an onboard controller's heartbeat)."""
    prearm_delay_s: float = 0.0
    """The autopilot's seconds from boot until it can arm (each flavour says what it waits for
    meanwhile: PX4 a stable heading, ArduCopter its GPS fix, EKF origin and GPS use)."""
    refusal_result: int = mav.MAV_RESULT_FAILED
    """The COMMAND_ACK result of an arm or a mode change the autopilot refuses now."""
    stage_texts: dict[str, str] = {}
    """The STATUSTEXT said when a start-up stage is reached ("origin", "position")."""
    needs_offboard_stream: bool = False
    flight_sw_version: int = 0
    unasked_intervals_s: dict[str, float] = {"HEARTBEAT": 1.0}
    """What the autopilot streams on a new link before anyone asks (message -> interval, s).
    Everything else is sent only once asked for with SET_MESSAGE_INTERVAL or REQUEST_MESSAGE,
    as on the real autopilots: a mock that streams everything hides a client that never asks."""
    origin_on_change_only: bool = False
    """PX4 sends GPS_GLOBAL_ORIGIN only when the EKF origin changes: never on request, never on
    a stream, so a client that waits for it waits forever."""

    # Modes --------------------------------------------------------------
    def custom_mode(self, mode: str) -> int:
        return self.modes[mode]

    def decode_mode(self, param2: float, param3: float) -> str | None:
        """DO_SET_MODE param2 (and param3) -> mode name, or None if unknown."""
        want = int(param2)
        for name, cm in self.modes.items():
            if cm == want:
                return name
        return None

    def mode_name(self, custom_mode: int) -> str | None:
        for name, cm in self.modes.items():
            if cm == custom_mode:
                return name
        return None

    # Parameters ---------------------------------------------------------
    def default_params(self, spray_cfg, tank_capacity: float) -> dict[str, tuple[float, int]]:
        """``{name: (value, MAV_PARAM_TYPE)}``."""
        return {}

    def encode_param(self, value: float, ptype: int) -> float:
        """The float put in PARAM_VALUE.param_value (C cast or PX4's bytewise ints)."""
        return linkmodel.param_to_wire(value, ptype, self.param_encoding == "bytewise")

    def decode_param(self, raw: float, ptype: int) -> float:
        return linkmodel.param_from_wire(raw, ptype, self.param_encoding == "bytewise")

    @property
    def capabilities(self) -> int:
        c = (
            mav.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
            | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
            | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
            | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        )
        if self.param_encoding == "bytewise":
            return c | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
        return c | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST

    # Behaviour hooks ----------------------------------------------------
    # Start-up comes in three stages, each no earlier than the one before:
    def fix_ready(self, m: "MockAutopilot") -> bool:
        """Whether the GPS has a 3D fix (GPS_RAW_INT, GLOBAL_POSITION_INT's place)."""
        return True

    def origin_ready(self, m: "MockAutopilot") -> bool:
        """Whether the EKF origin and home exist (GPS_GLOBAL_ORIGIN, HOME_POSITION)."""
        return True

    def position_ready(self, m: "MockAutopilot") -> bool:
        """Whether the EKF uses GPS: LOCAL_POSITION_NED, arming and the position modes."""
        return True

    def mode_refusal(self, m: "MockAutopilot", mode: str) -> tuple[int, str] | None:
        """``(MAV_RESULT, statustext)`` if entering ``mode`` is refused now."""
        return None

    def arm_refusal(self, m: "MockAutopilot") -> str | None:
        """A pre-arm failure text, or None if arming is allowed."""
        return None

    def takeoff(self, m: "MockAutopilot", params: list[float]) -> int:
        """MAV_CMD_NAV_TAKEOFF with its seven params."""
        return R.MAV_RESULT_UNSUPPORTED

    def health_refusal(self, text: str) -> str:
        """The arm refusal's text while a health check fails (ArduPilot names the check)."""
        return f"PreArm: {text}"

    def relative_target_alt(self, m: "MockAutopilot", alt_rel_m: float) -> float:
        """A MAV_FRAME_GLOBAL_RELATIVE_ALT setpoint's altitude above the mission origin: home
        sits :attr:`~sim_bridge.faults.Faults.home_offset_m` above it (ArduPilot's conversion)."""
        return alt_rel_m + m.faults.home_offset_m

    def accepts_target(self, type_mask: int) -> bool:
        """Whether a SET_POSITION_TARGET_* with this type_mask sets a position target."""
        return not (type_mask & 0b011)

    def accepts_global_target(self, type_mask: int) -> bool:
        """The same for SET_POSITION_TARGET_GLOBAL_INT."""
        return self.accepts_target(type_mask)

    def set_servo(self, m: "MockAutopilot", servo: int, pwm: float) -> int:
        return R.MAV_RESULT_UNSUPPORTED

    def set_actuator(self, m: "MockAutopilot", values: list[float]) -> int:
        return R.MAV_RESULT_UNSUPPORTED

    def sprayer(self, m: "MockAutopilot", on: float) -> int:
        return R.MAV_RESULT_UNSUPPORTED

    def spray_command(self, m: "MockAutopilot", now_s: float) -> float:
        """Spray rate commanded to the pump right now (units/s)."""
        return 0.0

    def on_tick(self, m: "MockAutopilot", now_s: float) -> None:
        """Failsafes and timers; ``now_s`` is the mock's clock (mission time in lockstep)."""

    offboard_takeoff: bool = False
    """Armed on the ground in the guided role, a position setpoint above it makes it take off
    (PX4 OFFBOARD does; ArduCopter GUIDED waits for NAV_TAKEOFF)."""

    def after_takeoff_mode(self, m: "MockAutopilot") -> str:
        return m.mode

    def send_outputs(self, m: "MockAutopilot") -> None:
        """Send the servo/actuator output status message."""


class PX4(Flavour):
    """PX4 multicopter: OFFBOARD with proof of life, DO_SET_ACTUATOR payload, AMSL takeoff,
    and taking off in OFFBOARD on a setpoint above it."""

    offboard_takeoff = True

    name = "px4"
    autopilot = mav.MAV_AUTOPILOT_PX4
    modes = {
        "MANUAL": px4_custom_mode(1),
        "ALTCTL": px4_custom_mode(2),
        "POSCTL": px4_custom_mode(3),
        "READY": px4_custom_mode(4, 1),
        "TAKEOFF": px4_custom_mode(4, 2),
        "LOITER": px4_custom_mode(4, 3),
        "MISSION": px4_custom_mode(4, 4),
        "RTL": px4_custom_mode(4, 5),
        "LAND": px4_custom_mode(4, 6),
        "ACRO": px4_custom_mode(5),
        "OFFBOARD": px4_custom_mode(6),
        "STABILIZED": px4_custom_mode(7),
    }
    roles = {"guided": "OFFBOARD", "hold": "LOITER", "rtl": "RTL", "land": "LAND", "takeoff": "TAKEOFF", "initial": "POSCTL"}
    armable_modes = frozenset({"MANUAL", "ALTCTL", "POSCTL", "LOITER", "TAKEOFF", "OFFBOARD", "STABILIZED", "ACRO", "MISSION"})
    param_encoding = "bytewise"
    output_message = "SERVO_OUTPUT_RAW"
    needs_offboard_stream = True
    statustext_needs_gcs = True
    prearm_delay_s = 2.0
    """A fresh PX4 refuses to arm while its EKF's heading innovation check fails ("Preflight
    Fail: heading estimate not stable", seen on SIH and accepted about 2 s later; the
    estimator check's pre_flt_fail_innov_heading)."""
    refusal_result = mav.MAV_RESULT_TEMPORARILY_REJECTED
    """Commander acknowledges a denied arm or mode change with TEMPORARILY_REJECTED (its
    COMPONENT_ARM_DISARM and DO_SET_MODE cases; seen on SIH for a health failure)."""
    flight_sw_version = (1 << 24) | (15 << 16) | (0 << 8) | 255  # v1.15.0 official
    # PX4's onboard-mode link streams all of this unasked (measured on SIH: GPS_RAW_INT,
    # HOME_POSITION and SERVO_OUTPUT_RAW among it), but not GPS_GLOBAL_ORIGIN. The rates are
    # lower than PX4's own (50 Hz positions): many mocks share a core, and clients set them.
    unasked_intervals_s = {
        "HEARTBEAT": 1.0, "SYS_STATUS": 1.0, "GPS_RAW_INT": 1.0, "GLOBAL_POSITION_INT": 0.1,
        "LOCAL_POSITION_NED": 0.1, "ATTITUDE": 0.1, "HOME_POSITION": 1.0, "BATTERY_STATUS": 1.0,
        "EXTENDED_SYS_STATE": 1.0, "SERVO_OUTPUT_RAW": 0.2, "VFR_HUD": 0.5,
    }
    origin_on_change_only = True
    TAKEOFF_FAR_M = 1000.0
    """A NAV_TAKEOFF whose finite param5/6 lie farther than this never leaves the ground."""

    # COM_OBL_RC_ACT: 0 Position, 1 Altitude, 2 Manual, 3 RTL, 4 Land, 5 Hold, 6 Terminate, 7 Disarm.
    # The mock has no RC, so Position/Altitude/Manual fall back to Hold like PX4 without RC.
    OBL_ACTIONS = {0: "LOITER", 1: "LOITER", 2: "LOITER", 3: "RTL", 4: "LAND", 5: "LOITER", 6: "LAND", 7: "LAND"}

    def accepts_global_target(self, type_mask):
        # PX4 takes a global position only with x, y and z all given (its mavlink_receiver: the
        # whole position is dropped if any is masked; a local one goes axis by axis)
        return not (type_mask & POS_MASK)

    def decode_mode(self, param2: float, param3: float) -> str | None:
        main = int(param2)
        sub = 0 if (param3 is None or math.isnan(param3)) else int(param3)
        if main == 4 and sub == 0:
            sub = 3  # AUTO without sub-mode: LOITER
        return self.mode_name(px4_custom_mode(main, sub if main == 4 else 0))

    def default_params(self, spray_cfg, tank_capacity):
        i, f = mav.MAV_PARAM_TYPE_INT32, mav.MAV_PARAM_TYPE_REAL32
        p = {
            "COM_OF_LOSS_T": (1.0, f),
            "COM_OBL_RC_ACT": (0, i),
            "COM_RCL_EXCEPT": (4, i),
            "MIS_TAKEOFF_ALT": (2.5, f),
            "COM_DISARM_PRFLT": (10.0, f),
            "NAV_DLL_ACT": (0, i),
            "COM_DL_LOSS_T": (10, i),
            "MPC_XY_VEL_MAX": (12.0, f),
            "MPC_Z_VEL_MAX_UP": (3.0, f),
            "RTL_RETURN_ALT": (30.0, f),
            "MAV_SYS_ID": (1, i),
            "SYS_AUTOSTART": (10016, i),
        }
        for k in range(5, self.N_OUTPUTS + 1):
            p[f"PWM_MAIN_FUNC{k}"] = (0, i)
        # The pump output: "Peripheral via Actuator Set n" is function 300 + n (PX4 1.13+).
        p[f"PWM_MAIN_FUNC{spray_cfg.px4_pump_output}"] = (300 + spray_cfg.actuator_index, i)
        return p

    def mode_refusal(self, m, mode):
        if mode == "OFFBOARD" and not m.offboard_signal_ok():
            return self.refusal_result, "Switching to Offboard is currently not available"
        return None

    def arm_refusal(self, m):
        if m.uptime_s() < m.prearm_delay_s:
            return "Preflight Fail: heading estimate not stable"
        if m.mode not in self.armable_modes:
            return f"Arming denied: not possible in {m.mode}"
        if m.mode == "OFFBOARD" and not m.offboard_signal_ok():
            return "Arming denied: offboard signal lost"
        return None

    def takeoff(self, m, params):
        param7 = params[6]
        if not m.armed:
            m.statustext("Takeoff denied: disarmed", mav.MAV_SEVERITY_CRITICAL)
            return R.MAV_RESULT_DENIED
        lat, lon = params[4], params[5]
        if math.isfinite(lat) and math.isfinite(lon):
            # PX4's navigator takes finite param5/6 as the take-off position (0/0 is latitude 0,
            # longitude 0): it accepts, enters AUTO.TAKEOFF and never climbs, then disarms
            here = m.geo.to_latlon(*m.state.pos[0])
            far_m = math.hypot((lat - here[0]) * m.geo.m_per_deg_lat, (lon - here[1]) * m.geo.m_per_deg_lon)
            if far_m > self.TAKEOFF_FAR_M:
                m.set_mode("TAKEOFF", announce=False)  # (on_tick's preflight disarm follows)
                return R.MAV_RESULT_ACCEPTED
        if math.isnan(param7):
            alt_rel = m.param("MIS_TAKEOFF_ALT")
        else:
            alt_rel = param7 - m.geo.alt0_m  # PX4: param7 is AMSL
        if alt_rel <= 0:
            return R.MAV_RESULT_DENIED
        m.begin_takeoff(alt_rel)
        m.set_mode("TAKEOFF", announce=False)
        return R.MAV_RESULT_ACCEPTED

    def after_takeoff_mode(self, m):
        return "LOITER" if m.mode == "TAKEOFF" else m.mode

    def health_refusal(self, text):
        return "Arming denied: Resolve system health failures first"  # the check was named once, earlier

    def relative_target_alt(self, m, alt_rel_m):
        # PX4's mavlink_receiver: local z = home − alt − ref, where ref is the EKF origin (the
        # mission origin here). Right only while home is at the origin's altitude.
        return alt_rel_m - m.faults.home_offset_m

    def set_actuator(self, m, values):
        idx = m.spray_cfg.actuator_index - 1
        v = values[idx]
        if v is not None and not math.isnan(v):
            if not -1.0 <= v <= 1.0:
                return R.MAV_RESULT_DENIED
            m.actuator[idx] = float(v)
        for k, x in enumerate(values):
            if k != idx and x is not None and not math.isnan(x) and -1.0 <= x <= 1.0:
                m.actuator[k] = float(x)
        return R.MAV_RESULT_ACCEPTED

    def spray_command(self, m, now_s):
        return linkmodel.actuator_to_spray(m.actuator[m.spray_cfg.actuator_index - 1], m.params_vehicle.pump_max_rate)

    def on_tick(self, m, now_s):
        # COM_DISARM_PRFLT: armed and no take-off since, in any mode (PX4 SIH, armed in
        # AUTO.LOITER on the ground: disarmed 10 s later with this text, 2026-12-25)
        if _armed_on_ground_for(m) > m.param("COM_DISARM_PRFLT") > 0:
            m.armed = False
            m.statustext("Disarmed by auto preflight disarming", mav.MAV_SEVERITY_INFO)
        if m.mode == "OFFBOARD" and not m.offboard_signal_ok():
            action = self.OBL_ACTIONS.get(int(m.param("COM_OBL_RC_ACT")), "LOITER")
            m.statustext(f"Failsafe activated: no offboard, {action}", mav.MAV_SEVERITY_WARNING)
            m.set_mode(action, announce=False)

    N_OUTPUTS = 16

    def send_outputs(self, m):
        """SERVO_OUTPUT_RAW: motors on 1–4; an output whose PWM_MAIN_FUNCn is "Peripheral via
        Actuator Set k" (300 + k) carries actuator k mapped from [−1, 1] to 1000–2000 µs."""
        pwm = [0] * self.N_OUTPUTS
        for k in range(4):
            pwm[k] = 1500 if m.armed else 900
        for n in range(5, self.N_OUTPUTS + 1):
            func = int(m.param(f"PWM_MAIN_FUNC{n}", 0))
            if 301 <= func <= 306:
                pwm[n - 1] = int(round(1500 + 500 * m.actuator[func - 301]))
        m.send(m.tx.servo_output_raw_encode(m.time_usec() & 0xFFFFFFFF, 0, *pwm))


class ArduPilot(Flavour):
    """ArduCopter: GUIDED, EKF-origin pre-arm, relative takeoff, SERVOn outputs, sprayer, GCS failsafe."""

    name = "ardupilot"
    autopilot = mav.MAV_AUTOPILOT_ARDUPILOTMEGA
    modes = {
        "STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6,
        "CIRCLE": 7, "LAND": 9, "DRIFT": 11, "SPORT": 13, "POSHOLD": 16, "BRAKE": 17, "SMART_RTL": 21,
    }
    roles = {"guided": "GUIDED", "hold": "BRAKE", "rtl": "RTL", "land": "LAND", "takeoff": "GUIDED", "initial": "STABILIZE"}
    armable_modes = frozenset({"STABILIZE", "ACRO", "ALT_HOLD", "GUIDED", "LOITER", "DRIFT", "SPORT", "POSHOLD"})
    position_modes = frozenset({"AUTO", "GUIDED", "LOITER", "RTL", "CIRCLE", "POSHOLD", "BRAKE", "SMART_RTL"})
    param_encoding = "c_cast"
    output_message = "SERVO_OUTPUT_RAW"
    prearm_delay_s = 2.0
    flight_sw_version = (4 << 24) | (5 << 16) | (7 << 8) | 255  # 4.5.7 official
    N_SERVOS = 16
    TURN_ON_DELAY_S = 0.1  # AC_Sprayer: AC_SPRAYER_DEFAULT_TURN_ON_DELAY 100 ms
    SHUT_OFF_DELAY_S = 1.0  # AC_SPRAYER_DEFAULT_SHUT_OFF_DELAY 1000 ms
    FUNC_PUMP, FUNC_SPINNER = 22, 23

    def default_params(self, spray_cfg, tank_capacity):
        i8, i16, f = mav.MAV_PARAM_TYPE_INT8, mav.MAV_PARAM_TYPE_INT16, mav.MAV_PARAM_TYPE_REAL32
        if spray_cfg.servo_output > self.N_SERVOS:
            raise ValueError(f"spray.servo_output: the ArduPilot mock has outputs 1..{self.N_SERVOS}, got {spray_cfg.servo_output}")
        p = {
            "SPRAY_ENABLE": (0, i8),
            "SPRAY_PUMP_RATE": (10.0, f),
            "SPRAY_PUMP_MIN": (0, i8),
            "SPRAY_SPEED_MIN": (100, i16),
            "SPRAY_SPINNER": (1300, i16),
            "FS_GCS_ENABLE": (0, i8),
            "FS_GCS_TIMEOUT": (5.0, f),
            "SYSID_MYGCS": (255, i16),
            "SYSID_THISMAV": (1, i16),
            "WPNAV_SPEED": (1000.0, f),
            "RTL_ALT": (1500, i16),
            "DISARM_DELAY": (10, i16),
        }
        for k in range(1, self.N_SERVOS + 1):
            p[f"SERVO{k}_FUNCTION"] = (33 + k - 1 if k <= 4 else 0, i16)
            lo, hi = (spray_cfg.pwm_min_us, spray_cfg.pwm_max_us) if k == spray_cfg.servo_output else (1100, 1900)
            p[f"SERVO{k}_MIN"] = (lo, i16)
            p[f"SERVO{k}_MAX"] = (hi, i16)
        return p

    stage_texts = {"origin": "EKF3 IMU0 origin set", "position": "EKF3 IMU0 is using GPS"}
    FIX_AT, ORIGIN_AT = 0.25, 0.5
    """The GPS fix and the EKF origin (with home) come at these fractions of
    :attr:`prearm_delay_s`; the EKF uses GPS, and so may arm, at its end. Measured on the
    ArduCopter SITL (boot times): a 3D fix at 10.2 s (GLOBAL_POSITION_INT is 0/0/0 before it),
    "EKF3 IMU0 origin set" with GPS_GLOBAL_ORIGIN and HOME_POSITION at 20.0 s, "EKF3 IMU0 is
    using GPS" and the first LOCAL_POSITION_NED at 41.6 s. The mock keeps the proportions and
    not the 40 s."""

    def fix_ready(self, m):
        return m.uptime_s() >= self.FIX_AT * m.prearm_delay_s

    def origin_ready(self, m):
        return m.uptime_s() >= self.ORIGIN_AT * m.prearm_delay_s

    def position_ready(self, m):
        return m.uptime_s() >= m.prearm_delay_s

    def mode_refusal(self, m, mode):
        if mode in self.position_modes and not self.position_ready(m):
            # Copter::mode_change_failed's words (ArduCopter/mode.cpp)
            return self.refusal_result, f"Mode change to {mode} failed: requires position"
        return None

    def arm_refusal(self, m):
        if not self.position_ready(m):
            return "PreArm: EKF3 waiting for GPS config data" if not self.origin_ready(m) else "PreArm: Need Position Estimate"
        if m.mode not in self.armable_modes:
            return "Arm: Mode not armable"
        return None

    def takeoff(self, m, params):
        param7 = params[6]
        if m.mode != "GUIDED" or not m.armed or not m.on_ground():
            return R.MAV_RESULT_FAILED
        if math.isnan(param7) or param7 <= 0:
            return R.MAV_RESULT_FAILED
        m.begin_takeoff(float(param7) + m.faults.home_offset_m)  # ArduCopter: param7 is relative to home
        return R.MAV_RESULT_ACCEPTED

    def accepts_target(self, type_mask):
        # ArduCopter ignores the whole target if any position bit, z included, is masked.
        return not (type_mask & POS_MASK)

    def set_servo(self, m, servo, pwm):
        servo = int(servo)
        if not 1 <= servo <= self.N_SERVOS:
            return R.MAV_RESULT_FAILED
        if int(m.param(f"SERVO{servo}_FUNCTION")) != 0:
            m.statustext(f"ServoRelayEvent: Channel {servo} is already in use", mav.MAV_SEVERITY_INFO)
            return R.MAV_RESULT_DENIED
        m.servo_pwm[servo - 1] = int(pwm)
        return R.MAV_RESULT_ACCEPTED

    def sprayer(self, m, on):
        if on == 1.0:
            m.sprayer_running = True
        elif on == 0.0:
            m.sprayer_running = False
        return R.MAV_RESULT_ACCEPTED

    def _update_sprayer(self, m, now_s):
        """AC_Sprayer::update: pump % = ground speed (cm/s) × SPRAY_PUMP_RATE/100, floored by
        SPRAY_PUMP_MIN, with the SPRAY_SPEED_MIN on/off hysteresis timers."""
        st = m.sprayer_state
        pump_outputs = [k for k in range(self.N_SERVOS) if int(m.param(f"SERVO{k + 1}_FUNCTION")) == self.FUNC_PUMP]
        spinner_outputs = [k for k in range(self.N_SERVOS) if int(m.param(f"SERVO{k + 1}_FUNCTION")) == self.FUNC_SPINNER]
        enabled = int(m.param("SPRAY_ENABLE")) == 1
        if not (enabled and m.sprayer_running and m.armed) or not pump_outputs:
            st.update(spraying=False, over_t=None, under_t=None)
        else:
            speed_cms = float(math.hypot(*m.state.vel[0])) * 100.0
            spraying = st["spraying"]
            if speed_cms >= m.param("SPRAY_SPEED_MIN"):
                if not spraying:
                    if st["over_t"] is None:
                        st["over_t"] = now_s
                    elif now_s - st["over_t"] > self.TURN_ON_DELAY_S:
                        spraying, st["over_t"] = True, None
                st["under_t"] = None
            else:
                if spraying:
                    if st["under_t"] is None:
                        st["under_t"] = now_s
                    elif now_s - st["under_t"] > self.SHUT_OFF_DELAY_S:
                        spraying, st["under_t"] = False, None
                st["over_t"] = None
            st["spraying"] = spraying
            if spraying:
                pos = speed_cms * m.param("SPRAY_PUMP_RATE")
                pos = min(max(pos, 100.0 * m.param("SPRAY_PUMP_MIN")), 10000.0)
                for k in pump_outputs:
                    lo, hi = m.param(f"SERVO{k + 1}_MIN"), m.param(f"SERVO{k + 1}_MAX")
                    m.servo_pwm[k] = int(round(lo + pos / 10000.0 * (hi - lo)))
                for k in spinner_outputs:
                    m.servo_pwm[k] = int(m.param("SPRAY_SPINNER"))
                return
        for k in pump_outputs + spinner_outputs:
            m.servo_pwm[k] = int(m.param(f"SERVO{k + 1}_MIN"))

    def spray_command(self, m, now_s):
        self._update_sprayer(m, now_s)
        cfg = m.spray_cfg
        return linkmodel.pwm_to_spray(
            m.servo_pwm[cfg.servo_output - 1], m.params_vehicle.pump_max_rate, cfg.pwm_min_us, cfg.pwm_max_us
        )

    def on_tick(self, m, now_s):
        # DISARM_DELAY: armed on the ground without taking off (ArduCopter 4.7 SITL, armed in
        # GUIDED with no NAV_TAKEOFF: "Disarming motors" 10 s later, 2026-12-25)
        if _armed_on_ground_for(m) > m.param("DISARM_DELAY") > 0:
            m.armed = False
            m.statustext("Disarming motors", mav.MAV_SEVERITY_INFO)
            return
        # GCS failsafe: heartbeats from SYSID_MYGCS seen, then silent for FS_GCS_TIMEOUT.
        if int(m.param("FS_GCS_ENABLE")) == 0 or m.last_gcs_heartbeat is None or not m.armed:
            return
        if m.uptime_s() - m.last_gcs_heartbeat > m.param("FS_GCS_TIMEOUT") and not m.gcs_failsafe:
            m.gcs_failsafe = True
            m.statustext("GCS Failsafe", mav.MAV_SEVERITY_CRITICAL)
            if m.mode not in ("RTL", "LAND"):
                m.set_mode("RTL" if not m.on_ground() else "LAND", announce=False)

    def send_outputs(self, m):
        pwm = []
        for k in range(self.N_SERVOS):
            if k < 4:
                pwm.append(1500 if m.armed else 1000)
            else:
                pwm.append(int(m.servo_pwm[k]))
        m.send(m.tx.servo_output_raw_encode(m.time_usec() & 0xFFFFFFFF, 0, *pwm))


def _armed_on_ground_for(m) -> float:
    """Seconds (uptime) ``m`` has been armed on the ground without taking off; 0 if it is not."""
    if not m.armed or not m.on_ground() or m.armed_at_s is None:
        return 0.0
    return m.uptime_s() - m.armed_at_s


FLAVOURS: dict[str, Flavour] = {"px4": PX4(), "ardupilot": ArduPilot()}
