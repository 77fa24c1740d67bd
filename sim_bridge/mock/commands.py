"""The mock's command handlers: what it does with each inbound MAVLink message.

HEARTBEAT (the GCS link), COMMAND_LONG/COMMAND_INT (the ``MAV_CMD_*`` table: mode, arming,
takeoff, land, RTL, message intervals and requests, the spray commands), SET_MODE, the
parameter protocol, MISSION_REQUEST_LIST (an empty mission), TIMESYNC/PING and the position
setpoints (which step the vehicle in lockstep). What differs between PX4 and ArduPilot is
asked of the flavour (:mod:`sim_bridge.flavours`).

:class:`CommandHandlers` is a mixin of :class:`sim_bridge.mock.MockAutopilot`; handlers run
under the mock's lock (see :mod:`sim_bridge.mock.endpoint`).
"""

from __future__ import annotations

import logging
import math
import os
from typing import Callable

import numpy as np

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import ardupilotmega as mav  # noqa: E402

from sim_bridge import failsafe  # noqa: E402
from sim_bridge.flavours import Z_MASK  # noqa: E402
from sim_bridge.mock.telemetry import DEFAULT_INTERVALS_S  # noqa: E402
from sprayswarm import linkmodel  # noqa: E402

log = logging.getLogger("sim_bridge.mock")  # one logger for the whole mock, as before the split

__all__ = ["CommandHandlers", "FORCE_DISARM_MAGIC", "OFFBOARD_TAKEOFF_MIN_M", "GLOBAL_FRAMES_AMSL", "GLOBAL_FRAMES_REL"]

OFFBOARD_TAKEOFF_MIN_M = 0.3
"""PX4 takes off in OFFBOARD when the setpoint is this much above the vehicle (m)."""
FORCE_DISARM_MAGIC = 21196

GLOBAL_FRAMES_AMSL = {mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT}
GLOBAL_FRAMES_REL = {
    mav.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    mav.MAV_FRAME_GLOBAL_TERRAIN_ALT,
    mav.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
}


class CommandHandlers:
    """Inbound message handlers and the ``MAV_CMD_*`` table (see module doc)."""

    def _handler_table(self) -> dict[str, Callable]:
        """Message type -> handler; a type not here is counted and warned about once."""
        return {
            "HEARTBEAT": self._on_heartbeat,
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_sp_local,
            "SET_POSITION_TARGET_GLOBAL_INT": self._on_sp_global,
            "SET_MODE": self._on_set_mode,
            "SYSTEM_TIME": self._ignore,
            "TIMESYNC": self._on_timesync,
            "PING": self._on_ping,
            "MISSION_REQUEST_LIST": self._on_mission_request_list,
        }

    def _command_table(self) -> dict[int, Callable]:
        """``MAV_CMD_*`` -> handler(params, msg) returning a ``MAV_RESULT`` (or ``(result,
        after)``: ``after()`` runs once the ACK is sent); a command not here is UNSUPPORTED."""
        return {
            mav.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            mav.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm,
            mav.MAV_CMD_NAV_TAKEOFF: lambda p, msg: self.flavour.takeoff(self, list(p)),
            mav.MAV_CMD_NAV_LAND: self._cmd_land,
            mav.MAV_CMD_NAV_RETURN_TO_LAUNCH: self._cmd_rtl,
            mav.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_interval,
            mav.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: lambda p, msg: self._request("AUTOPILOT_VERSION"),
            mav.MAV_CMD_GET_HOME_POSITION: lambda p, msg: self._request("HOME_POSITION"),
            mav.MAV_CMD_DO_SET_SERVO: self._refusable_spray(lambda p: self.flavour.set_servo(self, p[0], p[1])),
            mav.MAV_CMD_DO_SET_ACTUATOR: self._refusable_spray(lambda p: self.flavour.set_actuator(self, list(p[:6]))),
            mav.MAV_CMD_DO_SPRAYER: self._refusable_spray(lambda p: self.flavour.sprayer(self, p[0])),
        }

    def _for_me(self, msg) -> bool:
        return getattr(msg, "target_system", 0) in (0, self.sysid)

    def _ignore(self, msg) -> None:
        pass

    def _on_heartbeat(self, msg) -> None:
        if msg.type == mav.MAV_TYPE_GCS:
            self.gcs_heard = True
        # ArduPilot's FS_GCS counts any heartbeat of SYSID_MYGCS, whatever its type
        if msg.get_srcSystem() == int(self.param("SYSID_MYGCS", 255)):
            self.last_gcs_heartbeat = self.uptime_s()
            if self.gcs_failsafe:
                self.gcs_failsafe = False
                self.statustext("GCS Failsafe Cleared", mav.MAV_SEVERITY_INFO)

    def _on_timesync(self, msg) -> None:
        if msg.tc1 == 0:
            self.send(self.tx.timesync_encode(int(self.uptime_s() * 1e9), msg.ts1))

    def _on_ping(self, msg) -> None:
        if msg.target_system == 0:
            self.send(self.tx.ping_encode(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()))

    def _on_mission_request_list(self, msg) -> None:
        if self._for_me(msg):
            self.send(self.tx.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(), 0, getattr(msg, "mission_type", 0)))

    def _ack(self, msg, command: int, result: int) -> None:
        self.send(self.tx.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))

    def _run_command(self, msg, command: int, p: list[float]) -> None:
        if not self._for_me(msg) or getattr(msg, "target_component", 0) not in (0, self.compid):
            return
        handler = self._commands.get(command)
        if handler is None:
            result = mav.MAV_RESULT_UNSUPPORTED
        else:
            try:
                result = handler(p, msg)
            except Exception:  # noqa: BLE001
                log.exception("mock %d: command %d failed", self.vehicle_id, command)
                self.counters["handler_error"] += 1
                result = mav.MAV_RESULT_FAILED
        self.counters[f"cmd_{command}"] += 1
        if result is None:  # a handler that does not answer (faults.spray_unanswered)
            return
        after = None
        if isinstance(result, tuple):
            result, after = result
        self._ack(msg, command, result)
        if after is not None:
            after()

    def _on_command_long(self, msg) -> None:
        p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        self._run_command(msg, msg.command, p)

    def _on_command_int(self, msg) -> None:
        p = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z]
        self._run_command(msg, msg.command, p)

    def _enter_mode(self, mode: str | None) -> int:
        if mode is None:
            return mav.MAV_RESULT_DENIED
        if mode in self.faults.refused_modes:
            self.statustext("Flight mode change failed", mav.MAV_SEVERITY_WARNING)
            return self.flavour.refusal_result
        refusal = self.flavour.mode_refusal(self, mode)
        if refusal is not None:
            result, text = refusal
            self.statustext(text, mav.MAV_SEVERITY_CRITICAL)
            return result
        self.set_mode(mode, announce=False)
        return mav.MAV_RESULT_ACCEPTED

    def _refusable_spray(self, apply: Callable[[list[float]], int]) -> Callable[[list[float], object], int]:
        """A spray command handler that honours ``faults.spray_refusal``: refused (DENIED, the
        reason as a STATUSTEXT) and the pump left as it was; and ``faults.spray_unanswered``:
        no ACK at all, and the pump left as it was."""
        def handler(p, msg) -> int | None:
            if self.faults.spray_unanswered:
                return None
            reason = self.faults.spray_refusal
            if reason is not None:
                self.statustext(reason, mav.MAV_SEVERITY_CRITICAL)
                return mav.MAV_RESULT_DENIED
            return apply(p)
        return handler

    def _cmd_set_mode(self, p, msg) -> int:
        if not int(p[0]) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mav.MAV_RESULT_DENIED
        return self._enter_mode(self.flavour.decode_mode(p[1], p[2]))

    def _on_set_mode(self, msg) -> None:
        if msg.target_system in (0, self.sysid) and msg.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self._enter_mode(self.flavour.mode_name(msg.custom_mode))

    def _cmd_arm(self, p, msg) -> int:
        if p[0] == 1.0:
            if self.armed:
                return mav.MAV_RESULT_ACCEPTED
            health = self.faults.health_failure
            reason = (self.faults.arm_refusal or (self.flavour.health_refusal(health) if health else None)
                      or self.flavour.arm_refusal(self))
            if reason is not None:
                self.statustext(reason, mav.MAV_SEVERITY_CRITICAL)
                return self.flavour.refusal_result
            self.armed = True
            self.armed_at_s = self.uptime_s()  # (the auto-disarm of a vehicle that does not take off)
            self.gcs_failsafe = False
            self.statustext("Arming motors", mav.MAV_SEVERITY_INFO)
            return mav.MAV_RESULT_ACCEPTED
        if p[0] == 0.0:
            if not self.on_ground() and int(p[1]) != FORCE_DISARM_MAGIC:
                self.statustext("Disarming denied: not landed", mav.MAV_SEVERITY_CRITICAL)
                return mav.MAV_RESULT_FAILED
            self.armed = False
            if not self.on_ground():  # forced disarm in the air: it falls
                self._touchdown()
            return mav.MAV_RESULT_ACCEPTED
        return mav.MAV_RESULT_DENIED

    def _cmd_land(self, p, msg) -> int:
        if self.on_ground():
            return mav.MAV_RESULT_DENIED
        self.set_mode(self.flavour.roles["land"], announce=False)
        return mav.MAV_RESULT_ACCEPTED

    def _cmd_rtl(self, p, msg) -> int:
        if self.on_ground():
            return mav.MAV_RESULT_DENIED
        self.set_mode(self.flavour.roles["rtl"], announce=False)
        return mav.MAV_RESULT_ACCEPTED

    def _cmd_set_interval(self, p, msg) -> int:
        msg_id = int(p[0])
        cls = mav.mavlink_map.get(msg_id)
        name = cls.msgname if cls is not None else None
        if name not in self._producers:
            return mav.MAV_RESULT_UNSUPPORTED
        us = p[1]
        if us == -1:
            self._intervals[name] = None
        elif us == 0:
            self._intervals[name] = DEFAULT_INTERVALS_S.get(name)
        elif us > 0:
            self._intervals[name] = max(us / 1e6, 1.0 / self.physics_rate_hz)
        else:
            return mav.MAV_RESULT_DENIED
        self._next_due.pop(name, None)
        self._next_due_mission.pop(name, None)
        return mav.MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, p, msg):
        cls = mav.mavlink_map.get(int(p[0]))
        name = cls.msgname if cls is not None else None
        if name not in self._producers:
            return mav.MAV_RESULT_UNSUPPORTED
        ready = self.flavour.position_ready if name == "LOCAL_POSITION_NED" else self.flavour.origin_ready
        if name in ("LOCAL_POSITION_NED", "HOME_POSITION", "GPS_GLOBAL_ORIGIN") and not ready(self):
            return mav.MAV_RESULT_FAILED
        return mav.MAV_RESULT_ACCEPTED, (lambda: self._request(name))

    def _send_param(self, name: str, index: int) -> None:
        value, ptype = self._params[name]
        self.send(
            self.tx.param_value_encode(name.encode(), self.flavour.encode_param(value, ptype), ptype, len(self._params), index)
        )

    def _on_param_request_list(self, msg) -> None:
        if not self._for_me(msg):
            return
        for i, name in enumerate(self._params):
            self._send_param(name, i)

    def _on_param_request_read(self, msg) -> None:
        if not self._for_me(msg):
            return
        names = list(self._params)
        if msg.param_index >= 0:
            if msg.param_index < len(names):
                self._send_param(names[msg.param_index], msg.param_index)
            return
        name = msg.param_id
        if name in self._params:
            self._send_param(name, names.index(name))

    def _on_param_set(self, msg) -> None:
        if not self._for_me(msg):
            return
        name = msg.param_id
        if name not in self._params:
            self._warn_once(f"param:{name}", "mock %d: PARAM_SET of unknown %s ignored", self.vehicle_id, name)
            return
        ptype = self._params[name][1]
        value = self.flavour.decode_param(msg.param_value, ptype)
        if not math.isfinite(value):
            return
        self._params[name][0] = value
        self._send_param(name, list(self._params).index(name))

    def _on_sp_local(self, msg) -> None:
        if not self._for_me(msg):
            return
        self._note_setpoint()
        if msg.coordinate_frame != mav.MAV_FRAME_LOCAL_NED:
            self.counters["setpoint_bad_frame"] += 1
            self._warn_once("frame_local", "mock %d: SET_POSITION_TARGET_LOCAL_NED frame %d ignored", self.vehicle_id, msg.coordinate_frame)
            return
        if not self.flavour.accepts_target(msg.type_mask):
            self.counters["setpoint_ignored"] += 1
            return
        try:
            xy = linkmodel.decode_setpoint_local(self.geo, self.flavour.name, msg.x, msg.y, self.origin_e7)
        except ValueError:  # NaN, infinite, or off the flavour's map: no place
            self.counters["setpoint_bad_value"] += 1
            return
        alt = None if msg.type_mask & Z_MASK else -float(np.float32(msg.z))
        self._apply_setpoint(xy, alt, msg.time_boot_ms)

    def _on_sp_global(self, msg) -> None:
        if not self._for_me(msg):
            return
        self._note_setpoint()
        frame = msg.coordinate_frame
        if frame not in GLOBAL_FRAMES_AMSL | GLOBAL_FRAMES_REL:
            self.counters["setpoint_bad_frame"] += 1
            return
        if not self.flavour.accepts_global_target(msg.type_mask):
            self.counters["setpoint_ignored"] += 1
            return
        xy = linkmodel.decode_setpoint_global(self.geo, msg.lat_int, msg.lon_int)
        alt = None
        if not msg.type_mask & Z_MASK:
            alt = float(np.float32(msg.alt))
            alt = alt - self.geo.alt0_m if frame in GLOBAL_FRAMES_AMSL else self.flavour.relative_target_alt(self, alt)
        self._apply_setpoint(xy, alt, msg.time_boot_ms)

    def _note_setpoint(self) -> None:
        self.last_setpoint_t = self.clock_s()
        self.setpoints_received += 1

    def _apply_setpoint(self, xy: np.ndarray, alt: float | None, stamp_ms: int) -> None:
        self.last_setpoint = (np.asarray(xy, dtype=float), alt)
        if self.role() == "guided" and self.armed and self.airborne():
            self.target_xy = np.asarray(xy, dtype=float).copy()
            if alt is not None:
                self.target_alt = alt
        elif (self.flavour.offboard_takeoff and self.role() == "guided" and self.armed and self.on_ground()
              and alt is not None and alt > self.alt_m + OFFBOARD_TAKEOFF_MIN_M):
            self.begin_takeoff(alt)  # PX4: armed in OFFBOARD, a setpoint above: it takes off, stays OFFBOARD
        if self.lockstep_active:
            if stamp_ms == int(round(self.mission_t * 1000.0)):
                failsafe.adopt(self)
                self._lockstep_step()
            elif self.tick > 0 and stamp_ms == int(round((self.tick - 1) * self.period_s * 1000.0)):
                # the stamp of the step just taken, again: its telemetry was lost on the way
                # to the agent (UDP). Send the position again; never step twice on one stamp
                self.counters["lockstep_repeat"] += 1
                failsafe.adopt(self)  # an orphan stepped on the clock first: the agent is back
                for name in ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"):
                    self._request(name)
