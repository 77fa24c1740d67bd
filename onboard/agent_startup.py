"""An onboard agent's start-up: the mission fetched, the autopilot connected, the pre-flight
checks, take-off; or, started into a running mission, its rejoining the swarm.

:func:`fetch_mission` gets the mission from the ground station's queryable. The rest is a
mixin of :class:`onboard.agent.Agent` (its state is made in ``Agent.__init__``): ``_run`` opens
the agent's publishers and subscriptions on its bus, connects its autopilot (under the host's
start-up gate), and either flies the pre-flight checklist and takes off, or, when the ground
station's clock is already sensing (a rebooted companion computer), rejoins if the vehicle is
airborne and healthy (:func:`onboard.preflight.rejoin_decision`) and otherwise stays out.
Then it runs the mission loop, and on the way out stops the spray and closes the autopilot.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import time

import numpy as np

from sprayswarm import keys, wire
from sprayswarm.config import Mission, load_mission_text
from sprayswarm.process import deferred_interrupts
from sprayswarm.zenoh_conf import client_config, open_session, token_grace_s

from .bus import AgentBus
from .host import refuse_a_second_agent
from .neighbours import NeighbourLinks
from .autopilot.base import (STARTUP_POSITION_HZ, AutopilotTimeout, PreflightFailed, request_telemetry,
                             set_flying_rates, set_waiting_rates)
from .preflight import (format_checklist, param_checks, params_enough, preflight_checks, rejoin_decision,
                        safety_params, settled_checks)

# the agent's log: one logger name for all of the agent's parts, so log filters and the tests
# that read an agent's log see one source
log = logging.getLogger("onboard.agent")

PREFLIGHT_SETTLE_S = 10.0
"""How long a failed pre-flight check that can pass by waiting (a late heartbeat, a fix or a
home report still to come) is evaluated again before the launch stops (preflight.settled_checks)."""
PARAMS_TIMEOUT_S = 3.0
"""The longest wait for the autopilot's safety parameters (:func:`~onboard.preflight.safety_params`)."""


def fetch_mission(router: list[str], mission_name: str, timeout_s: float = 10.0, tls=None, scope=None) -> Mission:
    """Fetch the mission config from the ground station's queryable (on ``scope``, an open
    session scope, or on a session opened for it)."""
    if scope is None:
        with open_session(client_config(router, tls=tls)) as own:
            return fetch_mission(router, mission_name, timeout_s, scope=own)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for reply in scope.session.get(keys.config(mission_name), timeout=2.0):
            if reply.ok is None:
                continue
            msg = wire.decode(reply.ok.payload.to_bytes(), expected=wire.MissionConfig)
            return load_mission_text(msg.toml, f"mission {mission_name!r} from {router[0]}")
        time.sleep(0.2)
    raise TimeoutError(f"mission {mission_name!r}: no config served on {router} within {timeout_s:.0f} s")


class AgentStartup:
    """Start-up, pre-flight, take-off, or a rejoin mid-mission (mixed into :class:`onboard.agent.Agent`)."""

    def _run(self, scope: AgentBus) -> int:
        from .autopilot import open_autopilot

        # before anything of this agent is declared and before its autopilot link opens
        refuse_a_second_agent(scope, keys.uav_alive(self.name, self.vid), self.vid,
                              token_grace_s(self.m.run.zenoh_lease_s))
        self.links = NeighbourLinks(self.m, self.vid, scope, self._rx_state, self._rx_cell, self.lockstep)
        pub_status = scope.publisher(keys.uav_status(self.name, self.vid))
        # the ground station waits on each stage (connected, airborne, rejoined) and on the events
        # (startup_failed, mission_end): never dropped on a full link
        pub_ready = scope.publisher(keys.ready(self.name, self.vid), lossless=True)
        pub_event = scope.publisher(keys.uav_event(self.name, self.vid), lossless=True)
        scope.subscriber(keys.clock(self.name), wire.ClockTick, self._rx_clock)
        scope.subscriber(keys.command(self.name), wire.Command, self._on_command)
        scope.liveliness_token(keys.uav_alive(self.name, self.vid))
        # the swarm's liveliness comes on the bus's control session, so news of a dead agent
        # never queues behind a backlog of readings on the data link
        scope.liveliness_subscriber(keys.uav_all(self.name, "alive"), self._on_alive)
        start_xy = np.array([self.veh.start_east_m, self.veh.start_north_m])
        self._update_sensor_subscriptions(scope, start_xy)
        self.links.update(start_xy, self._tick_no)
        if self.links.zoned:
            g = self.links.grid
            log.info("neighbour exchange: %d x %d zones, zones subscribed: %d (within %.2f m)",
                     g.nx, g.ny, len(self.links.zones()), self.links.want_m)

        def event(severity, kind, text):
            ev = wire.Event(t_s=max(self.mission_t, 0.0), source=f"agent{self.vid}", severity=severity,
                            kind=kind, text=text, vehicle_id=self.vid)
            log.info("event %s: %s", kind, text)  # the agent's own record, which a cut link cannot lose
            pub_event.put(wire.encode(ev))

        # a host's agents start a few at a time, and each opens its link only in its turn: an
        # open link parses whatever its autopilot streams unasked (a PX4 about 40 messages a
        # second), which for a waiting agent is CPU taken from those starting
        gate = self.opts.startup_gate or contextlib.nullcontext()
        gate.__enter__()
        gated = True
        try:
            ap = self.autopilot or open_autopilot(self.veh, self.m, url=self.opts.mavlink_url,
                                                  tlog_path=self.opts.tlog_path)
        except BaseException:
            gate.__exit__(None, None, None)
            raise
        self.autopilot = ap
        marks = [("start", time.monotonic())]  # the start-up, phase by phase (logged once airborne)
        try:
            ap.connect(self.m.run.autopilot_timeout_s)
            marks.append(("heartbeat", time.monotonic()))
            ap.send_gcs_heartbeat(1.0 * self.speedup)  # what the autopilot's FS_GCS counts
            # in real time the position stream is the control input. In lockstep the mock sends
            # the position right after each step, so once airborne the periodic stream only
            # keeps the link alive (LOCKSTEP_POSITION_HZ); until then the checks and the climb
            # wait on it, so it runs at STARTUP_POSITION_HZ
            request_telemetry(ap, STARTUP_POSITION_HZ if self.lockstep else 20)
            ap.wait_ready(self.m.run.autopilot_timeout_s)
            marks.append(("ready (fix, home)", time.monotonic()))
            pub_ready.put(wire.encode(wire.Ready(vehicle_id=self.vid, t_s=0.0, stage="connected")))
            try:  # a position report, for the geofence check
                tel = ap.wait_telemetry_after(0, self.m.run.autopilot_timeout_s)
            except AutopilotTimeout:
                tel = ap.telemetry()
            ap.latch_alt_reference(self.m.geo.alt_reference)  # on the ground, or (a restart) in the air
            phase = self._mission_phase(scope, tel)
            if phase == "ended":  # started again after the end: nothing to fly, and no take-off
                text = f"vehicle {self.vid}: the mission has ended; nothing to do"
                print(text, flush=True)
                event("info", "after_end", text)
                return 0
            if phase == "running":  # a restart mid-mission (a rebooted companion computer)
                gated = False
                gate.__exit__(None, None, None)
                with deferred_interrupts():
                    return self._rejoin(scope, ap, pub_status, pub_ready, event)
            flavour = ap.flavour.name
            wanted = safety_params(flavour, self.m.spray)
            params = ap.read_params(wanted, PARAMS_TIMEOUT_S, params_enough(flavour, self.m.spray)) if wanted else {}
            own = param_checks(flavour, params, self.m.spray, ap.gcs_sysid)
            checks = settled_checks(lambda: preflight_checks(ap.telemetry(), self.m, self.veh, start_xy) + own,
                                    PREFLIGHT_SETTLE_S, time.monotonic, time.sleep)
            text = format_checklist(self.vid, checks)
            print(text, flush=True)
            failed = [c for c in checks if not c.ok]
            event("error" if failed else "info", "preflight", text)
            if failed:
                raise PreflightFailed(f"vehicle {self.vid}: pre-flight check failed: "
                                      + "; ".join(f"{c.name} ({c.detail})" for c in failed))
            if self.veh.connection != "mock" and not self.opts.arm_confirmed:
                raise PreflightFailed(f"vehicle {self.vid} is a real autopilot ({self.veh.connection}): "
                                      "pass --arm to confirm arming")
            hold_xy = start_xy if self.veh.connection == "mock" else np.asarray(ap.telemetry().position_xy_m)
            marks.append(("pre-flight checks", time.monotonic()))
            ap.preflight(self.alt_m, tuple(hold_xy), stream_setpoint=True, stream_rate_hz=10.0 * self.speedup,
                         speedup=self.speedup, timeout_s=max(30.0, self.m.run.autopilot_timeout_s))
            marks.append(("mode, arm, take-off", time.monotonic()))
            if self.lockstep:
                # nothing waits on the streams until the start, and the swarm's waiting
                # vehicles must leave the CPU to those still starting
                set_waiting_rates(ap)
            else:
                set_flying_rates(ap)
            log.info("start-up of vehicle %d: %s", self.vid, ", ".join(
                f"{name} {b - a:.2f} s" for (_, a), (name, b) in zip(marks, marks[1:])))
            gated = False
            gate.__exit__(None, None, None)
            pub_ready.put(wire.encode(wire.Ready(vehicle_id=self.vid, t_s=0.0, stage="airborne")))
            event("info", "airborne", f"vehicle {self.vid} airborne at {self.alt_m:.1f} m")
            with deferred_interrupts():
                return self._mission_loop(scope, ap, pub_status, pub_ready, event)
        except Exception as e:
            if gated:  # it never took off: say why, for a ground station waiting on it (in a host
                # the process lives on, so its exit tells nobody)
                text = str(e) if str(e).startswith(f"vehicle {self.vid}") else f"vehicle {self.vid}: {e}"
                try:  # (never in place of the failure itself)
                    event("error", "startup_failed", text.splitlines()[0][:wire.MAX_TEXT_CHARS])
                except Exception:  # noqa: BLE001 - a session already gone, say
                    log.debug("could not publish the start-up failure", exc_info=True)
            raise
        finally:
            if gated:
                gate.__exit__(None, None, None)
            self.stop_evt.set()
            if self.faults is not None:
                self.faults.stop()
                log.info("link faults: %s", dict(self.faults.counts))
            log.info("mission ticks run: %d (%d on their readings alone, their ClockTick lost)",
                     self.ticks_run, self.ticks_from_readings)
            if self.lease_stops_sent:
                log.info("spray lease: %d stops sent, %d acknowledged (the others superseded by the next tick's "
                         "command, or unanswered)", self.lease_stops_sent, self.lease_stops)
            zenoh, bus, link = self.drops.as_dict(), scope.drops.as_dict(), ap.counters.snapshot()
            # what went wrong is a warning; the rest is the link's summary
            lost = bool(zenoh or bus or any(link[k] for k in ("bad_frames", "bad_signature", "handler_errors")))
            log.log(logging.WARNING if lost else logging.INFO, "%s at exit: zenoh %s (bus %s); mavlink %s",
                    "dropped" if lost else "nothing dropped", zenoh, bus, link)
            self._sub_queue.put(None)
            if self._sub_thread is not None:
                self._sub_thread.join(timeout=5)
            try:
                ap.stop_spray()
            except Exception:  # noqa: BLE001 - best effort on the way out
                log.debug("stop_spray at exit failed", exc_info=True)
            ap.close()

    def _mission_phase(self, scope, tel) -> str:
        """``"waiting"`` (the mission has not started), ``"running"`` or ``"ended"``: what the
        ground station's clock queryable says (the newest tick it sent; an error reply before
        the start). A vehicle on the ground after its failsafe landed it must know the mission
        runs, or it would take off again. Without an answer, the ticks tell
        (:meth:`_mission_underway`)."""
        try:
            now = scope.ask(keys.clock(self.name), wire.ClockTick, max(2.0, self.m.run.link_timeout_s))
        except Exception as e:  # noqa: BLE001 - a session error: the ticks still tell
            log.warning("clock query failed (%s); watching the ticks instead", e)
            now = None
        if now is False:
            return "waiting"
        if now is not None:
            log.info("ground station clock: %s at tick %d", now.phase, now.tick)
            return "ended" if now.phase == "end" else "running"
        return "running" if self._mission_underway(tel) else "waiting"

    def _mission_underway(self, tel) -> bool:
        """Whether this agent starts into a running mission: the ground station's clock is
        already sensing (it starts only once every vehicle is airborne). A vehicle in the air
        waits up to ``run.link_timeout_s`` for a tick; one on the ground only looks."""
        airborne = tel.armed and tel.landed_state != "on_ground"
        deadline = time.monotonic() + (self.m.run.link_timeout_s if airborne else 0.0)
        seen = []
        while True:
            try:
                seen.append(self.ticks.get(timeout=max(0.0, deadline - time.monotonic())))
            except queue.Empty:
                break
            if seen[-1] is not None and seen[-1].phase == "sense":
                while True:  # every tick queued so far is stale: the loop runs the next one
                    try:
                        if self.ticks.get_nowait() is None:
                            self.ticks.put(None)  # a stop request stays
                            break
                    except queue.Empty:
                        return True
                return True
        for tk in seen:
            self.ticks.put(tk)
        return False

    def _rejoin(self, scope, ap, pub_status, pub_ready, event) -> int:
        """Restarted mid-mission: rejoin the swarm if the vehicle is airborne, healthy and not in
        a failsafe the operator must clear (:func:`onboard.preflight.rejoin_decision`), else
        stay out and say why (exit 0: a service manager must not restart it again and again)."""
        tel = ap.telemetry()
        ok, why = rejoin_decision(tel, ap.flavour, self.m.run.battery_low_pct)
        if ok and not self.opts.journal_path and (self.m.spray.budget == "per_uav" or (
                self.m.spray.budget == "swarm" and self.ledger is None) or np.isfinite(self.veh.tank_capacity)):
            ok, why = False, "no spray journal (--journal): what its pump has spent is unknown"
        if not ok:
            text = f"vehicle {self.vid}: restarted mid-mission; stays out of the swarm: {why}"
            print(text, flush=True)
            log.warning("%s", text)
            event("warning", "stays_out", text)
            pub_ready.put(wire.encode(wire.Ready(vehicle_id=self.vid, t_s=0.0, stage="stays_out")))
            return 0
        self.read_journal()
        if self._journal_resume is None:  # no journal of this mission: the neighbours' ledgers
            self._journal_resume = "ledger" if self.ledger is not None else (0, 0.0, 0.0, 0.0)
        xy = np.asarray(tel.position_xy_m, float)
        self._prev_xy = xy
        self._sub_center = None
        self._apply_subscriptions(scope, self._sensor_channels_near(xy))  # before any tick needs them
        self.links.update(xy, self._tick_no)
        ap.send_setpoint(tuple(xy), self.alt_m)
        ap.start_setpoint_stream(10.0 * self.speedup)  # PX4: proof of life before OFFBOARD
        if tel.mode != ap.flavour.control_mode:
            if ap.flavour.preflight_kind == "offboard":
                ap.wait_offboard_stream(self.speedup)
            ap.set_mode(ap.flavour.control_mode)
        self.rejoined = True
        text = f"vehicle {self.vid}: restarted mid-mission; rejoins the swarm ({why})"
        print(text, flush=True)
        log.warning("%s", text)
        event("warning", "rejoined", text)
        pub_ready.put(wire.encode(wire.Ready(vehicle_id=self.vid, t_s=0.0, stage="rejoined")))
        return self._mission_loop(scope, ap, pub_status, pub_ready, event, started=True)
