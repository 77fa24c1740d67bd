"""The onboard agent: one process per UAV, on its companion computer.

It is a client of the mission's Zenoh router. It subscribes to the mesh sensors
within its sensing range and to its neighbours' states, runs the controller on
what it received (:class:`onboard.brain.Brain`), and drives its own autopilot
over MAVLink (:mod:`onboard.autopilot`). It has no access to the plume or to any
other UAV's internals.

Per tick (both clock modes):
  1. read own position/velocity from telemetry, ``UavState``;
  2. compute own cell (V_i ∩ C_i), ``UavCell``;
  3. plan; send the spray command and the setpoint (one datagram); publish ``UavStatus``.
In lockstep each step waits (bounded) for the messages of the same tick, and the next
tick's ``UavState`` goes out as soon as the autopilot reports the step's end. In real time
it uses whatever is fresh enough and publishes state and cell after the setpoint. Which
neighbours it hears is :class:`onboard.neighbours.NeighbourLinks`' business.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import queue
import threading
import time
from dataclasses import dataclass, replace

import numpy as np

from sprayswarm import keys, layout, linkmodel, wire
from sprayswarm.clock import stack_time
from sprayswarm.config import Mission, load_mission_text
from sprayswarm.process import check_stop, deferred_interrupts
from sprayswarm.zenoh_conf import client_config, open_session

from .brain import Brain, Knowledge
from .bus import AgentBus, SharedSession
from .control import ControlParams
from .control.ledger import ledger_merge, ledger_publish, mission_per_tick_bound, swarm_bound
from .neighbours import NeighbourLinks
from .autopilot.base import (LOCKSTEP_POSITION_HZ, STARTUP_POSITION_HZ, AutopilotTimeout, CommandFailed, PreflightFailed,
                             request_telemetry, set_position_rate)
from .preflight import Failsafe, failsafe, fence, format_checklist, preflight_checks, rejoin_decision
from .pump_check import PumpCheck

log = logging.getLogger(__name__)

__all__ = ["Agent", "AgentOptions", "fetch_mission"]


@dataclass
class AgentOptions:
    router: list[str]
    mavlink_url: str | None = None
    tlog_path: str | None = None
    wait_timeout_s: float = 20.0
    """Lockstep: longest wait for a tick's messages before degrading."""
    start_timeout_s: float = 300.0
    tls: object | None = None
    arm_confirmed: bool = False
    """Real autopilots arm only with the operator's explicit confirmation (--arm)."""
    startup_gate: object = None
    """A context manager held from connecting to the autopilot until airborne (an agent host
    brings its agents up a few at a time, so a burst of start-ups cannot starve the
    autopilots' command acknowledgements); None: no gate."""
    journal_path: str | None = None
    """Where the agent keeps its cumulative spray (rewritten every tick); read back when the
    agent restarts mid-mission, so a rebooted companion computer knows what its pump spent."""
    link_faults: object | None = None
    """Seeded Zenoh receive faults (:class:`onboard.linkfaults.SampleFaults`), for tests and benchmarks."""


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


def _pct_or_nan(pct) -> float:
    """A battery percentage for the wire: NaN (unknown) unless the autopilot reported 0..100."""
    return float(pct) if pct is not None and 0.0 <= pct <= 100.0 else float("nan")


class Agent:
    def __init__(self, mission: Mission, vehicle_id: int, opts: AgentOptions, autopilot=None):
        self.m = mission
        self.speedup = mission.run.speedup
        self._now = stack_time(self.speedup)
        """The stack's seconds: wall seconds × ``run.speedup`` (SITL at N× real time)."""
        self.vid = vehicle_id
        self.veh = mission.vehicle(vehicle_id)
        self.opts = opts
        self.name = mission.name
        self.period = mission.control.period_s
        self.lockstep = mission.run.clock == "lockstep"
        self.sensor_xy = layout.sensor_positions(mission)
        self.params = ControlParams.from_mission(mission)
        # real time: a spray command stays in force until the next tick's, which may be late. The
        # agent stops the pump itself once a command is this old (its lease), counts its spray in
        # its own clock's time, and the budget caps spread what is left over the lease
        self.spray_lease_s = 2.0 * self.period
        if not self.lockstep:
            self.params = replace(self.params, spray_hold_s=self.spray_lease_s)
        self._rt_rate = 0.0  # real time: the spray rate in force, since _rt_since (accrued) ...
        self._rt_since: float | None = None
        self._rt_cmd_at = 0.0  # ... and when it was commanded
        self.lease_stops = 0
        self.brain = Brain(mission, vehicle_id, self.sensor_xy, layout.sensor_area_m2(mission), self.params)
        self.know = Knowledge(len(self.sensor_xy))
        self.geo = layout.geo_frame(mission)
        self.origin = layout.vehicle_origins(mission)[mission.vehicle_ids.index(vehicle_id)]
        self.frame = mission.run.setpoint_frame
        self.pump_max = mission.vehicle_model.pump_max_rate
        self.alt_m = mission.geo.flight_alt_m
        self.sprayed = 0.0
        # swarm budget: this UAV's spray ledger (every UAV's newest known cumulative spray)
        self.ledger = None
        if mission.spray.budget == "swarm" and mission.spray.swarm_count == "ledger":
            n = len(mission.vehicles)
            self.ledger = (np.zeros(n, np.int64), np.zeros(n))
            self.ledger_per_tick = mission_per_tick_bound(mission)
        self.ticks: "queue.Queue[wire.ClockTick]" = queue.Queue()
        self.stop_evt = threading.Event()
        self._interrupted = False
        self.abort_reason: str | None = None
        self.autopilot = autopilot
        self.drops = wire.DropCounter()  # what this agent drops itself (the bus counts undecodable samples)
        self.channel_of = layout.sensor_channels(mission)  # sensor → the key its reading comes on
        self._n_channels = int(self.channel_of.max()) + 1 if len(self.channel_of) else 0
        per_sensor = mission.sensors.transport == "per_sensor"
        self._on_channel = self._on_sensor if per_sensor else self._on_batch
        self._channel_cls = wire.SensorReading if per_sensor else wire.SensorBatch
        self._rx_state, self._rx_cell, self._rx_clock = self._on_state, self._on_cell, self._on_clock
        self.faults = opts.link_faults  # seeded receive faults (tests, benchmarks), from the mission clock's start
        if self.faults is not None:  # on the decoded messages this agent's handlers get
            self._on_channel = self.faults.wrap(self._on_channel)
            self._rx_state, self._rx_cell = self.faults.wrap(self._on_state), self.faults.wrap(self._on_cell)
            self._rx_clock = self.faults.wrap(self._on_clock, when=lambda msg: msg.phase == "sense")
        self._sensor_subs: dict[int, object] = {}  # channel → subscriber
        self._sub_center: np.ndarray | None = None
        self._sub_lock = threading.Lock()
        self._sub_queue: "queue.Queue[set[int] | None]" = queue.Queue()
        self._sub_thread: threading.Thread | None = None
        self._declare_lock = threading.Lock()
        self._declared_tick: dict[int, int] = {}
        self._must_have: set[int] = set()
        self._tick_no = -10  # subscriptions made before the mission count as long established
        self._silent: set[int] = set()
        self.mission_t = 0.0  # mission time of the last tick run
        self.last_clock_rx_s = self._now()
        self.failsafe_active: tuple[str, str] | None = None
        self.failsafe_kind = ""
        self._held_since: float | None = None  # when a link-loss hold began (it may resume)
        self._ticks_from_s = self._now()  # when the mission loop began listening for ticks
        self.spray_refused: str | None = None
        """The autopilot's first refusal of a spray command (then: failsafe, return to launch)."""
        self.spray_refusals = 0
        self.fence_clips = 0
        self.pump = PumpCheck()
        """The pump output read back (SERVO_OUTPUT_RAW) against the spray commands."""
        self._pump_seen: float | None = None
        self._last_sent = None  # (spray rate, xy, stamp ms, wall time) of the last tick sent
        self._state_sent: tuple[int, object] | None = None  # (tick, telemetry) of the last UavState
        self.links: NeighbourLinks | None = None  # set up with the Zenoh session
        self.start_xy = {v.id: np.array([v.start_east_m, v.start_north_m]) for v in mission.vehicles}
        self._prev_xy = self.start_xy[vehicle_id]  # own position at the last tick run
        self.ids = set(mission.vehicle_ids)
        self._lost_at: dict[int, float] = {}  # neighbour → wall time its liveliness token went
        self._alive_again: set[int] = set()  # lost neighbours whose token came back
        self._journal_resume = None  # (tick, t_s, sprayed, rate) from the last life, until applied
        self.rejoined = False
        self._lost_reported: set[int] = set()
        self._last_cmd: tuple[float, int] | None = None  # (spray rate sent, tick) of the last tick run

    # ------------------------------------------------------------------ zenoh
    # handlers get messages the bus decoded (once for every agent of a host that subscribes)
    def _on_sensor(self, msg: wire.SensorReading):
        self.know.reading(msg, self._now())

    def _on_batch(self, msg: wire.SensorBatch):
        self.know.batch(msg, self._now())

    def _neighbour_msg(self, msg):
        """A neighbour's state or cell (the bus decoded it and checked that it came on its own
        vehicle's key), or None: its own, or a vehicle not in this mission (dropped, counted)."""
        if msg.vehicle_id == self.vid:
            return None
        if msg.vehicle_id not in self.ids:
            n = self.drops.add("UnknownVehicle")
            log.log(logging.WARNING if n == 1 else logging.DEBUG, "dropped %s of vehicle %d (UnknownVehicle #%d)",
                    type(msg).__name__, msg.vehicle_id, n)
            return None
        if msg.vehicle_id in self._alive_again:  # a restarted agent: it is back
            self._alive_again.discard(msg.vehicle_id)
            self._lost_at.pop(msg.vehicle_id, None)
            self.know.unforget(msg.vehicle_id)
            log.warning("vehicle %d is back in the swarm", msg.vehicle_id)
        return msg

    def _on_state(self, msg: wire.UavState):
        if self._neighbour_msg(msg) is not None:
            self.know.state(msg, self._now())

    def _on_cell(self, msg: wire.UavCell):
        if self._neighbour_msg(msg) is not None:
            self.know.cell(msg, self._now())

    def _on_alive(self, sample):
        """A neighbour's liveliness token: gone (its agent died or left) or back (restarted)."""
        import zenoh

        try:
            info = keys.parse(str(sample.key_expr), self.name)
        except ValueError:
            return
        vid = info.id
        if info.kind != "uav_alive" or vid == self.vid or vid not in self.ids:
            return
        if sample.kind == zenoh.SampleKind.DELETE:
            if vid not in self._lost_at:
                self._lost_at[vid] = time.time()
                self._alive_again.discard(vid)
                self.know.forget(vid)
                log.warning("vehicle %d: its agent is gone (liveliness); planning without it", vid)
        elif vid in self._lost_at:
            self._alive_again.add(vid)

    def _on_clock(self, msg: wire.ClockTick):
        # the link watchdog counts from a tick's arrival, not from when the loop got to it: a
        # CPU-starved loop is late, not cut off, and a backlog must not hide a cut link
        self.last_clock_rx_s = self._now()
        self.ticks.put(msg)

    def _on_command(self, msg: wire.Command):
        if msg.kind in ("abort", "stop"):
            log.warning("ground station command %s: %s", msg.kind, msg.reason, extra={"vehicle": self.vid})
            self.abort_reason = f"{msg.kind}: {msg.reason}"
            self.stop_evt.set()
            self.ticks.put(None)  # wake the loop

    def _update_sensor_subscriptions(self, scope, xy: np.ndarray) -> None:
        """Keep subscribed the sensors within r_s plus a look-ahead margin (several ticks at top
        speed), so a sensor is subscribed well before it comes into range. Declaring costs
        ~0.3 ms a key, so the deltas are applied by a background thread, off the tick's path."""
        speed = min(self.m.vehicle_model.max_speed_mps, self.params.max_speed_mps)
        margin = max(6.0 * speed * self.period, 0.05 * self.params.r_s)
        if self._sub_center is not None and np.hypot(*(xy - self._sub_center)) < margin / 3.0:
            return
        want = self._sensor_channels_near(xy)
        self._sub_center = xy.copy()
        if self._sub_thread is None:  # first call: synchronous, before the mission starts
            self._apply_subscriptions(scope, want)
            self._sub_thread = threading.Thread(target=self._subscription_worker, args=(scope,),
                                                name=f"subs-{self.vid}", daemon=True)
            self._sub_thread.start()
        else:
            self._sub_queue.put(want)

    def _channels_within(self, d: np.ndarray, radius_m: float) -> set[int]:
        """The channels of the sensors at distance ``d`` <= ``radius_m`` (marked, not sorted:
        this runs every tick)."""
        mark = np.zeros(self._n_channels, bool)
        mark[self.channel_of[d <= radius_m]] = True
        return set(np.flatnonzero(mark).tolist())

    def _apply_subscriptions(self, scope, want: set[int]) -> None:
        with self._declare_lock:  # the worker and the tick's own top-up never declare twice
            with self._sub_lock:
                have = set(self._sensor_subs)
            for sid in sorted(want - have):
                sub = scope.subscriber(layout.channel_key(self.m, sid), self._channel_cls, self._on_channel)
                with self._sub_lock:
                    self._sensor_subs[sid] = sub
                    self._declared_tick[sid] = self._tick_no
            for sid in have - want - self._must_have:
                with self._sub_lock:
                    sub = self._sensor_subs.pop(sid)
                    self._declared_tick.pop(sid, None)
                scope.release(sub)

    def _ensure_subscribed(self, scope, xy: np.ndarray) -> None:
        """Lockstep exactness: every sensor this UAV could need within the next ticks (r_s plus
        three ticks of travel) is subscribed now, synchronously if the worker lags, so it was
        declared at least two ticks before its reading is needed."""
        speed = min(self.m.vehicle_model.max_speed_mps, self.params.max_speed_mps)
        d = np.hypot(*(self.sensor_xy - xy).T)
        need = self._channels_within(d, self.params.r_s + 3.0 * speed * self.period)
        self._must_have = need
        if need - self.subscribed():
            with self._declare_lock:
                with self._sub_lock:
                    missing = sorted(need - set(self._sensor_subs))
                for sid in missing:
                    sub = scope.subscriber(layout.channel_key(self.m, sid), self._channel_cls, self._on_channel)
                    with self._sub_lock:
                        self._sensor_subs[sid] = sub
                        self._declared_tick[sid] = self._tick_no

    def _subscription_worker(self, scope) -> None:
        while not self.stop_evt.is_set():
            try:
                want = self._sub_queue.get(timeout=0.2)
            except queue.Empty:
                continue
            while not self._sub_queue.empty():  # only the latest target matters
                want = self._sub_queue.get_nowait()
            if want is None:
                return
            try:
                self._apply_subscriptions(scope, want)
            except Exception:  # noqa: BLE001 - keep the agent flying on a Zenoh hiccup
                log.exception("sensor subscription update failed")

    def subscribed(self) -> set[int]:
        with self._sub_lock:
            return set(self._sensor_subs)

    # ------------------------------------------------------------------ main
    def run(self, bus: AgentBus | None = None) -> int:
        """Fly the mission. ``bus``: this agent's view of its host's shared Zenoh session;
        without one, the agent opens a session of its own."""
        if bus is None:
            # two sessions: the data one, and a small one for the swarm's liveliness
            with open_session(client_config(self.opts.router, tls=self.opts.tls)) as scope, \
                    open_session(client_config(self.opts.router, tls=self.opts.tls)) as ctl:
                return self.run(SharedSession(scope, shared=False, ctl=ctl).view())
        try:
            return self._run(bus)
        finally:
            bus.close()  # its subscriptions and liveliness token go; the host's session stays

    def interrupt(self) -> None:
        """Stop at the next safe point, as SIGTERM stops a lone agent (the host calls this)."""
        self._interrupted = True
        self.stop_evt.set()
        self.ticks.put(None)

    def _check_stop(self) -> None:
        check_stop()
        if self._interrupted:
            raise KeyboardInterrupt

    def _run(self, scope: AgentBus) -> int:
        from .autopilot import open_autopilot

        self.links = NeighbourLinks(self.m, self.vid, scope, self._rx_state, self._rx_cell, self.lockstep)
        pub_status = scope.publisher(keys.uav_status(self.name, self.vid))
        pub_ready = scope.publisher(keys.ready(self.name, self.vid))
        pub_event = scope.publisher(keys.uav_event(self.name, self.vid))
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

        ap = self.autopilot or open_autopilot(self.veh, self.m, url=self.opts.mavlink_url,
                                              tlog_path=self.opts.tlog_path)
        self.autopilot = ap
        gate = self.opts.startup_gate or contextlib.nullcontext()
        gate.__enter__()
        gated = True
        marks = [("start", time.monotonic())]  # the start-up, phase by phase (logged once airborne)
        try:
            ap.connect(self.m.run.autopilot_timeout_s)
            marks.append(("heartbeat", time.monotonic()))
            ap.send_gcs_heartbeat(1.0 * self.speedup)  # what the autopilot's FS_GCS counts
            # in real time the position stream is the control input. In lockstep the mock sends
            # the position right after each step, so once the mission runs the periodic stream
            # only keeps the link alive (LOCKSTEP_POSITION_HZ); until then the checks, the climb
            # and the mission's start wait on it, so it runs at STARTUP_POSITION_HZ
            request_telemetry(ap, STARTUP_POSITION_HZ if self.lockstep else 20)
            ap.wait_ready(self.m.run.autopilot_timeout_s)
            marks.append(("ready (fix, home)", time.monotonic()))
            pub_ready.put(wire.encode(wire.Ready(vehicle_id=self.vid, t_s=0.0, stage="connected")))
            try:  # a position report, for the geofence check
                tel = ap.wait_telemetry_after(0, self.m.run.autopilot_timeout_s)
            except AutopilotTimeout:
                tel = ap.telemetry()
            if self._mission_underway(tel):  # a restart mid-mission (a rebooted companion computer)
                gated = False
                gate.__exit__(None, None, None)
                with deferred_interrupts():
                    return self._rejoin(scope, ap, pub_status, pub_ready, event)
            checks = preflight_checks(tel, self.m, self.veh, start_xy)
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
                         timeout_s=max(30.0, self.m.run.autopilot_timeout_s))
            marks.append(("mode, arm, take-off", time.monotonic()))
            log.info("start-up of vehicle %d: %s", self.vid, ", ".join(
                f"{name} {b - a:.2f} s" for (_, a), (name, b) in zip(marks, marks[1:])))
            gated = False
            gate.__exit__(None, None, None)
            pub_ready.put(wire.encode(wire.Ready(vehicle_id=self.vid, t_s=0.0, stage="airborne")))
            event("info", "airborne", f"vehicle {self.vid} airborne at {self.alt_m:.1f} m")
            with deferred_interrupts():
                return self._mission_loop(scope, ap, pub_status, pub_ready, event)
        finally:
            if gated:
                gate.__exit__(None, None, None)
            self.stop_evt.set()
            if self.faults is not None:
                self.faults.stop()
                log.info("link faults: %s", dict(self.faults.counts))
            log.warning("dropped at exit: zenoh %s (bus %s); mavlink %s", self.drops.as_dict(),
                        scope.drops.as_dict(), ap.counters.snapshot())
            self._sub_queue.put(None)
            if self._sub_thread is not None:
                self._sub_thread.join(timeout=5)
            try:
                ap.stop_spray()
            except Exception:  # noqa: BLE001 - best effort on the way out
                log.debug("stop_spray at exit failed", exc_info=True)
            ap.close()

    def _wait_tick(self, timeout_s: float):
        try:
            return self.ticks.get(timeout=timeout_s)
        except queue.Empty:
            return None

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
        ap.start_setpoint_stream(10.0)  # PX4: proof of life before OFFBOARD
        if tel.mode != ap.flavour.control_mode:
            if ap.flavour.preflight_kind == "offboard":
                time.sleep(1.2)
            ap.set_mode(ap.flavour.control_mode)
        self.rejoined = True
        text = f"vehicle {self.vid}: restarted mid-mission; rejoins the swarm ({why})"
        print(text, flush=True)
        log.warning("%s", text)
        event("warning", "rejoined", text)
        pub_ready.put(wire.encode(wire.Ready(vehicle_id=self.vid, t_s=0.0, stage="rejoined")))
        return self._mission_loop(scope, ap, pub_status, pub_ready, event, started=True)

    def _sensor_channels_near(self, xy: np.ndarray) -> set[int]:
        speed = min(self.m.vehicle_model.max_speed_mps, self.params.max_speed_mps)
        margin = max(6.0 * speed * self.period, 0.05 * self.params.r_s)
        d = np.hypot(*(self.sensor_xy - xy).T)
        return self._channels_within(d, self.params.r_s + margin)

    def _mission_loop(self, scope, ap, pub_status, pub_ready, event, started: bool = False) -> int:
        if started:  # rejoined: the mission is running (the clock's start went by long ago)
            if self.lockstep:
                ap.stop_setpoint_stream()
            return self._run_ticks(scope, ap, pub_status, event)
        # wait for the ground station to start the mission
        deadline = self._now() + self.opts.start_timeout_s
        while True:
            self._check_stop()
            tick = self._wait_tick(min(0.5, max(0.1, deadline - self._now())))
            if self.stop_evt.is_set():
                self._check_stop()
                return self._end(ap, event, "abort")
            if tick is None:
                if self._now() < deadline:
                    continue
                raise TimeoutError(f"vehicle {self.vid}: mission never started")
            if tick.phase == "start":
                break
        if self.lockstep:
            # every tick sends its stamped setpoint; in real time the keep-alive stream goes on,
            # so a ground-station stall shorter than the link failsafe does not drop PX4 out
            # of OFFBOARD (nothing would switch it back)
            ap.stop_setpoint_stream()
            # the mock's stamps restart at mission time 0: wait until telemetry shows it, so a
            # stale wall-clock stamp can never satisfy a later tick's wait
            t_end = self._now() + self.opts.wait_timeout_s
            while self._now() < t_end:
                ms = ap.telemetry().position_time_boot_ms
                if ms is not None and ms < 1000 * self.period:
                    break
                time.sleep(0.005)
            set_position_rate(ap, LOCKSTEP_POSITION_HZ)
        return self._run_ticks(scope, ap, pub_status, event)

    def _run_ticks(self, scope, ap, pub_status, event) -> int:
        self.last_clock_rx_s = self._ticks_from_s = self._now()
        if self.faults is not None:
            self.faults.start()
        while not self.stop_evt.is_set():
            self._check_stop()  # Ctrl-C / SIGTERM, at a safe point
            tick = self._wait_tick(min(0.1, self.spray_lease_s / 4))  # short: the watchdogs run while starved
            self._check_lease(ap)
            if tick is None and self.lockstep and self._last_sent is not None:
                # a UDP datagram can be lost under load: re-send the stamped setpoint. The mock
                # steps once per stamp, so a duplicate of one it already used changes nothing.
                rate, xy, t_ms, sent_at = self._last_sent
                if self._now() - sent_at > 0.5:
                    silent_s = self._now() - self.last_clock_rx_s
                    log.log(logging.WARNING if 5.0 < silent_s < 5.6 else logging.DEBUG,
                            "no clock tick for %.1f s after the setpoint stamped %d ms: re-sending it", silent_s, t_ms)
                    rate = self._send_tick(ap, rate, xy, t_ms)
                    self._last_sent = (rate, xy, t_ms, self._now())
            if tick is not None:  # (last_clock_rx_s: stamped on its arrival, by _on_clock)
                if tick.phase == "end":
                    break
                if not self.lockstep or self.rejoined:  # real time: late data is late, run only the newest
                    # tick (and a rejoined agent catches up with the mission's lockstep the same way)
                    while tick.phase == "sense":
                        try:
                            newer = self.ticks.get_nowait()
                        except queue.Empty:
                            break
                        if newer is None or newer.phase != "sense":
                            self.ticks.put(newer)
                            break
                        tick = newer
            fs = self._check_failsafe(ap)
            if fs.kind:
                self._enter_failsafe(ap, fs, event)
                if fs.action == "rtl" and fs.kind in ("abort", "link_lost"):
                    return self._end(ap, event, fs.kind)
            elif self.failsafe_active == ("link_lost", "hold"):
                self._resume(ap, event)
            if tick is not None and tick.phase == "sense":
                self._silent = set(tick.silent)
                self._tick(scope, ap, tick.tick, tick.t_s, pub_status)
        self._check_stop()
        if self.stop_evt.is_set() and self.abort_reason:
            self._enter_failsafe(ap, Failsafe("abort", "rtl", self.abort_reason), event)
            return self._end(ap, event, "abort")
        return self._end(ap, event, "end")

    def _check_failsafe(self, ap) -> Failsafe:
        now = self._now()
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
            battery_pct=ap.telemetry().battery_pct,
            battery_low_pct=self.m.run.battery_low_pct,
            tank_left=self.tank_left(),
            aborted=self.abort_reason,
            spray_refused=self.spray_refused,
        )

    def _enter_failsafe(self, ap, fs: Failsafe, event) -> None:
        """Stop spraying (always first), then hold or return to launch; once per escalation."""
        key = (fs.kind, fs.action)
        if key == self.failsafe_active:
            return
        self.failsafe_active = key
        self.failsafe_kind = fs.kind
        if key == ("link_lost", "hold"):
            self._held_since = self._now()
        log.warning("failsafe %s: %s → stop spraying, %s", fs.kind, fs.reason, fs.action, extra={"vehicle": self.vid})
        spray = "spray stopped"

        def stop_spray():
            self._pump_off(ap)

        for step in (stop_spray, ap.hold if fs.action == "hold" else ap.rtl):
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

    def _check_lease(self, ap) -> None:
        """Real time: stop the pump when its command is older than the spray lease (the next
        tick is late: a loaded ground station or a link that is about to fail)."""
        if self.lockstep or self._rt_rate <= 0.0 or self._now() - self._rt_cmd_at <= self.spray_lease_s:
            return
        age_s = self._now() - self._rt_cmd_at
        try:
            self._pump_off(ap)
        except CommandFailed as e:
            self._on_spray_refused(e)
            return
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
        xy = tuple(np.asarray(ap.telemetry().position_xy_m, float))
        try:
            # PX4 takes OFFBOARD back only with setpoints arriving: the keep-alive stream runs in
            # real time; in lockstep this one (the hold position) is the newest it has seen
            ap.send_setpoint(xy, self.alt_m)
            self._retry_control_mode(ap)
        except Exception as e:  # noqa: BLE001 - stay in the hold; the next pass tries again
            log.error("link back, but %s refused: %s; holding", ap.flavour.control_mode, e)
            return
        self.failsafe_active, self.failsafe_kind, self._held_since = None, "", None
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

    def _publish_state(self, ap, k: int, t: float, timeout_s: float | None = None, later=None):
        """Own position at tick ``k`` from telemetry, published as ``UavState`` (appended to
        ``later`` instead when given). Returns the telemetry, or None without a position yet."""
        if self.lockstep:
            tel = ap.wait_telemetry_after(int(round(t * 1000)), timeout_s or self.opts.wait_timeout_s)
        else:
            tel = ap.telemetry()
        if tel.position_xy_m is None:
            return None
        xy = tel.position_xy_m
        vel = tel.velocity_xy_mps or (0.0, 0.0)
        if not np.all(np.isfinite([*xy, *vel, tel.alt_m or 0.0])):  # a corrupt report: not this tick's state
            n = self.drops.add("BadTelemetry")
            log.log(logging.WARNING if n == 1 else logging.DEBUG, "tick %d: non-finite telemetry %s %s %s ignored "
                    "(BadTelemetry #%d)", k, xy, vel, tel.alt_m, n)
            return None
        st = wire.UavState(vehicle_id=self.vid, tick=k, t_s=t, east_m=float(xy[0]), north_m=float(xy[1]),
                           alt_m=float(tel.alt_m or 0.0), vel_east_mps=float(vel[0]), vel_north_mps=float(vel[1]))
        if later is None:
            self.links.put("state", xy, st)
        else:
            later.append(self.links.encode_for("state", xy, st))
        self._state_sent = (k, tel)
        return tel

    def _tick(self, scope, ap, k, t, pub_status):
        self.mission_t = t
        self._tick_no = k
        if self._journal_resume is not None:
            self._resume_spray_total(k, t)
            self._last_cmd = None
        if not self.lockstep:
            self._accrue()  # what the pump delivered since the last command, in this clock's time
        elif self._last_cmd is not None and k > self._last_cmd[1] + 1:
            # ticks this agent did not run (it skipped stale ones): the pump kept its last rate
            self.sprayed += self._last_cmd[0] * self.period * (k - self._last_cmd[1] - 1)
        perf = [time.perf_counter()]
        t_ms = int(round(t * 1000))
        # lockstep: every message goes out at once, the others wait for it. Real time: the
        # neighbours use whatever is fresh, so state and cell go out after the setpoint and
        # keep the sensor-to-setpoint path short
        later = None if self.lockstep else []
        if self._state_sent is not None and self._state_sent[0] == k:
            tel = self._state_sent[1]  # published as soon as the step ended (lockstep)
        else:
            tel = self._publish_state(ap, k, t, later=later)
        if tel is None:
            return
        xy = np.array(tel.position_xy_m, float)
        vel = np.array(tel.velocity_xy_mps or (0.0, 0.0), float)
        perf.append(time.perf_counter())
        if self.lockstep:
            others = self.links.candidates(self._prev_xy, self.know.neighbour_snapshot("state")[0], k, self.start_xy)
            missing = self.know.wait_for("state", others, k, self.opts.wait_timeout_s)
            if missing:
                log.warning("tick %d: no state from %s; continuing without them", k, sorted(missing))
        perf.append(time.perf_counter())
        now = self._now()
        max_age = self.m.sensors.max_age_s
        latest, rx_s = self.know.neighbour_snapshot("state")
        states = {v: s for v, s in latest.items() if (s.tick == k if self.lockstep else now - rx_s[v] <= max_age)}
        other_xy = {v: np.array([s.east_m, s.north_m]) for v, s in states.items()}
        if self.lockstep:
            near = np.flatnonzero(np.hypot(*(self.sensor_xy - xy).T) <= self.params.r_s * (1 + 1e-9) + 1e-12)
            with self._sub_lock:
                ready = {ch for ch, tk in self._declared_tick.items() if tk <= k - 2}
            established = {int(i) for i in near if int(self.channel_of[i]) in ready}
            late = [int(i) for i in near if i not in established]
            if late:
                log.warning("tick %d: sensors %s in range were not subscribed in time", k, late)
            expect = np.array([i for i in near if i not in self._silent and i in established], dtype=np.int64)
            missing = self.know.wait_readings(expect, k, self.opts.wait_timeout_s)
            if missing.size:
                log.warning("tick %d: no reading from sensors %s; continuing without them", k, missing.tolist())
        values = self.know.sensor_snapshot(k if self.lockstep else None, t, max_age)
        if log.isEnabledFor(logging.DEBUG):
            near = np.hypot(*(self.sensor_xy - xy).T) <= self.params.r_s
            log.debug("tick %d: %d of %d sensors in range have a reading (subscribed %d)", k,
                      int(np.isfinite(values[near]).sum()), int(near.sum()), len(self.subscribed()))
        cellres = self.brain.cell(xy, other_xy, values)
        row = cellres.stats_row
        led = {}
        if self.ledger is not None:  # what goes out: the ledger with this UAV's own entry current
            sent = ledger_publish(*self.ledger, self.brain.index[self.vid], k, self.sprayed)
            led = {"ledger_ticks": tuple(int(x) for x in sent[0]), "ledger_totals": tuple(float(x) for x in sent[1])}
        cell_msg = wire.UavCell(vehicle_id=self.vid, tick=k, t_s=t, p_total=float(row.p_total[0]),
                                centroid_east_m=float(row.centroid[0, 0]), centroid_north_m=float(row.centroid[0, 1]),
                                mean_concentration=float(row.mean_rho[0]), in_area=bool(row.p_total[0] > self.params.k_a),
                                sprayed_total=float(self.sprayed), **led)
        if later is None:
            self.links.put("cell", xy, cell_msg)
        else:
            later.append(self.links.encode_for("cell", xy, cell_msg))
        perf.append(time.perf_counter())
        if self.lockstep and cellres.neighbours:
            missing = self.know.wait_for("cell", set(cellres.neighbours), k, self.opts.wait_timeout_s)
            if missing:
                log.warning("tick %d: no cell from %s; continuing without them", k, sorted(missing))
        latest, rx_s = self.know.neighbour_snapshot("cell")
        cells = {v: c for v, c in latest.items() if (c.tick == k if self.lockstep else now - rx_s[v] <= max_age)}
        perf.append(time.perf_counter())
        bound = None
        if self.ledger is not None:  # merge what the neighbours the plan uses passed on
            n = len(self.ledger[0])
            rows = [(cells[v].ledger_ticks, cells[v].ledger_totals) for v in cellres.neighbours
                    if v in states and v in cells and len(cells[v].ledger_ticks) == n]
            self.ledger = ledger_merge(*sent, rows)
            bound = swarm_bound(*self.ledger, k, self.ledger_per_tick)
        plan = self.brain.plan(xy, vel, cellres, self.sprayed, states, cells, swarm_sprayed=bound)
        for v in [v for v in self._lost_at if v not in self._lost_reported]:
            self._lost_reported.add(v)  # the measurement of how fast the swarm drops a dead agent
            log.warning("tick %d: plans without vehicle %d (its agent is gone; %.3f s after the liveliness "
                        "token went; wall %.6f)", k, v, time.time() - self._lost_at[v], time.time())
        rate = 0.0 if self.failsafe_kind else plan.spray_rate
        setpoint, clipped = fence(xy if self.failsafe_kind else plan.setpoint, self.m)
        if clipped:
            self.fence_clips += 1
            log.warning("tick %d: setpoint %s outside the geofence, clipped", k, plan.setpoint.tolist())
        spray = linkmodel.roundtrip_spray(rate, self.veh.flavour, self.m.spray, self.pump_max)
        if self.lockstep:
            self._ensure_subscribed(scope, xy)  # before the setpoint lets the next tick start
        perf.append(time.perf_counter())
        xy_sp = (float(setpoint[0]), float(setpoint[1]))
        if self._send_tick(ap, rate, xy_sp, t_ms) != rate:
            rate, spray = 0.0, linkmodel.roundtrip_spray(0.0, self.veh.flavour, self.m.spray, self.pump_max)
        self._last_sent = (rate, xy_sp, t_ms, self._now())
        perf.append(time.perf_counter())
        if self.lockstep:
            self.sprayed += spray * self.period  # the mock steps one period on this command
        else:
            self._set_rt_rate(spray)
        self._last_cmd = (spray, k)
        if self.lockstep:
            # the mock steps on this setpoint: publish the next tick's state as soon as its
            # position arrives, so the state exchange overlaps the ground station's plume step
            try:
                # (bounded: a lost datagram is re-sent by the mission loop, and this waits again)
                self._publish_state(ap, k + 1, t + self.period, timeout_s=min(0.5, self.opts.wait_timeout_s))
            except AutopilotTimeout:
                log.debug("tick %d: no position for the next tick yet; its state goes out with it", k)
        self._write_journal(k, t, spray)  # after the next state: off the lockstep tick's critical path
        status = wire.UavStatus(vehicle_id=self.vid, tick=k, t_s=t, mode=tel.mode, armed=tel.armed,
                                battery_pct=_pct_or_nan(tel.battery_pct),
                                spray_rate=float(spray), tank_left=float(self.tank_left()),
                                setpoint_east_m=float(setpoint[0]), setpoint_north_m=float(setpoint[1]),
                                controller_mode=plan.mode, link_age_s=self.link_age_s(), failsafe=self.failsafe_kind)
        pub_status.put(wire.encode(status))
        for pub, payload in later or ():
            pub.put(payload)
        self._prev_xy = xy
        self.links.update(xy, k)
        self._update_sensor_subscriptions(scope, xy)
        if log.isEnabledFor(logging.DEBUG):
            log.debug("tick %d phases ms (telemetry+state, wait states, cell, wait cells, plan, spray+setpoint): %s",
                      k, " ".join(f"{(b - a) * 1e3:.1f}" for a, b in zip(perf, perf[1:])))

    def _write_journal(self, k: int, t: float, rate: float) -> None:
        """The spray journal: this tick's cumulative spray and the rate the pump was left at."""
        path = self.opts.journal_path
        if not path:
            return
        tmp = f"{path}.tmp"
        try:
            with open(tmp, "w") as f:
                f.write(json.dumps({"vehicle_id": self.vid, "mission": self.name, "tick": k, "t_s": t,
                                    "sprayed": self.sprayed, "rate": rate, "period_s": self.period}))
            os.replace(tmp, path)
        except OSError as e:
            self._journal_errors = getattr(self, "_journal_errors", 0) + 1
            if self._journal_errors == 1:
                log.error("spray journal %s not written: %s", path, e)

    def read_journal(self) -> None:
        """The last life's journal, if this mission's: applied at the first tick (mission time
        is known then), see :meth:`_resume_spray_total`."""
        path = self.opts.journal_path
        if not path or not os.path.exists(path):
            return
        try:
            j = json.loads(open(path).read())
            if j.get("mission") == self.name and j.get("vehicle_id") == self.vid:
                self._journal_resume = (int(j["tick"]), float(j["t_s"]), float(j["sprayed"]), float(j["rate"]))
        except (OSError, ValueError, KeyError, TypeError) as e:
            log.error("spray journal %s unreadable (%s): counting the whole tank as spent", path, e)
            self._journal_resume = (0, 0.0, float(self.veh.tank_capacity) if np.isfinite(self.veh.tank_capacity)
                                    else 0.0, float(self.pump_max))

    def _resume_spray_total(self, k: int, t: float) -> None:
        """After a restart, before this UAV publishes anything: what its pump has spent. From
        the journal, the last life's total plus the most the pump can have sprayed since (left
        at its last rate until now); else (``"ledger"``) the newest entry of this UAV in its
        neighbours' spray ledgers plus the ledger's per-tick bound since. Capped by the tank."""
        resume, self._journal_resume = self._journal_resume, None
        if resume == "ledger":
            cells, _rx = self.know.neighbour_snapshot("cell")
            me, n = self.brain.index[self.vid], len(self.m.vehicles)
            entries = [(c.ledger_ticks[me], c.ledger_totals[me]) for c in cells.values() if len(c.ledger_ticks) == n]
            t_j, sprayed = max(entries) if entries else (0, 0.0)
            since = self.ledger_per_tick * max(0, k - t_j)
            how = f"the neighbours' ledgers (tick {t_j})"
        else:
            _k, t_j, sprayed, rate = resume
            since = rate * max(0.0, t - (t_j + self.period))
            how = f"the journal (t = {t_j:.2f} s)"
        self.sprayed = min(sprayed + since, self.veh.tank_capacity)
        if self.ledger is not None:  # this UAV's own entry is the first thing its ledger knows
            me = self.brain.index[self.vid]
            self.ledger[0][me], self.ledger[1][me] = k, self.sprayed
        log.warning("restarted: %.4f units sprayed before, from %s, and at most %.4f since: counting %.4f",
                    sprayed, how, since, self.sprayed)

    def link_age_s(self) -> float:
        """Seconds since the last Zenoh message from anyone (inf before the first)."""
        last = self.know.last_rx_s
        return max(0.0, self._now() - last) if np.isfinite(last) else float("inf")

    def _end(self, ap, event, why: str) -> int:
        spray = "spray stopped"
        try:
            self._pump_off(ap)
        except CommandFailed as e:  # still land or return to launch
            self._on_spray_refused(e)
            spray = "spray stop REFUSED"
        if self.failsafe_active and self.failsafe_active[1] == "rtl":
            want = ap.flavour.rtl_mode  # already returning to launch
        elif self.m.run.end_action == "rtl" or why != "end":
            ap.rtl()
            want = ap.flavour.rtl_mode
        else:
            ap.land()
            want = ap.flavour.land_mode
        deadline = self._now() + 3.0  # see the autopilot's heartbeat confirm the mode
        while ap.telemetry().mode != want and self._now() < deadline:
            time.sleep(0.05)
        if ap.telemetry().mode != want:
            log.warning("autopilot still reports %s, expected %s", ap.telemetry().mode, want)
        self._check_pump(ap)
        p = self.pump
        pump = (f"pump output confirmed in {p.confirmed} reports, off the command in {p.mismatched}"
                + (f" (worst {p.worst_error_us:.0f} µs)" if p.mismatched else "")
                if p.confirmed or p.mismatched else "pump output never reported")
        event("info" if why == "end" and not self.spray_refused else "warning", "mission_end",
              f"vehicle {self.vid}: {why}{': ' + self.abort_reason if self.abort_reason else ''}; {spray}; {pump}")
        return 0
