"""An onboard agent's failsafes, its pump and the end of its mission.

A mixin of :class:`onboard.agent.Agent` (its state is made in ``Agent.__init__``):
- the failsafe check of every pass of the mission loop (:func:`onboard.preflight.failsafe` on
  the agent's link, battery, tank, abort and spray-refusal state) and the failsafe itself: stop
  spraying first, then hold or return to launch;
- a link-loss hold that resumes when the link returns (:meth:`_resume`);
- real time: spray counted in the agent's own clock's time, and the spray lease that stops the
  pump when the next tick is late (:meth:`_accrue`, :meth:`_set_rt_rate`, :meth:`_check_lease`);
- the spray command with each setpoint, a refused one, and the pump output read back;
- the end: pump off, land or return to launch, the ``mission_end`` event.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from .autopilot.base import CommandFailed, CommandTimeout
from .preflight import PUMP_FAULT_S, Failsafe, failsafe

# the agent's log: one logger name for all of the agent's parts, so log filters and the tests
# that read an agent's log see one source
log = logging.getLogger("onboard.agent")


class AgentSafety:
    """Failsafes, link-loss hold and resume, the spray lease, the pump and the mission's end
    (mixed into :class:`onboard.agent.Agent`)."""

    def _expected_mode(self, ap) -> str | None:
        """The mode the agent has put its vehicle in: the control mode, or the hold of a link-loss
        failsafe; None once it has sent it home (a return to launch ends in the autopilot's own
        landing and disarm, which are no one else's doing)."""
        if self.failsafe_active is None:
            return ap.flavour.control_mode
        return ap.flavour.hold_mode if self.failsafe_active == ("link_lost", "hold") else None

    def _check_failsafe(self, ap) -> Failsafe:
        now = self._now()
        tel = ap.telemetry()
        want_mode = self._expected_mode(ap)
        if want_mode is None or (tel.mode == want_mode and tel.armed):
            self._mode_off_since = None
        elif self._mode_off_since is None:
            self._mode_off_since = now
        states, rx_s = self.know.neighbour_snapshot("state")
        expected = self.links.expected(self._prev_xy, states) if self.links else set()
        others = [t for v, t in rx_s.items() if v in expected]
        # a neighbour is missed only from the mission's start: states from before it (pre-flight)
        # are not a silence to hold for
        last_nb = (max([*others, self._ticks_from_s]) if others else
                   (self.last_clock_rx_s if len(self.m.vehicles) > 1 else None))
        return failsafe(
            now_s=now,
            last_clock_rx_s=self.last_clock_rx_s,
            last_neighbour_rx_s=last_nb,
            # in lockstep the clock legitimately waits for the slowest process: only a long
            # silence is a lost link
            link_timeout_s=(max(self.m.run.link_timeout_s, 2 * self.opts.wait_timeout_s) if self.lockstep
                            else self.m.run.link_timeout_s),
            battery_pct=tel.battery_pct,
            battery_low_pct=self.m.run.battery_low_pct,
            tank_left=self.tank_left(),
            aborted=self.abort_reason,
            spray_refused=self.spray_refused,
            pump_fault=self._pump_fault(now),
            mode=tel.mode,
            expected_mode=want_mode,
            mode_off_s=0.0 if self._mode_off_since is None else now - self._mode_off_since,
            armed=bool(tel.armed),
        )

    def _pump_fault(self, now: float) -> str | None:
        """Why the pump does not follow its commands, once it has not for PUMP_FAULT_S (a spray
        command the autopilot accepts but no output carries, PX4's ``PWM_MAIN_FUNCn`` not set to
        the actuator set; or a stuck output): None while it does."""
        if self.lockstep:  # (mock vehicles, whose reports come on the mission's clock: a tick late, seconds apart)
            return None
        p = self.pump
        off = p.off_for(now)
        if off < PUMP_FAULT_S:
            return None
        return (f"the pump output has not followed its command for {off:.1f} s ({p.last_output_us:.0f} µs, "
                f"commanded {p.expected_us:.0f} µs): it may be stuck on, or not spraying")

    def _enter_failsafe(self, ap, fs: Failsafe, event) -> None:
        """Stop spraying (always first), then hold or return to launch (an ``override`` only
        stops spraying: the vehicle is someone else's); once per escalation."""
        key = (fs.kind, fs.action)
        if key == self.failsafe_active:
            return
        ap.alive_for(None)  # its commands may take seconds: the next pass of the loop arms the switch again
        self.failsafe_active = key
        self.failsafe_kind = fs.kind
        if key == ("link_lost", "hold"):
            self._held_since = self._now()
        log.warning("failsafe %s: %s → stop spraying, %s", fs.kind, fs.reason, fs.action, extra={"vehicle": self.vid})
        spray = "spray stopped"

        def stop_spray():
            self._pump_off(ap)

        steps = {"hold": (stop_spray, ap.hold), "rtl": (stop_spray, ap.rtl)}.get(fs.action, (stop_spray,))
        for step in steps:
            try:
                step()
            except Exception as e:  # noqa: BLE001 - keep trying the rest of the failsafe
                if step is stop_spray:
                    spray = "spray stop REFUSED"
                log.error("failsafe step %s failed: %s", step.__name__, e)
        try:
            event("critical", "failsafe", f"vehicle {self.vid}: {fs.kind}: {fs.reason}; {spray}, {fs.action}")
        except Exception:  # noqa: BLE001 - the link may be what failed
            log.debug("failsafe event not published", exc_info=True)

    def _accrue(self) -> None:
        """Real time: add what the pump delivered at the rate in force since the last accrual."""
        now = self._now()
        if self._rt_since is not None:
            self.sprayed += self._rt_rate * max(0.0, now - self._rt_since)
        self._rt_since = now

    def _set_rt_rate(self, spray: float) -> None:
        """Real time: a new rate is in force from now (what was in force until now is counted)."""
        self._accrue()
        self._rt_rate = float(spray)
        self._rt_cmd_at = self._now()
        self._lease_stop_sent = False  # a tick's command supersedes a spray stop still in flight

    def _lease_over(self) -> bool:
        """Real time: the pump runs on a command older than the spray lease."""
        return not self.lockstep and self._rt_rate > 0.0 and self._now() - self._rt_cmd_at > self.spray_lease_s

    def _check_lease(self, ap) -> None:
        """Real time: stop the pump when its command is older than the spray lease (the next
        tick is late: a loaded ground station or a link that is about to fail).

        The stop goes without waiting for its ACK (``ap.stop_spray_nowait``), and each pass of
        the mission loop asks what came of it: a lossy link must not hold the loop for a
        command's retries (at 40 % loss a stop waited for as four attempts of 1 s stalled an
        agent for 4.2 s, ticks it then skipped). Until the ACK comes the pump counts as running
        at its last rate (the budget is never undercounted); no ACK within the timeout sends the
        stop again; the next tick's own command supersedes it."""
        if not self._lease_over():
            return
        age_s = self._now() - self._rt_cmd_at
        try:
            if not self._lease_stop_sent:
                ap.spray_ack_state()  # the last tick's verdict first: a refusal is the failsafe's
                ap.stop_spray_nowait()
                self._lease_stop_sent = True
                self.lease_stops_sent += 1
            state = ap.spray_ack_state()
        except CommandFailed as e:
            self._lease_stop_sent = False
            self._on_spray_refused(e)
            return
        except CommandTimeout as e:  # (a backend that waits) the pump may still run: the next check tries again
            self._lease_stop_sent = False
            log.warning("no tick for %.2f s: the spray stop went unanswered (%s); trying again", age_s, e)
            return
        if state == "pending":
            return
        self._lease_stop_sent = False
        if state == "lost":  # the pump may still run: the next pass sends it again
            log.warning("no tick for %.2f s: the spray stop went unanswered within %.1f s; sending it again",
                        age_s, getattr(ap, "command_timeout_s", float("nan")))
            return
        self.pump.command(ap.flavour.pump_expected_us(0.0, self.m.spray, self.pump_max), self._now())
        self._set_rt_rate(0.0)
        self.lease_stops += 1
        log.log(logging.WARNING if self.lease_stops == 1 else logging.DEBUG,
                "no tick for %.2f s: spray stopped until the next one (lease %.2f s; %d so far)",
                age_s, self.spray_lease_s, self.lease_stops)

    def _pump_off(self, ap) -> None:
        """Spray rate 0 now (``ap.stop_spray``), and everything that tracks the pump knows it."""
        ap.stop_spray()
        self.pump.command(ap.flavour.pump_expected_us(0.0, self.m.spray, self.pump_max), self._now())
        if not self.lockstep:
            self._set_rt_rate(0.0)

    def _resume(self, ap, event) -> None:
        """The link is back before the hold escalated to a return to launch: take the vehicle
        back into the control mode and fly the mission again (the next tick plans and sprays).
        Only a link-loss hold ends this way; every other failsafe is the operator's to clear."""
        held_s = self._now() - self._held_since if self._held_since is not None else float("nan")
        tel = ap.telemetry()
        if tel.mode != ap.flavour.hold_mode or not tel.armed:
            return  # someone else has the vehicle now (the override check says so): never take it back
        ap.alive_for(None)  # (mode changes may take seconds; the next pass arms the switch again)
        xy = tuple(np.asarray(tel.position_xy_m, float))
        try:
            # PX4 takes OFFBOARD back only with setpoints arriving: the keep-alive stream runs in
            # real time; in lockstep this one (the hold position) is the newest it has seen
            ap.send_setpoint(xy, self.alt_m)
            self._retry_control_mode(ap)
        except Exception as e:  # noqa: BLE001 - stay in the hold; the next pass tries again
            log.error("link back, but %s refused: %s; holding", ap.flavour.control_mode, e)
            return
        self.failsafe_active, self.failsafe_kind, self._held_since = None, "", None
        self._mode_off_since = None
        text = f"vehicle {self.vid}: link back after {held_s:.1f} s in hold; resumes the mission in {ap.flavour.control_mode}"
        log.warning("%s", text)
        try:
            event("warning", "resumed", text)
        except Exception:  # noqa: BLE001
            log.debug("resume event not published", exc_info=True)

    def _retry_control_mode(self, ap, attempts: int = 3) -> None:
        for i in range(attempts):
            try:
                ap.set_mode(ap.flavour.control_mode)
                return
            except Exception:  # noqa: BLE001 - retried, the last error goes up
                if i == attempts - 1:
                    raise
                time.sleep(0.2)

    def _send_tick(self, ap, rate: float, xy_sp, t_ms: int) -> float:
        """``ap.send_tick``; returns the rate sent. If the previous spray command was refused,
        that verdict (consumed by the call) puts the UAV in failsafe and rate 0 goes instead."""
        self._check_pump(ap)
        try:
            ap.send_tick(rate, xy_sp, self.alt_m, time_boot_ms=t_ms)
        except CommandFailed as e:
            self._on_spray_refused(e)
            ap.send_tick(0.0, xy_sp, self.alt_m, time_boot_ms=t_ms)
            rate = 0.0
        self.pump.command(ap.flavour.pump_expected_us(rate, self.m.spray, self.pump_max), self._now())
        return rate

    def _check_pump(self, ap) -> None:
        """Fold the newest pump-output report into :attr:`pump`; say so when the output stops
        following the command, and when it follows again."""
        tel = ap.telemetry()
        if tel.outputs_time_s is None or tel.outputs_time_s == self._pump_seen:
            return
        self._pump_seen = tel.outputs_time_s
        before = self.pump.state
        state = self.pump.observe(ap.flavour.pump_output_us(tel, self.m.spray), self._now())
        if state == "mismatch" and before != "mismatch":
            log.error("pump output %s µs does not follow the commanded %.0f µs",
                      ap.flavour.pump_output_us(tel, self.m.spray), self.pump.expected_us)
        elif state == "confirmed" and before == "mismatch":
            log.warning("pump output follows the command again")

    def _on_spray_refused(self, e: CommandFailed) -> None:
        """Note a refused spray command; the mission loop's failsafe check then stops the spray
        (best effort: the autopilot may refuse that too) and returns to launch."""
        self.spray_refusals += 1
        if self.spray_refused is None:
            self.spray_refused = str(e)
            log.error("%s: spray command refused; failsafe: stop spraying, return to launch", e)
        else:  # the failsafe keeps commanding 0; each refusal is counted
            log.debug("%s (refusal %d)", e, self.spray_refusals)

    def tank_left(self) -> float:
        return max(self.veh.tank_capacity - self.sprayed, 0.0)

    def _end(self, ap, event, why: str) -> int:
        """Stop the pump, then land or return to launch. A pump-off that is refused or goes
        unanswered does not keep the vehicle up: it is logged, said in ``mission_end``, and
        the vehicle still lands or returns."""
        spray = "spray stopped"
        ap.alive_for(None)  # the landing or return goes on with its heartbeats, however long it takes
        try:
            self._pump_off(ap)
        except CommandFailed as e:  # still land or return to launch
            self._on_spray_refused(e)
            spray = "spray stop REFUSED"
        except CommandTimeout as e:
            log.error("vehicle %s: the spray stop went unanswered (%s); landing or returning all the same", self.vid, e)
            spray = "spray stop UNANSWERED"
        fallback = ""
        if why == "override":  # the pilot's or the autopilot's own: the agent commands it no more
            want, fallback = None, f"left in {ap.telemetry().mode} to whoever took it: no land or return commanded"
        elif self.failsafe_active and self.failsafe_active[1] == "rtl":
            want = ap.flavour.rtl_mode  # already returning to launch
        else:
            want, fallback = self._land_or_return(ap, "rtl" if self.m.run.end_action == "rtl" or why != "end" else "land")
        deadline = self._now() + 3.0  # see the autopilot's heartbeat confirm the mode
        while want is not None and ap.telemetry().mode != want and self._now() < deadline:
            time.sleep(0.05)
        if want is not None and ap.telemetry().mode != want:
            log.warning("autopilot still reports %s, expected %s", ap.telemetry().mode, want)
        self._check_pump(ap)
        p = self.pump
        pump = (f"pump output confirmed in {p.confirmed} reports, off the command in {p.mismatched}"
                + (f" (worst {p.worst_error_us:.0f} µs)" if p.mismatched else "")
                if p.confirmed or p.mismatched else "pump output never reported")
        calm = why == "end" and not self.spray_refused and spray == "spray stopped" and not fallback
        event("info" if calm else "warning", "mission_end",
              f"vehicle {self.vid}: {why}{': ' + self.abort_reason if self.abort_reason else ''}; {spray}; "
              f"{fallback + '; ' if fallback else ''}{pump}")
        return 0

    def _land_or_return(self, ap, first: str) -> tuple[str, str]:
        """Switch to LAND or RTL (``first``), and to the other if the autopilot refuses it or
        does not answer: a vehicle must not be left holding its last setpoint. Returns the mode
        asked for and what happened ("" when ``first`` was taken); if the autopilot takes
        neither, the error goes up (the agent ends, and the autopilot's own failsafe is left)."""
        steps = {"land": (ap.land, ap.flavour.land_mode), "rtl": (ap.rtl, ap.flavour.rtl_mode)}
        other = "rtl" if first == "land" else "land"
        try:
            steps[first][0]()
            return steps[first][1], ""
        except (CommandFailed, CommandTimeout) as e:
            note = f"{steps[first][1]} not taken ({e}): {steps[other][1]} instead"
            log.error("vehicle %s: %s", self.vid, note)
        steps[other][0]()
        return steps[other][1], note
