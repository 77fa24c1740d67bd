"""The flavours' pre-flight sequences (PX4 OFFBOARD take-off, ArduPilot GUIDED take-off) and the
wait until the vehicle is ready, shared by every backend."""

from __future__ import annotations

import math
import logging
import time
from collections.abc import Callable

from .errors import AutopilotError, AutopilotTimeout, CommandFailed, CommandTimeout, PreflightFailed  # noqa: F401
from .telemetry import NO_TICK_MS, Telemetry

log = logging.getLogger(__name__)

PX4_OFFBOARD_STREAM_S = 1.2
"""PX4 takes OFFBOARD only after setpoints have streamed for about 1 s of its own time
(``../shared/docs/AUTOPILOTS.md``); the stream runs this long, in the autopilot's seconds."""


class PreflightSequences:
    """The flavours' pre-flight sequences, shared by every backend.

    Needs from the backend: ``set_mode(name)``, ``arm()``, ``command_long(cmd, params, name)``,
    ``send_setpoint``, ``start_setpoint_stream``, ``stop_setpoint_stream``, ``_tracker``,
    ``_clock``, ``flavour``, ``vehicle_id``, ``geo`` and a ``preflight_log`` list; the tracker
    is made with ``mission_alt0_m=geo.alt0_m``.
    """

    NAV_TAKEOFF = 22
    REQUEST_MESSAGE = 512
    MSG_ID = {"HOME_POSITION": 242, "GPS_GLOBAL_ORIGIN": 49}
    READY_REQUEST_EVERY_S = 2.0
    GROUND_ALTITUDE_WAIT_S = 3.0
    """How long :meth:`latch_alt_reference` waits on the ground for a first GLOBAL_POSITION_INT
    (autopilot seconds) before it takes home: several periods of the slowest default stream."""

    def ready_missing(self, t: Telemetry) -> list[str]:
        """What :meth:`wait_ready` still waits for. The EKF origin matters only to local NED
        setpoints; with global ones the vehicle's own origin never enters the mission frame."""
        missing = [n for n, ok in (("3D GPS fix (GPS_RAW_INT)", t.gps_fix >= 3), ("HOME_POSITION", t.home_set),
                                   ("SYS_STATUS", t.sys_status_seen)) if not ok]
        if self.setpoint_frame == "local_ned" and not t.origin_set:
            missing.append("EKF origin (GPS_GLOBAL_ORIGIN or HOME_POSITION)")
        return missing

    def wait_ready(self, timeout_s: float) -> Telemetry:
        """Wait for a 3D fix, HOME_POSITION and a SYS_STATUS (the checklist reads the battery from
        it), and the EKF origin for local NED setpoints.

        Streams must have been asked for (:meth:`set_rates`): ArduPilot sends nothing unasked.
        HOME_POSITION (and GPS_GLOBAL_ORIGIN) is also asked for with MAV_CMD_REQUEST_MESSAGE
        every :data:`READY_REQUEST_EVERY_S` while missing: an autopilot that sends them only when
        they change (PX4's origin) has sent them long before a companion computer that rebooted
        connects. The origin then comes from HOME_POSITION's lat/lon less its local x/y/z."""
        deadline = self._clock() + timeout_s
        while True:
            t = self._tracker.snapshot()
            missing = self.ready_missing(t)
            if not missing:
                return t
            left = deadline - self._clock()
            if left <= 0:
                raise AutopilotTimeout(
                    f"vehicle {self.vehicle_id}: not ready within {timeout_s:g} s, missing {', '.join(missing)}")
            name = ("HOME_POSITION" if not t.home_set else
                    "GPS_GLOBAL_ORIGIN" if self.setpoint_frame == "local_ned" and not t.origin_set else None)
            if name is not None:
                try:
                    self.command_long(self.REQUEST_MESSAGE, (float(self.MSG_ID[name]),), f"REQUEST_MESSAGE {name}")
                except AutopilotError as e:  # refused before the fix, or unsupported: the stream may still come
                    log.debug("vehicle %s: %s", self.vehicle_id, e)
            self._tracker.wait_for(lambda t: not self.ready_missing(t),
                                   min(self.READY_REQUEST_EVERY_S, max(0.0, deadline - self._clock())))

    LANDED_STATE_GRACE_S = 3.0
    """How long the vehicle may be at its take-off altitude while its landed state still says
    otherwise before pre-flight ends anyway (a stale or missing EXTENDED_SYS_STATE stream must
    not keep a flying vehicle in pre-flight); the state it saw is logged."""

    CLIMB_STALL_S = 10.0
    """A climb that gains less than :data:`CLIMB_PROGRESS_M` in this many of the autopilot's
    seconds (its position reports' ``time_boot_ms``, so a sped-up SITL or a starved link counts
    right), off the ground and short of the take-off altitude, has stopped: pre-flight fails at
    once with both altitudes, instead of waiting out its whole timeout."""
    CLIMB_PROGRESS_M = 0.2

    def _wait_airborne(self, alt_m: float, mode: str | None, timeout_s: float) -> Telemetry:
        tol = max(0.3, 0.05 * alt_m)
        since: float | None = None  # when the altitude was reached (and held since)
        best_alt = best_ms = None  # the highest altitude so far, and the report stamp that last raised it
        stalled: Telemetry | None = None

        def up(t: Telemetry) -> bool:
            nonlocal since, best_alt, best_ms, stalled
            # near the altitude, and out of the take-off: an autopilot still in its take-off
            # (EXTENDED_SYS_STATE landed state TAKEOFF) may not take a position target yet, so
            # the first one would be lost. One that reports no landed state is judged by altitude
            climbing = t.armed and (mode is None or t.mode == mode) and t.alt_m is not None
            at_alt = climbing and t.alt_m >= alt_m - tol
            stamp = t.position_time_boot_ms
            if climbing and not at_alt and t.alt_m > tol and stamp is not None:  # off the ground, not there yet
                # (a stamp that goes back: the autopilot's clock restarted, so the climb is timed anew)
                if best_ms is None or stamp < best_ms or t.alt_m >= best_alt + self.CLIMB_PROGRESS_M:
                    best_alt, best_ms = t.alt_m, stamp
                elif stamp - best_ms >= 1000.0 * self.CLIMB_STALL_S:
                    stalled = t
                    return True
            if not at_alt:
                since = None
                return False
            if t.landed_state in ("in_air", "undefined"):
                return True
            if since is None:
                since = self._clock()
            return self._clock() - since >= self.LANDED_STATE_GRACE_S

        t = self._tracker.wait_for(up, timeout_s)
        if t is None:
            s = self._tracker.snapshot()
            raise PreflightFailed(
                f"vehicle {self.vehicle_id}: not airborne at {alt_m:g} m in {mode or 'any mode'} within "
                f"{timeout_s:g} s (mode {s.mode}, armed {s.armed}, alt {s.alt_m}, landed state {s.landed_state})"
            )
        if stalled is not None:
            raise PreflightFailed(
                f"vehicle {self.vehicle_id}: the climb stopped at {stalled.alt_m:.1f} m, short of the take-off "
                f"altitude {alt_m:g} m (less than {self.CLIMB_PROGRESS_M:g} m gained in {self.CLIMB_STALL_S:g} s of "
                f"the autopilot's clock; mode {stalled.mode}, landed state {stalled.landed_state})")
        if t.landed_state not in ("in_air", "undefined"):
            note = (f"airborne by altitude: landed state still {t.landed_state} after "
                    f"{self.LANDED_STATE_GRACE_S:g} s at {t.alt_m:.2f} m")
            self.preflight_log.append(note)
            log.warning("vehicle %s: %s", self.vehicle_id, note)
        return t

    REASON_WINDOW = 8
    """STATUSTEXTs before a refusal that may carry its reason (PX4 reports its failed checks
    when they fail, and answers an arm request only "Resolve system health failures first")."""

    EARLIER_PROBLEMS_S = 120.0
    """How far back (s) the autopilot's earlier warnings go into a refusal's error."""

    def _earlier_problems(self, reasons: list[str]) -> str:
        """The autopilot's warnings (severity WARNING or worse) of the last
        :data:`EARLIER_PROBLEMS_S` that the refusal's own texts do not already say, with their
        age: PX4 names a failed check once, when it starts failing (its "Low battery" came
        before the arm request, which it then refused with "Resolve system health failures
        first" alone)."""
        now = self._clock()
        said = " ".join(reasons)
        earlier = [f"{text} ({now - seen:.0f} s before)"
                   for text, seen in self._tracker.snapshot().problem_texts
                   if now - seen <= self.EARLIER_PROBLEMS_S and text not in said]
        return "; earlier warnings: " + "; ".join(earlier[-4:]) if earlier else ""

    def _retry_refused(self, step: str, fn: Callable[[], None], deadline: float, retry_s: float) -> None:
        """Run ``fn`` until accepted; each refusal's STATUSTEXT reasons are logged and kept. A
        command that goes unanswered is sent again the same way, until ``deadline``; the error
        then carries the autopilot's own words, not only the result code, and its earlier
        warnings (:meth:`_earlier_problems`)."""
        reasons: list[str] = []
        while True:
            texts = self._tracker.snapshot().status_texts
            before = list(texts[-self.REASON_WINDOW:])
            try:
                fn()
                return
            except (CommandFailed, CommandTimeout) as e:
                time.sleep(0.2)  # the STATUSTEXT reason follows the ack
                now_texts = list(self._tracker.snapshot().status_texts)
                new = now_texts[len(texts):] if len(now_texts) >= len(texts) else now_texts
                reasons = [r for r in dict.fromkeys(before + new) if r] or [getattr(e, "result", "") or str(e)]
                for r in new or [reasons[-1]]:
                    self.preflight_log.append(f"{step} refused: {r}")
                    log.warning("vehicle %s: %s refused: %s", self.vehicle_id, step, r)
                if self._clock() + retry_s > deadline:
                    raise PreflightFailed(
                        f"vehicle {self.vehicle_id}: {step} refused until timeout; the autopilot said: "
                        + "; ".join(reasons[-4:]) + self._earlier_problems(reasons[-4:])) from None
                time.sleep(retry_s)

    def wait_offboard_stream(self, speedup: float = 1.0) -> None:
        """With the setpoint stream running, wait the :data:`PX4_OFFBOARD_STREAM_S` of the
        autopilot's seconds PX4 needs before it takes OFFBOARD (``speedup``: the autopilot's
        seconds in a wall second)."""
        t_end = self._clock() + PX4_OFFBOARD_STREAM_S / speedup
        while self._clock() < t_end:
            time.sleep(0.05)

    @property
    def alt_ref_amsl_m(self) -> float:
        """What every altitude this link sends or reads is above (AMSL m): the mission origin's
        until :meth:`latch_alt_reference`; kept by the tracker, which reads altitudes from it."""
        return self._tracker.alt_reference_m

    def latch_alt_reference(self, kind: str, ground_wait_s: float | None = None) -> float:
        """Fix what every altitude this link sends or reads is above (``geo.alt_reference``),
        and return it (AMSL m). ``"origin"``: the mission origin's ``geo.origin_alt_m``.
        ``"takeoff"``: the vehicle's own AMSL altitude (GLOBAL_POSITION_INT, its EKF's) while
        it is on the ground, disarmed: a GNSS altitude error or an origin altitude that is wrong
        for the site then moves neither the climb nor the height over the ground. An agent that
        starts with its vehicle in the air (a restart) takes its home, the take-off point.

        A vehicle on the ground whose first GLOBAL_POSITION_INT has not come yet is waited for,
        up to ``ground_wait_s`` of the autopilot's seconds (:data:`GROUND_ALTITUDE_WAIT_S`):
        PX4 sends HOME_POSITION and its fix before it streams GLOBAL_POSITION_INT at the rate
        asked (SIH: 0.4 s later), and its home is not the ground's altitude (SIH's wandered
        0.4 m). Only if none comes in that time is home taken, and the log says so."""
        t = self._tracker.snapshot()
        on_ground = lambda s: not s.armed and s.landed_state in ("on_ground", "undefined")  # noqa: E731
        waited = ""
        if kind == "takeoff" and on_ground(t) and t.alt_amsl_m is None:
            wait_s = self.GROUND_ALTITUDE_WAIT_S if ground_wait_s is None else float(ground_wait_s)
            t0 = self._clock()
            got = self._tracker.wait_for(lambda s: s.alt_amsl_m is not None or not on_ground(s), wait_s)
            t = got if got is not None else self._tracker.snapshot()
            waited = (f", after {self._clock() - t0:.2f} s for its first GLOBAL_POSITION_INT" if got is not None
                      else f"; no GLOBAL_POSITION_INT on the ground within {wait_s:g} s")
        if kind == "origin":
            ref, source = float(self.geo.alt0_m), "geo.origin_alt_m"
        elif kind != "takeoff":
            raise ValueError(f"geo.alt_reference: expected 'takeoff' or 'origin', got {kind!r}")
        elif on_ground(t) and t.alt_amsl_m is not None:
            ref, source = float(t.alt_amsl_m), f"the vehicle's altitude on the ground{waited}"
        elif t.home_alt_amsl_m is not None:
            why = ("it reported no altitude on the ground" + waited if on_ground(t)
                   else "the vehicle was not on the ground")
            ref, source = float(t.home_alt_amsl_m), f"home ({why})"
        else:
            raise PreflightFailed(f"vehicle {self.vehicle_id}: no altitude to take off from: neither a "
                                  "GLOBAL_POSITION_INT on the ground nor a HOME_POSITION")
        self._tracker.set_alt_reference(ref)
        note = f"altitude reference {ref:.2f} m AMSL ({source})"
        self.preflight_log.append(note)
        log.info("vehicle %s: %s", self.vehicle_id, note)
        return ref

    def _takeoff(self, alt_m: float) -> None:
        """NAV_TAKEOFF to ``alt_m`` above the altitude reference: param7 is relative to home on
        ArduPilot, so the difference between home and the reference is taken out here."""
        home = self._tracker.snapshot().home_alt_amsl_m
        if home is None or not math.isfinite(home):
            raise PreflightFailed(f"vehicle {self.vehicle_id}: NAV_TAKEOFF needs the home altitude (HOME_POSITION), none received")
        p7 = self.flavour.takeoff_param7(self.alt_ref_amsl_m + alt_m - home, home)
        self.command_long(self.NAV_TAKEOFF, (0.0, 0.0, 0.0, float("nan"), 0.0, 0.0, p7), "NAV_TAKEOFF")
        self.preflight_log.append(f"takeoff param7 {p7:g}")

    def preflight(
        self,
        takeoff_alt_m: float,
        hold_xy: tuple[float, float],
        stream_setpoint: bool = True,
        *,
        stream_rate_hz: float = 10.0,
        timeout_s: float = 30.0,
        retry_s: float = 0.5,
        speedup: float = 1.0,
    ) -> Telemetry:
        """Run the flavour's pre-flight (see :meth:`AutopilotLink.preflight`).

        PX4 ("offboard"): stream the hold setpoint, at the take-off altitude, at >= 5 Hz for
        1.2 s, OFFBOARD, then arm (each retried while refused: "heading estimate not stable"
        comes first on a fresh PX4). Armed in OFFBOARD, PX4 climbs to the streamed setpoint.
        No NAV_TAKEOFF: PX4's navigator reads finite param5/6 as the take-off latitude and
        longitude, and AUTO.TAKEOFF would need OFFBOARD again afterwards.
        ArduPilot ("guided"): GUIDED and arm, each retried while refused (EKF origin, pre-arm
        checks), NAV_TAKEOFF with a relative param7, then the hold setpoint.
        ``speedup``: the autopilot's seconds in a wall second (SITL's ``--speedup``, a lockstep
        run's mocks); PX4's stream before OFFBOARD lasts :data:`PX4_OFFBOARD_STREAM_S` of them,
        and a refused mode or arm is tried again after ``retry_s`` of them.
        """
        if not (math.isfinite(takeoff_alt_m) and takeoff_alt_m > 0):
            raise ValueError(f"preflight: takeoff_alt_m must be > 0 m, got {takeoff_alt_m!r}")
        deadline = self._clock() + timeout_s
        retry_s = retry_s / max(1.0, speedup)
        mode = self.flavour.control_mode
        left = lambda: max(1.0, deadline - self._clock())  # noqa: E731
        if self.flavour.preflight_kind == "offboard":
            self.send_setpoint(hold_xy, takeoff_alt_m, NO_TICK_MS)
            self.start_setpoint_stream(max(stream_rate_hz, 5.0))
            self.wait_offboard_stream(speedup)
            self._retry_refused("mode", lambda: self.set_mode(mode), deadline, retry_s)
            self.preflight_log.append(f"mode {mode}")
            self._retry_refused("arm", self.arm, deadline, retry_s)
            self.preflight_log.append("armed")
            t = self._wait_airborne(takeoff_alt_m, mode, left())
        elif self.flavour.preflight_kind == "guided":
            self._retry_refused("mode", lambda: self.set_mode(mode), deadline, retry_s)
            self.preflight_log.append(f"mode {mode}")
            self._retry_refused("arm", self.arm, deadline, retry_s)
            self.preflight_log.append("armed")
            self._takeoff(takeoff_alt_m)
            t = self._wait_airborne(takeoff_alt_m, mode, left())
            self.send_setpoint(hold_xy, takeoff_alt_m, NO_TICK_MS)
            if stream_setpoint:
                self.start_setpoint_stream(stream_rate_hz)
        else:
            raise PreflightFailed(f"vehicle {self.vehicle_id}: unknown pre-flight kind {self.flavour.preflight_kind!r}")
        if not stream_setpoint:
            self.stop_setpoint_stream()
        self.preflight_log.append("airborne")
        return t
