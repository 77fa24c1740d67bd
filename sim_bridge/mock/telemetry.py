"""The mock's telemetry streams: the messages it produces, how often, and on request.

Each stream has a producer (``_msg_*``, returning the encoded message, ``None`` when it
cannot be produced yet, e.g. no EKF origin, or ``True`` when it sent it itself). A new link
gets the flavour's unasked streams (``Flavour.unasked_intervals_s``);
``MAV_CMD_SET_MESSAGE_INTERVAL`` changes a stream (interval 0: back to
:data:`DEFAULT_INTERVALS_S`, -1: off) and ``MAV_CMD_REQUEST_MESSAGE`` sends one now.

:class:`TelemetryStreams` is a mixin of :class:`sim_bridge.mock.MockAutopilot`.
"""

from __future__ import annotations

import math
import os
from typing import Callable

import numpy as np

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import ardupilotmega as mav  # noqa: E402

from sim_bridge.mock.vehicle import LANDED_LANDING, LANDED_TAKEOFF  # noqa: E402
from sprayswarm import linkmodel  # noqa: E402

__all__ = ["TelemetryStreams", "DEFAULT_INTERVALS_S", "SENSORS"]

SENSORS = (
    mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mav.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mav.MAV_SYS_STATUS_SENSOR_GPS
    | mav.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mav.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mav.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mav.MAV_SYS_STATUS_AHRS
    | mav.MAV_SYS_STATUS_SENSOR_BATTERY
    | mav.MAV_SYS_STATUS_PREARM_CHECK
)

DEFAULT_INTERVALS_S = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "GPS_RAW_INT": 1.0,
    "GLOBAL_POSITION_INT": 0.1,
    "LOCAL_POSITION_NED": 0.1,
    "ATTITUDE": 0.1,
    "HOME_POSITION": 1.0,
    "GPS_GLOBAL_ORIGIN": 1.0,
    "BATTERY_STATUS": 1.0,
    "EXTENDED_SYS_STATE": 1.0,
    "SERVO_OUTPUT_RAW": 0.2,
    "ACTUATOR_OUTPUT_STATUS": 0.2,
    "VFR_HUD": 0.5,
}


LOCKSTEP_STREAMS_IDLE_S = 5.0
"""Active lockstep: with no step for this long (wall s), the streams go back to wall time alone."""


class TelemetryStreams:
    """Stream producers, their schedule and on-request sending (see module doc)."""

    def _producer_table(self) -> dict[str, Callable]:
        """Message name -> producer; only these can be streamed or requested."""
        return {
            "HEARTBEAT": self._msg_heartbeat,
            "SYS_STATUS": self._msg_sys_status,
            "GPS_RAW_INT": self._msg_gps_raw,
            "GLOBAL_POSITION_INT": self._msg_global_position,
            "LOCAL_POSITION_NED": self._msg_local_position,
            "ATTITUDE": self._msg_attitude,
            "HOME_POSITION": self._msg_home,
            "GPS_GLOBAL_ORIGIN": self._msg_origin,
            "BATTERY_STATUS": self._msg_battery,
            "EXTENDED_SYS_STATE": self._msg_ext_state,
            "AUTOPILOT_VERSION": self._msg_autopilot_version,
            "VFR_HUD": self._msg_vfr_hud,
            self.flavour.output_message: self._msg_outputs,
        }

    def _announce(self) -> None:
        health = self.faults.health_failure
        if health != self._health_announced:
            self._health_announced = health
            if health:  # named once, when it starts failing (PX4)
                self.statustext(health, mav.MAV_SEVERITY_CRITICAL)
        if "origin" not in self._stages_announced and self.flavour.origin_ready(self):
            self._stages_announced.add("origin")
            self._stage_text("origin")
            self._request("GPS_GLOBAL_ORIGIN")
            self._request("HOME_POSITION")
        if "position" not in self._stages_announced and self.flavour.position_ready(self):
            self._stages_announced.add("position")
            self._stage_text("position")

    def _stage_text(self, stage: str) -> None:
        text = self.flavour.stage_texts.get(stage)
        if text:
            self.statustext(text, mav.MAV_SEVERITY_INFO)

    def _telemetry(self, now: float) -> None:
        # In active lockstep the vehicle lives on mission time, and so do its streams: a stream
        # is due once its interval has passed in mission time as well as in wall time, whichever
        # is later. A swarm slower than real time (a 256-UAV tick takes seconds) would otherwise
        # get tens of reports a tick that no tick needs, each parsed by its agent. The heartbeat
        # stays on wall time (the link's health is wall time), and so does every stream once the
        # steps stop (the mission's end, the landing, a stalled ground station).
        mission = self.lockstep_active and now - self.last_step_wall_s < LOCKSTEP_STREAMS_IDLE_S
        mt = self.mission_t
        for name, interval in self._intervals.items():
            if interval is None or name not in self._producers:
                continue
            due = self._next_due.get(name, now)
            if now >= due:
                if mission and name != "HEARTBEAT":
                    m_due = self._next_due_mission.get(name, mt)
                    if mt < m_due - 1e-9:
                        continue
                    self._next_due_mission[name] = max(m_due + interval, mt - interval)
                self._next_due[name] = max(due + interval, now - interval)  # catch up without bursts
                try:
                    self._request(name)
                except Exception:  # noqa: BLE001 - one bad stream must not stop the others
                    self.counters["tick_error"] += 1
                    self._warn_once(f"stream:{name}", "mock %d: producing %s failed", self.vehicle_id, name)

    def _request(self, name: str) -> int:
        fn = self._producers.get(name)
        if fn is None:
            return mav.MAV_RESULT_UNSUPPORTED
        msg = fn()
        if msg is None:
            return mav.MAV_RESULT_FAILED
        if msg is not True:
            self.send(msg)
        return mav.MAV_RESULT_ACCEPTED

    def _msg_heartbeat(self):
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.role() == "guided":
            base |= mav.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        status = mav.MAV_STATE_ACTIVE if self.armed else mav.MAV_STATE_STANDBY
        if self.gcs_failsafe or self.faults.battery_low:
            status = mav.MAV_STATE_CRITICAL
        return self.tx.heartbeat_encode(
            self.flavour.mav_type, self.flavour.autopilot, base, self.flavour.custom_mode(self.mode), status
        )

    def _msg_sys_status(self):
        health = SENSORS
        if not self.flavour.fix_ready(self):
            health &= ~mav.MAV_SYS_STATUS_SENSOR_GPS
        if self.faults.arm_refusal or self.faults.health_failure or self.flavour.arm_refusal(self) is not None and not self.armed:
            health &= ~mav.MAV_SYS_STATUS_PREARM_CHECK
        pct = self._battery_pct()
        return self.tx.sys_status_encode(
            SENSORS, SENSORS, health, 200, int(self._battery_mv(pct)), 1000, int(pct), 0, 0, 0, 0, 0, 0
        )

    def _battery_pct(self) -> float:
        return min(self.battery_pct, 10.0) if self.faults.battery_low else self.battery_pct

    @staticmethod
    def _battery_mv(pct: float) -> float:
        return 1000.0 * (4 * 3.5 + 4 * 0.7 * pct / 100.0)  # 4S pack 14.0..16.8 V

    def _msg_battery(self):
        pct = self._battery_pct()
        mv = int(self._battery_mv(pct) / 4)
        cells = [mv] * 4 + [65535] * 6
        return self.tx.battery_status_encode(
            0, mav.MAV_BATTERY_FUNCTION_ALL, mav.MAV_BATTERY_TYPE_LIPO, 2500, cells, 1000, -1, -1, int(pct)
        )

    def _ned(self):
        n, e = linkmodel.encode_setpoint_local(self.geo, self.flavour.name, self.state.pos[0], self.origin_e7)
        vn, ve = linkmodel.encode_velocity(self.state.vel[0])
        return n, e, float(vn), float(ve)

    def _vz_down(self) -> float:
        if self.landed_state == LANDED_TAKEOFF:
            return -self.climb_rate_mps
        if self.landed_state == LANDED_LANDING:
            return self.climb_rate_mps
        return 0.0

    def _msg_local_position(self):
        if not self.flavour.position_ready(self):
            return None  # ArduCopter: silent until the EKF uses GPS (after its origin is set)
        n, e, vn, ve = self._ned()
        return self.tx.local_position_ned_encode(self.time_boot_ms(), n, e, -self.alt_m, vn, ve, self._vz_down())

    def _msg_global_position(self):
        if not self.flavour.fix_ready(self):
            # ArduCopter streams it from boot, all zeros until its first fix (SITL: lat, lon,
            # alt and relative_alt 0 for the first 10 s); a client must not take it for a place
            return self.tx.global_position_int_encode(self.time_boot_ms(), 0, 0, 0, 0, 0, 0, 0, 0)
        lat, lon, alt = self.geo.to_global_int(self.state.pos[0], self.alt_m)
        v = self.state.vel[0]
        hdg = int(math.degrees(math.atan2(v[0], v[1])) % 360 * 100) if v.any() else 65535
        return self.tx.global_position_int_encode(
            self.time_boot_ms(), lat, lon, alt, int(round((self.alt_m - self.faults.home_offset_m) * 1000)),
            int(round(v[1] * 100)), int(round(v[0] * 100)), int(round(self._vz_down() * 100)), hdg,
        )

    def _msg_gps_raw(self):
        ok = self.flavour.fix_ready(self)
        lat, lon, alt = self.geo.to_global_int(self.state.pos[0], self.alt_m)
        speed = int(round(float(np.hypot(*self.state.vel[0])) * 100))
        if not ok:
            return self.tx.gps_raw_int_encode(self.time_usec(), mav.GPS_FIX_TYPE_NO_FIX, 0, 0, 0, 65535, 65535, 0, 65535, 0)
        return self.tx.gps_raw_int_encode(self.time_usec(), mav.GPS_FIX_TYPE_3D_FIX, lat, lon, alt, 80, 120, speed, 65535, 12)

    def _msg_attitude(self):
        return self.tx.attitude_encode(self.time_boot_ms(), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    def _msg_home(self):
        if not self.flavour.origin_ready(self):
            return None
        off = self.faults.home_offset_m
        (lat, lon), alt = self.home_e7, self.geo.to_global_int(self.origin_xy, off)[2]
        x, y = self.home_ne
        return self.tx.home_position_encode(lat, lon, alt, x, y, -off, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, self.time_usec())

    def _msg_origin(self):
        if not self.flavour.origin_ready(self):
            return None
        if self.flavour.origin_on_change_only:
            return True  # PX4: sent when the origin changes, which it never does here
        (lat, lon), alt = self.origin_e7, self.geo.to_global_int(self.origin_xy, 0.0)[2]
        return self.tx.gps_global_origin_encode(lat, lon, alt, self.time_usec())

    def _msg_ext_state(self):
        return self.tx.extended_sys_state_encode(mav.MAV_VTOL_STATE_UNDEFINED, self.landed_state)

    def _msg_vfr_hud(self):
        speed = float(np.hypot(*self.state.vel[0]))
        return self.tx.vfr_hud_encode(speed, speed, 0, 50 if self.armed else 0, self.alt_m + self.geo.alt0_m, -self._vz_down())

    def _msg_outputs(self):
        self.flavour.send_outputs(self)
        return True

    def _msg_autopilot_version(self):
        uid = 0x5350_0000_0000 + self.sysid
        return self.tx.autopilot_version_encode(
            self.flavour.capabilities, self.flavour.flight_sw_version, 0, 0, 0,
            [0] * 8, [0] * 8, [0] * 8, 0x1209, 0x5740, uid,
        )
