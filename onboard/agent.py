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
neighbours it hears is :class:`onboard.neighbours.NeighbourLinks`' business. The mission
loop and the tick are generators of :mod:`onboard.steps` (they yield what they wait for): a
lone agent's thread runs them blocking, an agent host's loop runs every hosted agent's on
one thread.

The :class:`Agent` is one object built from mixins, one module a concern, all sharing the
state made in ``Agent.__init__``; this module holds that state, the mission loop and the tick:
- :mod:`onboard.agent_startup`: fetching the mission, start-up, pre-flight, take-off, a rejoin;
- :mod:`onboard.agent_rx`: the Zenoh handlers and the sensor subscriptions;
- :mod:`onboard.agent_safety`: failsafes, link-loss hold and resume, the spray lease, the pump,
  the mission's end;
- :mod:`onboard.agent_journal`: the spray journal and the spray total after a restart.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
from dataclasses import dataclass, replace

import numpy as np

from sprayswarm import layout, linkmodel, wire
from sprayswarm.clock import stack_time
from sprayswarm.config import Mission
from sprayswarm.process import check_stop, flying
from sprayswarm.zenoh_conf import client_config, open_session

from .agent_journal import AgentJournal
from .agent_rx import AgentReceive
from .agent_safety import AgentSafety
from .agent_startup import AgentStartup, fetch_mission
from .brain import Brain, Knowledge, NeighbourWait, ReadingsWait
from .bus import AgentBus, SharedSession
from .logtag import agent_label
from .control import ControlParams
from .control.ledger import ledger_merge, ledger_publish, mission_per_tick_bound, swarm_bound
from .neighbours import NeighbourLinks
from .autopilot.base import AutopilotTimeout
from .preflight import Failsafe, fence
from .pump_check import PumpCheck
from .steps import YIELD, Call, HostLoop, Inbox, Sleep, TickWait, run_blocking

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
    """Where the agent keeps its cumulative spray (a line appended every tick); read back when the
    agent restarts mid-mission, so a rebooted companion computer knows what its pump spent."""
    link_faults: object | None = None
    """Seeded Zenoh receive faults (:class:`onboard.linkfaults.SampleFaults`), for tests and benchmarks."""
    lease_ms: int | None = None
    """The Zenoh lease of the sessions the agent opens itself (``run.zenoh_lease_s``; None: Zenoh's)."""


LOCKSTEP_WAKE_S = 0.25
"""Lockstep: the longest a mission loop waits for a tick before its watchdogs run (s)."""

DEADMAN_S = 3.0
"""Real time: the keep-alive traffic to the autopilot stops when the mission loop has not
passed for this long (wall seconds; :meth:`~onboard.autopilot.base.AutopilotLink.alive_for`).
A pass comes at least every 0.1 s; a failsafe's commands, the longest step, renew it first."""


def _pct_or_nan(pct) -> float:
    """A battery percentage for the wire: NaN (unknown) unless the autopilot reported 0..100."""
    return float(pct) if pct is not None and 0.0 <= pct <= 100.0 else float("nan")


class Agent(AgentStartup, AgentReceive, AgentSafety, AgentJournal):
    def __init__(self, mission: Mission, vehicle_id: int, opts: AgentOptions, autopilot=None):
        self.m = mission
        self.speedup = mission.speedup
        self.lockstep = mission.run.clock == "lockstep"
        self._now = stack_time(1.0 if self.lockstep else self.speedup)
        """The agent's own timers (link watchdog, re-sends, deadlines). Real time: the stack's
        seconds, wall seconds × ``run.speedup`` (SITL at N× real time). Lockstep: wall seconds.
        There ``run.speedup`` speeds up only the autopilots' seconds around the mission (the
        take-off's streams and waits take it as an argument); the mission's clock is the ground
        station's, which waits for the slowest process in wall time, so a stall of a few wall
        seconds must not count as five times as long a lost link."""
        self.vid = vehicle_id
        self.veh = mission.vehicle(vehicle_id)
        self.opts = opts
        self.name = mission.name
        self.period = mission.control.period_s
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
        self.lease_stops = 0  # real time: spray stops of the lease acknowledged ...
        self.lease_stops_sent = 0  # ... and sent
        self._lease_stop_sent = False  # real time: a lease's spray stop awaits its ACK
        self.brain = Brain(mission, vehicle_id, self.sensor_xy, layout.sensor_area_m2(mission), self.params)
        self.know = Knowledge(len(self.sensor_xy))
        self.geo = layout.geo_frame(mission)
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
        self.ticks: "Inbox[wire.ClockTick]" = Inbox()
        self.host_loop: HostLoop | None = None
        """The agent host's loop that runs this agent's mission ticks (None: its own thread does)."""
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
        self._ensured_at: np.ndarray | None = None  # where the must-keep set was last worked out
        self._tick_no = -10  # subscriptions made before the mission count as long established
        self._newest_reading: tuple[int, float, float] = (-1, 0.0, 0.0)  # real time: (tick, t_s, arrival)
        self.ticks_from_readings = 0  # real time: ticks run on their readings, their ClockTick lost
        self.ticks_run = 0
        self._first_tick = 0  # the first mission tick this agent ran (later than 0: it joined mid-mission)
        self._silent: set[int] = set()
        self.mission_t = 0.0  # mission time of the last tick run
        self.last_clock_rx_s = self._now()
        self.failsafe_active: tuple[str, str] | None = None
        self._mode_off_since: float | None = None  # since when the autopilot reports another mode than ours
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
        self._others = frozenset(self.ids - {vehicle_id})
        self._lost_at: dict[int, float] = {}  # neighbour → wall time its liveliness token went
        self._alive_again: set[int] = set()  # lost neighbours whose token came back
        self._mission_over = False  # the ground station's end tick has come
        self._tick_gap_s = 0.0  # a running mean of the wall time between clock ticks
        self._journal_resume = None  # (tick, t_s, sprayed, rate) from the last life, until applied
        self.rejoined = False
        self._lost_reported: set[int] = set()
        self._last_cmd: tuple[float, int] | None = None  # (spray rate sent, tick) of the last tick run

    # ------------------------------------------------------------------ main
    def run(self, bus: AgentBus | None = None) -> int:
        """Fly the mission. ``bus``: this agent's view of its host's shared Zenoh session;
        without one, the agent opens a session of its own."""
        if bus is None:
            # two sessions: the data one, and a small one for the swarm's liveliness
            conf = lambda: client_config(self.opts.router, tls=self.opts.tls, lease_ms=self.opts.lease_ms)  # noqa: E731
            with open_session(conf()) as scope, open_session(conf()) as ctl:
                return self.run(SharedSession(scope, shared=False, ctl=ctl).view())
        try:
            return self._run(bus)
        finally:
            bus.close()  # its subscriptions and liveliness token go; the host's session stays
            self.close_journal()

    def interrupt(self) -> None:
        """Stop at the next safe point, as SIGTERM stops a lone agent (the host calls this)."""
        self._interrupted = True
        self.stop_evt.set()
        self.ticks.put(None)

    def _check_stop(self) -> None:
        check_stop()
        if self._interrupted:
            raise KeyboardInterrupt

    def _drive(self, steps):
        """Run ``steps`` (:mod:`onboard.steps`) on the host's loop, or blocking on this thread."""
        return self.host_loop.run(steps, agent_label(self.vid)) if self.host_loop is not None else run_blocking(steps)

    def _mission_loop(self, scope, ap, pub_status, pub_ready, event, started: bool = False) -> int:
        if started:  # rejoined: the mission is running (the clock's start went by long ago)
            if self.lockstep:
                ap.stop_setpoint_stream()
            return self._run_ticks(scope, ap, pub_status, event)
        if not self._drive(self._wait_start(ap)):
            return self._end(ap, event, "abort")
        return self._run_ticks(scope, ap, pub_status, event)

    def _wait_start(self, ap):
        """Wait for the ground station to start the mission, as steps: True once it has (and,
        in lockstep, the autopilot's stamps have restarted), False if the agent was stopped."""
        deadline = self._now() + self.opts.start_timeout_s
        while True:
            self._check_stop()
            tick = yield TickWait(self.ticks, min(0.5, max(0.1, deadline - self._now())))
            if self.stop_evt.is_set():
                self._check_stop()
                return False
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
            yield Call(ap.stop_setpoint_stream)  # (it waits for a send under way)
            # the mock's stamps restart at mission time 0: wait until telemetry shows it, so a
            # stale wall-clock stamp can never satisfy a later tick's wait
            t_end = self._now() + self.opts.wait_timeout_s
            while self._now() < t_end:
                ms = ap.telemetry().position_time_boot_ms
                if ms is not None and ms < 1000 * self.period:
                    break
                yield Sleep(0.005)
        return True

    def _run_ticks(self, scope, ap, pub_status, event) -> int:
        # in real time a lost ground station is now a lost link, for the failsafe to handle
        # (sprayswarm.process.watch_parent); a lockstep run without its clock is over
        with contextlib.nullcontext() if self.lockstep else flying():
            return self._end(ap, event, self._drive(self._fly_ticks(scope, ap, pub_status, event)))

    def _fly_ticks(self, scope, ap, pub_status, event):
        """The mission loop, as steps (:mod:`onboard.steps`): what it returns is why it ended."""
        self.last_clock_rx_s = self._ticks_from_s = self._now()
        if self.faults is not None:
            self.faults.start()
        while not self.stop_evt.is_set():
            self._check_stop()  # Ctrl-C / SIGTERM, at a safe point
            if not self.lockstep:  # a loop that hangs stops telling the autopilot it lives
                ap.alive_for(DEADMAN_S)
            # short: the watchdogs run while starved. Real time: four checks a spray lease. Lockstep
            # has no lease, and a swarm whose ticks take seconds (256 UAVs) would wake every agent
            # thirty times a tick for nothing: a quarter second is soon enough for a failsafe there
            tick = yield TickWait(self.ticks, LOCKSTEP_WAKE_S if self.lockstep else min(0.1, self.spray_lease_s / 4))
            if tick is None and not self.lockstep:
                tick = self._tick_from_readings()  # its ClockTick lost: the readings stand in for it
            if self._lease_over():
                yield Call(lambda: self._check_lease(ap))
            if tick is None and self.lockstep and self._last_sent is not None:
                # a UDP datagram can be lost under load: re-send the stamped setpoint. The mock
                # steps once per stamp, so a duplicate of one it already used changes nothing.
                rate, xy, t_ms, sent_at = self._last_sent
                # (a swarm whose ticks take seconds is slow, not losing datagrams: re-sending
                # every 0.5 s would only add to its load)
                if self._now() - sent_at > max(0.5, 2.0 * self._tick_gap_s):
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
                if (fs.kind, fs.action) != self.failsafe_active:  # (a mode change: on the agent's own thread)
                    yield Call(lambda: self._enter_failsafe(ap, fs, event))
                if fs.kind == "override" or (fs.action == "rtl" and fs.kind in ("abort", "link_lost")):
                    return fs.kind
            elif self.failsafe_active == ("link_lost", "hold"):
                yield Call(lambda: self._resume(ap, event))
            if tick is not None and tick.phase == "sense":
                if not self.lockstep and tick.tick <= self._tick_no:
                    continue  # real time: a tick run already (on its readings, its ClockTick late)
                self._silent = set(tick.silent)
                yield from self._tick(scope, ap, tick.tick, tick.t_s, pub_status)
        self._check_stop()
        if self.stop_evt.is_set() and self.abort_reason:
            yield Call(lambda: self._enter_failsafe(ap, Failsafe("abort", "rtl", self.abort_reason), event))
            return "abort"
        return "end"

    def _publish_state(self, ap, k: int, t: float, timeout_s: float | None = None, later=None):
        """Own position at tick ``k`` from telemetry, published as ``UavState`` (appended to
        ``later`` instead when given), as steps. Returns the telemetry, or None without a position yet."""
        if self.lockstep:
            tel = yield from ap.telemetry_after_steps(int(round(t * 1000)), timeout_s or self.opts.wait_timeout_s)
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
        """One mission tick, as steps (:mod:`onboard.steps`)."""
        self.mission_t = t
        self._tick_no = k
        self.ticks_run += 1
        if self.ticks_run == 1:
            self._first_tick = k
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
            tel = yield from self._publish_state(ap, k, t, later=later)
        if tel is None:
            return
        xy = np.array(tel.position_xy_m, float)
        vel = np.array(tel.velocity_xy_mps or (0.0, 0.0), float)
        perf.append(time.perf_counter())
        if self.lockstep:
            heard = self.know.neighbour_snapshot("state")[0]
            others = self.links.candidates(self._prev_xy, heard, k, self.start_xy)
            if k > 0 and k - self._first_tick < 2:
                # joined mid-mission (a restart): its subscriptions are moments old, and a state
                # put before the router knew of them never comes. Wait only for those heard at
                # the tick before, as for sensors subscribed less than two ticks ago (a restarted
                # host waited out the whole timeout, 20 s, for a neighbour's first state)
                others = {v for v in others if v in heard and heard[v].tick == k - 1}
            missing = yield NeighbourWait(self.know, "state", others, k, self.opts.wait_timeout_s)
            if missing:
                log.warning("tick %d: no state from %s; continuing without them", k, sorted(missing))
        perf.append(time.perf_counter())
        now = self._now()
        max_age = self.m.sensors.max_age_s
        latest, rx_s = self.know.neighbour_snapshot("state")
        states = {v: s for v, s in latest.items() if (s.tick == k if self.lockstep else now - rx_s[v] <= max_age)}
        other_xy = {v: (s.east_m, s.north_m) for v, s in states.items()}
        near = None
        if self.lockstep:
            near = self.brain.near_sensors(xy)  # (and the cell's, below)
            ready = np.zeros(self._n_channels, bool)
            with self._sub_lock:
                ready[[ch for ch, tk in self._declared_tick.items() if tk <= k - 2]] = True
            established = ready[self.channel_of[near]]
            if not established.all():
                log.warning("tick %d: sensors %s in range were not subscribed in time", k, near[~established].tolist())
            if self._silent:
                established &= ~np.isin(near, list(self._silent))
            expect = near[established].astype(np.int64, copy=False)
            missing = yield ReadingsWait(self.know, expect, k, self.opts.wait_timeout_s)
            if missing.size:
                log.warning("tick %d: no reading from sensors %s; continuing without them", k, missing.tolist())
        values = self.know.sensor_snapshot(k if self.lockstep else None, t, max_age)
        if log.isEnabledFor(logging.DEBUG):
            in_range = np.hypot(*(self.sensor_xy - xy).T) <= self.params.r_s
            log.debug("tick %d: %d of %d sensors in range have a reading (subscribed %d)", k,
                      int(np.isfinite(values[in_range]).sum()), int(in_range.sum()), len(self.subscribed()))
        cellres = self.brain.cell(xy, other_xy, values, near=near)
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
            missing = yield NeighbourWait(self.know, "cell", set(cellres.neighbours), k, self.opts.wait_timeout_s)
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
                yield from self._publish_state(ap, k + 1, t + self.period, timeout_s=min(0.5, self.opts.wait_timeout_s))
            except AutopilotTimeout:
                log.debug("tick %d: no position for the next tick yet; its state goes out with it", k)
        self._write_journal(k, t, spray)  # after the next state: off the lockstep tick's critical path
        status = wire.UavStatus(vehicle_id=self.vid, tick=k, t_s=t, mode=tel.mode, armed=tel.armed,
                                battery_pct=_pct_or_nan(tel.battery_pct),
                                spray_rate=float(spray), tank_left=float(self.tank_left()),
                                setpoint_east_m=float(setpoint[0]), setpoint_north_m=float(setpoint[1]),
                                controller_mode=plan.mode, link_age_s=self.link_age_s(), failsafe=self.failsafe_kind)
        pub_status.put(wire.encode(status))
        if later:  # real time: the host's other agents send their setpoints before this one goes on
            yield YIELD
        for pub, payload in later or ():
            pub.put(payload)
        self._prev_xy = xy
        self.links.update(xy, k)
        self._update_sensor_subscriptions(scope, xy)
        if log.isEnabledFor(logging.DEBUG):
            log.debug("tick %d phases ms (telemetry+state, wait states, cell, wait cells, plan, spray+setpoint): %s",
                      k, " ".join(f"{(b - a) * 1e3:.1f}" for a, b in zip(perf, perf[1:])))

    def link_age_s(self) -> float:
        """Seconds since the last Zenoh message from anyone (inf before the first)."""
        last = self.know.last_rx_s
        return max(0.0, self._now() - last) if np.isfinite(last) else float("inf")
