"""The mock's vehicle state and physics: clocks (wall uptime, lockstep mission time),
parameters, flight-mode roles, takeoff/landing, and one physics step.

Horizontal dynamics, pump and tank are :func:`sprayswarm.vehicle.step` (the same function
as the in-process ``sim``); the vertical axis climbs and descends at ``climb_rate_mps``. In
lockstep the horizontal state advances only by :meth:`VehicleSim._lockstep_step`, once per
setpoint stamped with the mission time (see :mod:`sim_bridge.mock`).

:class:`VehicleSim` is a mixin of :class:`sim_bridge.mock.MockAutopilot`; the state it
owns (``state``, ``alt_m``, ``target_xy``/``target_alt``, ``armed``, ``mode``,
``landed_state``, ``tick``...) is set up by ``MockAutopilot.__init__``. Flavours read and
change it through these methods.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass

import numpy as np

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import ardupilotmega as mav  # noqa: E402

from sprayswarm import vehicle as vmodel  # noqa: E402

log = logging.getLogger("sim_bridge.mock")  # one logger for the whole mock, as before the split

__all__ = ["VehicleSim", "Truth", "LANDED_ON_GROUND", "LANDED_IN_AIR", "LANDED_TAKEOFF", "LANDED_LANDING"]

LANDED_ON_GROUND = mav.MAV_LANDED_STATE_ON_GROUND
LANDED_IN_AIR = mav.MAV_LANDED_STATE_IN_AIR
LANDED_TAKEOFF = mav.MAV_LANDED_STATE_TAKEOFF
LANDED_LANDING = mav.MAV_LANDED_STATE_LANDING


@dataclass(frozen=True)
class Truth:
    """Ground truth of one vehicle after one lockstep tick (fields of ``wire.VehicleTruth``)."""

    vehicle_id: int
    tick: int
    t_s: float
    east_m: float
    north_m: float
    alt_m: float
    vel_e: float
    vel_n: float
    spray_rate: float
    tank_left: float
    sprayed_total: float


class VehicleSim:
    """Clocks, parameters, modes and physics of the simulated vehicle (see module doc)."""

    def uptime_s(self) -> float:
        return self._now() - self._t0

    @property
    def mission_t(self) -> float:
        return self.tick * self.period_s

    def clock_s(self) -> float:
        """Mission time in active lockstep, wall uptime otherwise."""
        return self.mission_t if self.lockstep_active else self.uptime_s()

    def time_boot_ms(self) -> int:
        if self.lockstep_active:
            return int(round(self.mission_t * 1000.0))
        return int(self.uptime_s() * 1000.0) & 0xFFFFFFFF

    def time_usec(self) -> int:
        return int(self.time_boot_ms() * 1000)

    def begin_lockstep(self, period_s: float) -> None:
        """Switch to mission time t=0 with control period ``period_s`` (see module doc)."""
        if not period_s > 0:
            raise ValueError(f"period_s: expected > 0, got {period_s}")
        with self._lock:
            self.period_s = float(period_s)
            self.tick = 0
            self.lockstep_active = True
            if self.last_setpoint_t is not None:
                self.last_setpoint_t = 0.0
            log.info("mock %d: lockstep begins, period %.3f s", self.vehicle_id, period_s)
        # the position on mission time at once: the agent's first tick waits for a stamp of
        # this clock, and the periodic stream may be as slow as 2 Hz by now
        for name in ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"):
            self._request(name)

    def param(self, name: str, default: float | None = None) -> float:
        p = self._params.get(name)
        if p is None:
            if default is None:
                raise KeyError(f"no parameter {name!r} on the {self.flavour.name} mock")
            return default
        return p[0]

    def set_param(self, name: str, value: float) -> None:
        with self._lock:
            self._params[name][0] = float(value)

    def on_ground(self) -> bool:
        return self.landed_state == LANDED_ON_GROUND

    def airborne(self) -> bool:
        return self.landed_state == LANDED_IN_AIR

    def offboard_signal_ok(self) -> bool:
        """PX4 proof of life: a setpoint within the last COM_OF_LOSS_T seconds."""
        if self.last_setpoint_t is None:
            return False
        return self.clock_s() - self.last_setpoint_t <= self.param("COM_OF_LOSS_T", 1.0)

    def role(self) -> str | None:
        for r, m in self.flavour.roles.items():
            if m == self.mode and r not in ("initial", "takeoff"):
                return r
        return None

    def begin_takeoff(self, alt_rel_m: float) -> None:
        self.target_alt = float(alt_rel_m)
        self.target_xy = self.state.pos[0].copy()
        self.landed_state = LANDED_TAKEOFF

    def set_mode(self, mode: str, announce: bool = True) -> None:
        if mode == self.mode:
            return
        log.info("mock %d: mode %s -> %s", self.vehicle_id, self.mode, mode)
        self.mode = mode
        self.rtl_landing = False
        role = self.role()
        pos = self.state.pos[0].copy()
        if role == "guided":
            if self.flavour.needs_offboard_stream and self.last_setpoint is not None and self.airborne():
                xy, alt = self.last_setpoint
                self.target_xy = xy.copy()
                if alt is not None:
                    self.target_alt = alt
            else:
                self.target_xy, self.target_alt = pos, self.alt_m
        elif role == "hold":
            self.target_xy, self.target_alt = pos, self.alt_m
        elif role == "land":
            self.target_xy = pos
            if not self.on_ground():
                self.landed_state = LANDED_LANDING
        elif role == "rtl":
            self.target_alt = max(self.alt_m, 0.0)
        if announce:
            self.statustext(f"Mode {mode}", mav.MAV_SEVERITY_INFO)

    def _spray_cmd(self) -> float:
        rate = self.flavour.spray_command(self, self.clock_s())
        return rate if self.armed else 0.0

    def _physics(self, dt: float) -> None:
        self.battery_pct = max(0.0, self.battery_pct - (self.battery_drain * dt if self.armed else 0.0))
        climb = self.climb_rate_mps * dt
        role = self.role()
        ceiling = self.faults.ceiling_m
        if self.landed_state == LANDED_TAKEOFF:
            self.alt_m = min(self.alt_m + climb, self.target_alt, ceiling)
            if self.alt_m >= self.target_alt - 1e-9:
                self.landed_state = LANDED_IN_AIR
                self.set_mode(self.flavour.after_takeoff_mode(self), announce=False)
        elif self.landed_state == LANDED_LANDING:
            self.alt_m = max(self.alt_m - climb, 0.0)
            if self.alt_m <= 0.0:
                self._touchdown()
        elif self.landed_state == LANDED_IN_AIR:
            d = min(self.target_alt, ceiling) - self.alt_m
            self.alt_m += max(-climb, min(climb, d))
        if self.on_ground():
            self.spray_rate_actual = 0.0
            if self.state.vel.any():
                self.state = vmodel.VehicleState(self.state.pos, np.zeros((1, 2)), self.state.tank, self.state.sprayed)
            return
        if role == "rtl":
            self.target_xy = self.origin_xy.copy()
            dist = float(np.hypot(*(self.state.pos[0] - self.origin_xy)))
            if dist < 0.05 and not self.rtl_landing and self.landed_state == LANDED_IN_AIR:
                self.rtl_landing = True
                self.landed_state = LANDED_LANDING
        frozen = self.clock == "lockstep" and (role != "rtl" or self.orphaned)  # orphan: on the GS clock
        if frozen:
            return
        self.state, rate = vmodel.step(self.state, self.target_xy, np.array([self._spray_cmd()]), dt, self.params_vehicle)
        self.spray_rate_actual = float(rate[0])

    def _touchdown(self) -> None:
        self.alt_m = 0.0
        self.landed_state = LANDED_ON_GROUND
        self.rtl_landing = False
        if self.armed:
            self.armed = False
            self.statustext("Landing detected, disarmed", mav.MAV_SEVERITY_INFO)

    def _publish_truth(self) -> None:
        if self.truth_callback is not None:
            p, v = self.state.pos[0], self.state.vel[0]
            truth = Truth(
                vehicle_id=self.vehicle_id, tick=self.tick, t_s=self.clock_s(),
                east_m=float(p[0]), north_m=float(p[1]), alt_m=float(self.alt_m),
                vel_e=float(v[0]), vel_n=float(v[1]), spray_rate=self.spray_rate_actual,
                tank_left=float(self.state.tank[0]), sprayed_total=float(self.state.sprayed[0]),
            )
            try:
                self.truth_callback(truth)
            except Exception:  # noqa: BLE001
                self.counters["truth_callback_error"] += 1
                log.exception("mock %d: truth callback failed", self.vehicle_id)

    def _lockstep_step(self) -> None:
        cmd = self._spray_cmd()
        self.state, rate = vmodel.step(self.state, self.target_xy, np.array([cmd]), self.period_s, self.params_vehicle)
        self.spray_rate_actual = float(rate[0])
        self.tick += 1
        self.last_step_wall_s = self._now()
        self._publish_truth()
        for name in ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"):
            self._request(name)
