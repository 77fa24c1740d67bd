"""What a mock autopilot does when its companion computer (the onboard agent) dies.

Three pieces, each hooked into :class:`sim_bridge.mock.MockAutopilot` with a line or two:

- :func:`mission_params`: the parameter set the mission relies on (README, *Flying real
  vehicles*), applied to every mock built from a mission on top of the autopilot's own
  defaults, so a mock fails safe the way the documented real vehicle does:

  - PX4: ``COM_OF_LOSS_T`` 1 s, then ``COM_OBL_RC_ACT`` 4 (Land). PX4's "Peripheral via
    Actuator Set" output keeps its last ``DO_SET_ACTUATOR`` value while armed (no timeout);
    it goes to its disarmed value (``PWM_MAIN_DISn``, pump off) only once the vehicle has
    landed and disarmed, so Land is the action that stops the pump soonest.
  - ArduPilot: ``FS_GCS_ENABLE`` 1 (RTL) after ``FS_GCS_TIMEOUT`` without the agent's
    heartbeats. A ``DO_SET_SERVO`` PWM on an output with no function holds through every
    failsafe and disarm, so the mission loads ``deploy/ardupilot/scripts/sprayswarm_pump_guard.lua``
    (``SCR_ENABLE`` 1, ``SPRY_ENABLE`` 1, ``SPRY_OUT`` = the pump's output, ``SPRY_OFF_PWM``):
    outside GUIDED, or disarmed, it puts the pump output at its off PWM. :func:`pump_script`
    models that script.

- :func:`on_tick`: the per-tick part (the pump script), after the flavour's own failsafes.

- Orphan stepping (lockstep only). A lockstep mock advances one step per setpoint stamped
  with its mission time, so a mock whose agent died would freeze, and with it the mission
  clock of every failsafe timer (``COM_OF_LOSS_T`` counts mission time in lockstep). The
  bridge, told by Zenoh liveliness that the agent is gone, calls :func:`orphan`; from then
  on :func:`catch_up` steps the mock on the ground station's clock (one ``period_s`` step
  per tick, with whatever target its failsafe mode holds) and publishes its truth, so the
  plume goes on with the lost vehicle's true position and spray and the run never waits for
  it. The first stamped setpoint from a restarted agent ends it (:func:`adopt`).
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

import os

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import ardupilotmega as mav  # noqa: E402

if TYPE_CHECKING:  # pragma: no cover
    from sim_bridge.mock import MockAutopilot

log = logging.getLogger(__name__)

__all__ = ["mission_params", "apply_params", "on_tick", "pump_script", "orphan", "adopt", "catch_up"]

PX4_OBL_LAND = 4
ARDUPILOT_FS_GCS_RTL = 1


def mission_params(flavour: str, spray_cfg, gcs_sysid: int = 255) -> dict[str, float]:
    """The documented companion-loss parameter set of ``flavour`` (see the module doc);
    ``gcs_sysid``: the agent's system id (the vehicle's ``agent_system_id``), ArduPilot's GCS."""
    if flavour == "px4":
        return {"COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": PX4_OBL_LAND}
    if flavour == "ardupilot":
        return {"FS_GCS_ENABLE": ARDUPILOT_FS_GCS_RTL, "FS_GCS_TIMEOUT": 5.0, "SYSID_MYGCS": int(gcs_sysid),
                "SCR_ENABLE": 1, "SPRY_ENABLE": 1, "SPRY_OUT": float(spray_cfg.servo_output),
                "SPRY_OFF_PWM": float(spray_cfg.pwm_min_us)}
    return {}


_EXTRA_TYPES = {"SCR_ENABLE": mav.MAV_PARAM_TYPE_INT8, "SPRY_ENABLE": mav.MAV_PARAM_TYPE_REAL32,
                "SPRY_OUT": mav.MAV_PARAM_TYPE_REAL32, "SPRY_OFF_PWM": mav.MAV_PARAM_TYPE_REAL32}
"""Parameters that exist on the real autopilot with scripting, absent from the mock's defaults."""


def apply_params(mock: "MockAutopilot", params: dict[str, float]) -> None:
    """Set ``params`` on ``mock`` (adding the scripting ones the flavour defaults lack).
    An unknown name is a clear ``ValueError`` naming it."""
    for name, value in params.items():
        if name not in mock._params:
            if name not in _EXTRA_TYPES:
                raise ValueError(f"autopilot_params: the {mock.flavour.name} mock has no parameter {name!r}")
            mock._params[name] = [float(value), _EXTRA_TYPES[name]]
        else:
            mock._params[name][0] = float(value)


def pump_script(mock: "MockAutopilot") -> None:
    """ArduPilot with the pump guard script: outside GUIDED or disarmed, the pump output
    (``SPRY_OUT``) goes to ``SPRY_OFF_PWM``. PX4 has no scripting: nothing here."""
    if mock.flavour.name != "ardupilot" or int(mock.param("SCR_ENABLE", 0)) != 1 \
            or int(mock.param("SPRY_ENABLE", 0)) != 1:
        return
    out = int(mock.param("SPRY_OUT", 0))
    if not 1 <= out <= len(mock.servo_pwm):
        return
    if mock.armed and mock.mode == mock.flavour.roles["guided"]:
        return
    off = int(mock.param("SPRY_OFF_PWM", 1000))
    if mock.servo_pwm[out - 1] != off:
        mock.servo_pwm[out - 1] = off
        mock.counters["pump_script_off"] += 1
        log.info("mock %d: pump script: %s%s, pump output %d off", mock.vehicle_id, mock.mode,
                 "" if mock.armed else " (disarmed)", out)


def on_tick(mock: "MockAutopilot") -> None:
    """The companion-loss behaviour of one wall-clock tick (after the flavour's failsafes)."""
    pump_script(mock)


def orphan(mock: "MockAutopilot", swarm_tick: int | None, *, after_end: bool = False) -> None:
    """The agent of ``mock`` is gone: in lockstep, step on the ground station's clock from now
    on, first catching up to ``swarm_tick`` (the last tick the ground station sensed). Its log
    line says what that means: a warning mid-mission (lockstep: it steps on the clock; real
    time: its own failsafes fly it), one informational line once the mission has ended, when
    every agent lands its vehicle and leaves."""
    with mock._lock:
        if mock.orphaned:
            return
        mock.orphaned = True
        if after_end:
            log.info("mock %d: its agent left after the mission's end", mock.vehicle_id)
        elif mock.clock == "lockstep":
            log.warning("mock %d: its agent is gone; stepping on the ground-station clock", mock.vehicle_id)
        else:
            log.warning("mock %d: its agent is gone; its failsafes fly it", mock.vehicle_id)
    if swarm_tick is not None:
        catch_up(mock, swarm_tick)


def adopt(mock: "MockAutopilot") -> None:
    """A stamped setpoint arrived: an agent drives the mock again (called under its lock)."""
    if mock.orphaned:
        mock.orphaned = False
        log.warning("mock %d: an agent drives it again (stamped setpoints)", mock.vehicle_id)


def catch_up(mock: "MockAutopilot", swarm_tick: int) -> int:
    """Lockstep, orphaned: step ``mock`` until it has taken the step of ``swarm_tick`` (the
    ground station then has every truth it waits for). Returns the number of steps taken."""
    n = 0
    with mock._lock:
        while mock.orphaned and mock.lockstep_active and mock.tick <= swarm_tick:
            pump_script(mock)
            mock._lockstep_step()
            n += 1
    return n
