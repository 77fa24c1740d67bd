"""Pre-flight checks and in-flight failsafe decisions (pure functions, no I/O).

The agent runs :func:`preflight_checks` before it arms and prints the result as a
checklist; any failed item stops the launch. :func:`failsafe` is evaluated every
tick; whatever it returns, the agent stops spraying first (ArduPilot's sprayer is
known to keep spraying through a failsafe RTL).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = ["Check", "preflight_checks", "param_checks", "safety_params", "params_enough", "settled_checks", "format_checklist", "Failsafe", "failsafe", "fence",
           "rejoin_decision"]


@dataclass(frozen=True)
class Check:
    name: str
    ok: bool
    detail: str
    can_wait: bool = False
    """Failed, it may pass by waiting a little: a heartbeat that came late (a starved link or
    companion), a GPS fix, home, a battery report or a position still to come. A battery below
    the minimum, or a fence or vehicle outside the domain, may not."""


GCS_ID_PARAMS = ("SYSID_MYGCS", "MAV_GCS_SYSID")
"""ArduPilot's GCS system id, whose heartbeats its GCS failsafe counts (renamed in 4.7)."""


def safety_params(flavour: str, spray) -> tuple[str, ...]:
    """The autopilot parameters :func:`param_checks` reads for ``flavour``."""
    if flavour == "px4":
        return (f"PWM_MAIN_FUNC{int(spray.px4_pump_output)}",)
    if flavour != "ardupilot":
        return ()
    return ("FS_GCS_ENABLE", *GCS_ID_PARAMS, f"SERVO{int(spray.servo_output)}_FUNCTION")


def params_enough(flavour: str, spray) -> Callable[[dict], bool]:
    """Whether the parameters read so far settle every :func:`param_checks` item (one of the
    two names of the GCS id is enough: the other does not exist on that firmware)."""
    want = [n for n in safety_params(flavour, spray) if n not in GCS_ID_PARAMS]
    if flavour != "ardupilot":
        return lambda got: all(n in got for n in want)
    return lambda got: all(n in got for n in want) and any(n in got for n in GCS_ID_PARAMS)


def param_checks(flavour: str, params: dict, spray, gcs_sysid: int) -> list[Check]:
    """The autopilot's own safety parameters, as read from it (``params``), for ``flavour``.

    ArduPilot holds its last GUIDED target for ever once the agent is gone: only its GCS
    failsafe (``FS_GCS_ENABLE`` not 0), counting the agent's heartbeats (``SYSID_MYGCS`` /
    ``MAV_GCS_SYSID`` = the agent's system id), brings it home; and ``DO_SET_SERVO`` on the pump
    output is refused unless ``SERVOn_FUNCTION`` is 0, which found in the air is a failsafe at
    the first spray instead of a clear refusal on the ground.

    PX4 takes ``DO_SET_ACTUATOR`` whether or not an output carries the actuator set: the pump
    output ``spray.px4_pump_output`` must have ``PWM_MAIN_FUNCn`` = 300 + ``actuator_index``. A
    board whose outputs are named otherwise (no ``PWM_MAIN_FUNCn`` reported) is not refused:
    the pump readback watches it in flight (``pump_fault``)."""
    if flavour == "px4":
        name, want = f"PWM_MAIN_FUNC{int(spray.px4_pump_output)}", 300 + int(spray.actuator_index)
        fn = params.get(name)
        return [Check("pump output mapped", fn is None or int(fn) == want,
                      f"{name} not on this board: not checked (the readback watches the pump)" if fn is None else
                      f"{name} {int(fn)}" + ("" if int(fn) == want else
                                             f": not Peripheral via Actuator Set {int(spray.actuator_index)} ({want}); "
                                             "DO_SET_ACTUATOR would be accepted and move no pump"))]
    if flavour != "ardupilot":
        return []
    out = []
    fs = params.get("FS_GCS_ENABLE")
    out.append(Check("GCS failsafe", fs is not None and int(fs) != 0,
                     "FS_GCS_ENABLE not reported" if fs is None else
                     f"FS_GCS_ENABLE {int(fs)}" + ("" if int(fs) else ": a lost agent would leave the vehicle holding its "
                                                   "last target for ever (set 1, RTL)")))
    gcs = next((params[n] for n in GCS_ID_PARAMS if n in params), None)
    out.append(Check("GCS id", gcs is not None and int(gcs) == gcs_sysid,
                     "SYSID_MYGCS / MAV_GCS_SYSID not reported" if gcs is None else
                     f"{next(n for n in GCS_ID_PARAMS if n in params)} {int(gcs)}"
                     + ("" if int(gcs) == gcs_sysid else f": the failsafe would count another's heartbeats, "
                        f"not the agent's (system {gcs_sysid})")))
    name = f"SERVO{int(spray.servo_output)}_FUNCTION"
    fn = params.get(name)
    out.append(Check("pump output free", fn is not None and int(fn) == 0,
                     f"{name} not reported" if fn is None else
                     f"{name} {int(fn)}" + ("" if int(fn) == 0 else ": DO_SET_SERVO on it would be refused "
                                            "(set 0: a plain output)")))
    return out


def preflight_checks(tel, mission, vehicle, start_xy: np.ndarray) -> list[Check]:
    """Heartbeat, GPS fix or EKF origin, home position, battery, geofence inside the domain."""
    w, h = mission.domain.width_m, mission.domain.height_m
    margin = mission.control.geofence_margin_m
    checks = [
        Check("heartbeat", tel.heartbeat_age_s < 3.0,
              f"last heartbeat {tel.heartbeat_age_s:.1f} s ago" if math.isfinite(tel.heartbeat_age_s)
              else "no heartbeat", can_wait=True),
        Check("gps fix / EKF origin", tel.gps_fix >= 3 or tel.origin_set,
              f"fix type {tel.gps_fix}, EKF origin {'set' if tel.origin_set else 'not set'}", can_wait=True),
        _home_check(tel, mission.geo),
    ]
    pct = tel.battery_pct
    need = mission.run.battery_min_arm_pct
    checks.append(Check("battery", pct is not None and pct >= need,
                        f"{pct:.0f} % (need {need:.0f} %)" if pct is not None else "no battery report",
                        can_wait=pct is None))
    fence_ok = margin <= w - margin and margin <= h - margin
    checks.append(Check("geofence inside domain", fence_ok,
                        f"fence [{margin}, {w - margin}]×[{margin}, {h - margin}] m in domain {w}×{h} m"))
    pos = tel.position_xy_m
    if pos is None:
        checks.append(Check("vehicle inside geofence", False, "no position yet", can_wait=True))
    else:
        x, y = pos
        inside = margin - 1e-6 <= x <= w - margin + 1e-6 and margin - 1e-6 <= y <= h - margin + 1e-6
        checks.append(Check("vehicle inside geofence", inside, f"at ({x:.2f}, {y:.2f}) m"))
    return checks


MIN_HEIGHT_ABOVE_HOME_M = 1.0
"""The flight altitude must put the vehicle at least this high above its own home."""


def _home_check(tel, geo) -> Check:
    """Home is set; with ``geo.alt_reference = "origin"``, also at the mission origin's altitude
    within ``geo.home_alt_tolerance_m``: every altitude the agent sends or reads is then above
    ``geo.origin_alt_m`` (AMSL), so an origin altitude that is wrong for the site would fly the
    vehicle that far too high, or into the ground. A home that is missing may still come; one at
    the wrong altitude will not. (With ``"takeoff"`` the vehicle's own altitude on the ground is
    the reference, and the origin's altitude does not enter the flight.)"""
    if not tel.home_set:
        return Check("home position", False, "no HOME_POSITION", can_wait=True)
    home = tel.home_alt_amsl_m
    if home is None or not math.isfinite(home):
        return Check("home position", False, "HOME_POSITION without an altitude", can_wait=True)
    if geo.alt_reference != "origin":
        return Check("home position", True, f"set, {home:.2f} m AMSL")
    off = home - geo.origin_alt_m
    above = geo.origin_alt_m + geo.flight_alt_m - home
    ok = abs(off) <= geo.home_alt_tolerance_m and above >= MIN_HEIGHT_ABOVE_HOME_M
    detail = (f"set, {home:.2f} m AMSL: {off:+.2f} m from geo.origin_alt_m {geo.origin_alt_m:g} m "
              f"(tolerance {geo.home_alt_tolerance_m:g} m), flight altitude {above:.2f} m above home")
    if not ok:
        detail += (" (is geo.origin_alt_m the site's AMSL altitude?)" if abs(off) > geo.home_alt_tolerance_m else
                   f" (need at least {MIN_HEIGHT_ABOVE_HOME_M:g} m)")
    return Check("home position", ok, detail)


def settled_checks(evaluate: Callable[[], list[Check]], settle_s: float, clock: Callable[[], float],
                   sleep: Callable[[float], None], poll_s: float = 0.2) -> list[Check]:
    """``evaluate()`` again (on fresh telemetry) while every failed check ``can_wait``,
    for up to ``settle_s``: one late heartbeat must not stop a launch that would pass a moment
    later, as a ground station's pre-arm checks also wait. Returns the last checks."""
    deadline = clock() + settle_s
    while True:
        checks = evaluate()
        failed = [c for c in checks if not c.ok]
        if not failed or not all(c.can_wait for c in failed) or clock() >= deadline:
            return checks
        sleep(poll_s)


def format_checklist(vehicle_id: int, checks: list[Check]) -> str:
    lines = [f"pre-flight checklist, vehicle {vehicle_id}:"]
    for c in checks:
        lines.append(f"  [{'x' if c.ok else ' '}] {c.name}: {c.detail}")
    return "\n".join(lines)


@dataclass(frozen=True)
class Failsafe:
    kind: str  # "" = none, "override", "link_lost", "battery_low", "tank_empty", "spray_refused", "pump_fault", "abort"
    action: str  # "none" (stop spraying only), "hold", "rtl"
    reason: str


NONE = Failsafe("", "none", "")

PUMP_FAULT_S = 3.0
"""How long every pump-output report (two at least) may disagree with the spray command before
the pump counts as not following it (``pump_fault``): the output lags a new command by up to
its settling time (:class:`~onboard.pump_check.PumpCheck`), never by seconds."""

MODE_GRACE_S = 2.5
"""How long the autopilot may report another mode than the one the agent put it in before
someone else has it: its heartbeat (1 Hz) shows a mode the agent just set up to a second late."""


def failsafe(
    *,
    now_s: float,
    last_clock_rx_s: float,
    last_neighbour_rx_s: float | None,
    link_timeout_s: float,
    battery_pct: float | None,
    battery_low_pct: float,
    tank_left: float,
    aborted: str | None,
    spray_refused: str | None = None,
    mode: str | None = None,
    expected_mode: str | None = None,
    mode_off_s: float = 0.0,
    armed: bool = True,
    pump_fault: str | None = None,
) -> Failsafe:
    """The failsafe in force now. Losing the ground station's clock or every neighbour holds
    after ``link_timeout_s`` and returns to launch after twice that. ``last_neighbour_rx_s``
    is None when the UAV has no neighbours to lose (a swarm of one). ``spray_refused`` (the
    autopilot's refusal of a spray command) returns to launch at once: the pump may be stuck
    at its last rate, so the UAV must not stay over the area on a plan that assumes control.

    ``override`` comes first: for ``mode_off_s`` > :data:`MODE_GRACE_S` the vehicle has been
    disarmed, or its autopilot has reported ``mode`` instead of ``expected_mode`` (the one the
    agent put it in; a single heartbeat, forged or late, is not enough): the pilot took it, or the autopilot's own failsafe did (a battery or
    GCS-loss RTL, PX4 leaving OFFBOARD). The agent stops spraying (an autopilot's RTL does not
    stop a pump) and commands nothing else: the vehicle is theirs, never to be taken back."""
    if expected_mode is not None and mode_off_s > MODE_GRACE_S:
        if not armed:
            return Failsafe("override", "none", f"its vehicle has been disarmed for {mode_off_s:.1f} s")
        if mode is not None and mode != expected_mode:
            return Failsafe("override", "none", f"its autopilot has been in {mode}, not {expected_mode}, for "
                            f"{mode_off_s:.1f} s: the pilot or the autopilot's own failsafe has the vehicle")
    if aborted:
        return Failsafe("abort", "rtl", aborted)
    if spray_refused:
        return Failsafe("spray_refused", "rtl", spray_refused)
    if pump_fault:  # the autopilot takes the commands but the pump output does not follow them
        return Failsafe("pump_fault", "rtl", pump_fault)
    gs = now_s - last_clock_rx_s
    nb = now_s - last_neighbour_rx_s if last_neighbour_rx_s is not None else 0.0
    silent, what = max((gs, "ground-station clock"), (nb, "neighbour"))
    if silent > 2 * link_timeout_s:
        return Failsafe("link_lost", "rtl", f"no {what} heard for {silent:.1f} s")
    if silent > link_timeout_s:
        return Failsafe("link_lost", "hold", f"no {what} heard for {silent:.1f} s")
    if battery_pct is not None and battery_pct < battery_low_pct:
        return Failsafe("battery_low", "rtl", f"battery {battery_pct:.0f} % < {battery_low_pct:.0f} %")
    if tank_left <= 0:
        return Failsafe("tank_empty", "rtl", "tank empty")
    return NONE


def fence(setpoint: np.ndarray, mission) -> tuple[np.ndarray, bool]:
    """Clip a setpoint into the geofence (the domain less the margin). Returns (setpoint, clipped)."""
    m = mission.control.geofence_margin_m
    lo = np.array([m, m])
    hi = np.array([mission.domain.width_m - m, mission.domain.height_m - m])
    sp = np.clip(np.asarray(setpoint, float), lo, hi)
    return sp, bool(np.any(sp != setpoint))


def rejoin_decision(tel, flavour, battery_low_pct: float) -> tuple[bool, str]:
    """Whether an agent restarted mid-mission may take its vehicle back into the swarm:
    ``(True, state)`` if it is armed, in the air, healthy, and in the control mode or the hold
    mode (a hold is what a lost companion leaves on PX4 with COM_OBL_RC_ACT = Hold, or the
    agent's own link failsafe); ``(False, why)`` otherwise. A vehicle returning or landing is in
    a failsafe the operator must clear (ArduPilot's GCS failsafe, PX4's offboard-loss Land, a
    battery or tank RTL), and any other mode means someone else has it."""
    if not math.isfinite(tel.heartbeat_age_s) or tel.heartbeat_age_s > 3.0:
        return False, "no heartbeat from its autopilot"
    if not tel.armed:
        return False, "its vehicle is disarmed (on the ground): the operator relaunches it"
    if tel.landed_state != "in_air":
        return False, f"its vehicle is not flying (landed state {tel.landed_state})"
    if tel.mode in (flavour.rtl_mode, flavour.land_mode):
        return False, f"its vehicle is in {tel.mode}, a failsafe the operator must clear"
    if tel.mode not in (flavour.control_mode, flavour.hold_mode):
        return False, f"its vehicle is in {tel.mode}, not {flavour.control_mode} or {flavour.hold_mode}: " \
                      "someone else has it"
    if tel.battery_pct is not None and tel.battery_pct < battery_low_pct:
        return False, f"battery {tel.battery_pct:.0f} % < {battery_low_pct:.0f} %"
    if tel.position_xy_m is None:
        return False, "no position from its autopilot"
    return True, f"airborne in {tel.mode}, battery {tel.battery_pct if tel.battery_pct is not None else -1:.0f} %"
