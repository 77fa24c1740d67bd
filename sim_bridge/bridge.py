"""Start one MockAutopilot per ``connection = "mock"`` vehicle of a mission, optionally
wired to Zenoh (truth publishing, lockstep start on the ground station's clock).

The Zenoh part lives only here, behind each mock's truth callback, so the mock
has no Zenoh dependency.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path

from sim_bridge import failsafe
from sim_bridge.mock import MockAutopilot, MockGroup, Truth
from sprayswarm.clock import stack_time
from sprayswarm.vehicle_ids import format_ids

log = logging.getLogger(__name__)

__all__ = ["Bridge", "BridgeError", "BridgeUnreachable"]


class BridgeUnreachable(ConnectionError):
    """The bridge's Zenoh router did not answer (``python -m sim_bridge`` exits 1)."""


class BridgeError(ValueError):
    """Bad bridge arguments (unknown vehicle id, no mock vehicle, ...)."""


class Bridge:
    """The mocks of one mission. ``clock`` overrides ``mission.run.clock``; ``vehicles``
    restricts to these ids; ``tlog_dir`` writes ``vehicle<id>.tlog`` files;
    ``zenoh_endpoint`` (e.g. ``tcp/127.0.0.1:7447``) opens a Zenoh client session."""

    def __init__(
        self,
        mission,
        *,
        clock: str | None = None,
        vehicles: list[int] | None = None,
        tlog_dir: str | Path | None = None,
        zenoh_endpoint: str | None = None,
        physics_rate_hz: float = 50.0,
        tls=None,
    ):
        self.tls = tls
        self.mission = mission
        self.clock = clock or mission.run.clock
        ids = [v.id for v in mission.vehicles if v.connection == "mock"]
        if vehicles is not None:
            unknown = sorted(set(vehicles) - set(ids))
            if unknown:
                raise BridgeError(f"--vehicles: no mock vehicle with id {format_ids(unknown)}; mock vehicles are "
                                  f"{format_ids(ids)}")
            ids = [i for i in ids if i in vehicles]
        if not ids:
            raise BridgeError("vehicles: no vehicle with connection = 'mock' to simulate")
        self.ids = ids
        self.tlog_dir = Path(tlog_dir) if tlog_dir else None
        self.zenoh_endpoint = zenoh_endpoint
        self.physics_rate_hz = physics_rate_hz
        self.mocks: dict[int, MockAutopilot] = {}
        self._session = None
        self._pubs: dict[int, object] = {}
        self._sub = None
        self._alive_sub = None
        self._ready_sub = None
        self._tokens: list = []  # liveliness, one a mock served (keys.uav_mock)
        self._swarm_tick: int | None = None  # lockstep: the last tick the ground station sensed
        self._lockstep_started = threading.Event()
        self._mission_ended = False  # the ground station's clock said "end": agents now land and leave
        self._group: MockGroup | None = None
        from sprayswarm.wire import DropCounter

        self.drops = DropCounter()

    # Zenoh --------------------------------------------------------------------------
    def _open_zenoh(self) -> None:
        import zenoh

        from sprayswarm import keys
        from sprayswarm.zenoh_conf import LOSSLESS, client_config, lease_ms, zerror_text

        try:
            self._session = zenoh.open(client_config([self.zenoh_endpoint], tls=self.tls,
                                                     lease_ms=lease_ms(self.mission.run.zenoh_lease_s)))
        except zenoh.ZError as err:  # no router answers: one line, without zenoh's Rust source location
            raise BridgeUnreachable(f"zenoh router {self.zenoh_endpoint}: {zerror_text(err)}") from None
        self._refuse_a_second_bridge()
        kw = LOSSLESS if self.clock == "lockstep" else {}  # the ground station waits for every truth
        for vid in self.ids:
            self._pubs[vid] = self._session.declare_publisher(keys.uav_truth(self.mission.name, vid), **kw)
        self._sub = self._session.declare_subscriber(keys.clock(self.mission.name), self._on_clock)
        # an agent that dies leaves its mock to its failsafe; in lockstep the mock then steps on
        # the ground station's clock (sim_bridge.failsafe)
        self._alive_sub = self._session.liveliness().declare_subscriber(
            keys.uav_all(self.mission.name, "alive"), self._on_alive, history=True)
        # a restarted agent says it rejoins: its mock stops stepping on the clock and waits for it
        self._ready_sub = self._session.declare_subscriber(keys.uav_all(self.mission.name, "ready"), self._on_ready)

    def _refuse_a_second_bridge(self) -> None:
        """:class:`BridgeError` if another bridge serves one of these mocks on the mission's
        router (its liveliness token held past the grace); else hold a token for each. Two
        bridges of one mock both streamed to its agent's port (UDP: nothing refuses the second),
        which then heard two autopilots of one system id, and the ground station two truths."""
        from sprayswarm import keys
        from sprayswarm.zenoh_conf import live_tokens, token_grace_s, tokens_still_held

        name = self.mission.name

        def ours() -> list[str]:
            return sorted(k for k in live_tokens(self._session, keys.uav_all(name, "mock"))
                          if keys.parse(k, name).id in self.ids)

        held = tokens_still_held(ours, token_grace_s(self.mission.run.zenoh_lease_s))
        if held:
            self._session.close()
            self._session = None
            vids = format_ids(keys.parse(k, name).id for k in held)
            raise BridgeError(f"vehicle {vids}: another sim_bridge serves this mock on the mission's router "
                              f"(liveliness token {held[0]}); refusing to start a second one")
        self._tokens = [self._session.liveliness().declare_token(keys.uav_mock(name, vid)) for vid in self.ids]

    def _on_clock(self, sample) -> None:
        from sprayswarm import wire

        tick = wire.decode_or_count(sample.payload.to_bytes(), self.drops, log, expected=wire.ClockTick,
                                    key=sample.key_expr)
        if tick is None:
            return
        if tick.phase == "sense" and self.clock == "lockstep" and self._lockstep_started.is_set():
            self._swarm_tick = tick.tick
            for m in list(self.mocks.values()):
                if m.orphaned:
                    failsafe.catch_up(m, tick.tick)
            return
        if tick.phase == "end":
            self._mission_ended = True
        if tick.phase in ("start", "end") and self.mission.link_faults.active:
            for m in self.mocks.values():  # the link faults run with the mission clock only
                m.faults.link(self.mission.link_faults, on=tick.phase == "start")
        if tick.phase != "start" or tick.mode != "lockstep" or self.clock != "lockstep":
            return
        if self._lockstep_started.is_set():
            return
        if tick.tick != 0:
            log.warning("bridge: joined at tick %d; lockstep starts only at tick 0", tick.tick)
            return
        self.begin_lockstep(tick.period_s)
        from sprayswarm import keys
        from sprayswarm.zenoh_conf import LOSSLESS

        for vid in self.ids:  # tell the ground station each mock now runs on mission time (it waits for it)
            self._session.put(keys.mock_ready(self.mission.name, vid),
                              wire.encode(wire.Ready(vehicle_id=vid, t_s=0.0, stage="lockstep")), **LOSSLESS)

    def _on_alive(self, sample) -> None:
        import zenoh

        from sprayswarm import keys

        if sample.kind != zenoh.SampleKind.DELETE:
            return
        try:
            info = keys.parse(str(sample.key_expr))
        except ValueError:
            return
        mock = self.mocks.get(info.id) if info.kind == "uav_alive" else None
        if mock is not None:
            failsafe.orphan(mock, self._swarm_tick if self.clock == "lockstep" else None, after_end=self._mission_ended)

    def _on_ready(self, sample) -> None:
        from sprayswarm import wire

        msg = wire.decode_or_count(sample.payload.to_bytes(), self.drops, log, expected=wire.Ready, key=sample.key_expr)
        mock = self.mocks.get(msg.vehicle_id) if msg is not None and msg.stage == "rejoined" else None
        if mock is not None and str(sample.key_expr).split("/")[3:4] == [str(msg.vehicle_id)]:
            with mock._lock:
                failsafe.adopt(mock)

    def _publish_truth(self, t: Truth) -> None:
        from sprayswarm import wire

        msg = wire.VehicleTruth(
            vehicle_id=t.vehicle_id, tick=t.tick, t_s=t.t_s, east_m=t.east_m, north_m=t.north_m, alt_m=t.alt_m,
            vel_east_mps=t.vel_e, vel_north_mps=t.vel_n, spray_rate=t.spray_rate, tank_left=t.tank_left,
            sprayed_total=t.sprayed_total,
        )
        pub = self._pubs.get(t.vehicle_id)
        if pub is not None:
            pub.put(wire.encode(msg))

    def agents_heard_within(self, seconds: float) -> bool:
        """Whether some mock had its agent's (GCS) heartbeat in the last ``seconds``."""
        for m in self.mocks.values():
            last = m.last_gcs_heartbeat
            if last is not None and m.uptime_s() - last < seconds:
                return True
        return False

    # Lifecycle ------------------------------------------------------------------------
    def begin_lockstep(self, period_s: float) -> None:
        """Switch every mock to mission time t=0 (see ``MockAutopilot.begin_lockstep``)."""
        self._lockstep_started.set()
        for m in self.mocks.values():
            m.begin_lockstep(period_s)

    def start(self) -> "Bridge":
        if self.tlog_dir is not None:
            self.tlog_dir.mkdir(parents=True, exist_ok=True)
        if self.zenoh_endpoint:
            self._open_zenoh()
        try:
            # lockstep: the horizontal physics steps on stamped setpoints; the wall-time loop
            # only climbs, lands and streams, so it need not run fast (64 mocks share a core)
            rate = min(self.physics_rate_hz, 10.0) if self.clock == "lockstep" else self.physics_rate_hz
            for vid in self.ids:
                # SITL-style speed-up: the mock's seconds (physics, failsafe timers, streams) run
                # speedup times faster than the wall clock, as the autopilot's do in SITL
                kw = dict(clock=self.clock, physics_rate_hz=rate, now=stack_time(self.mission.speedup))
                if self.tlog_dir is not None:
                    kw["tlog_path"] = self.tlog_dir / f"vehicle{vid}.tlog"
                if self._session is not None:
                    kw["truth_callback"] = self._publish_truth
                if self.mission.link_faults.active:
                    from sim_bridge.faults import Faults

                    kw["faults"] = Faults(seed=self.mission.run.seed * 1000 + vid)
                self.mocks[vid] = MockAutopilot.from_mission(self.mission, vid, **kw)
            # every mock on one receive and one timer thread (not two threads each)
            self._group = MockGroup(list(self.mocks.values()), rate).start()
        except Exception:
            self.stop()
            raise
        return self

    def describe(self) -> list[str]:
        """One line per mock: ``vehicle 1 (px4, sysid 1): udpin://127.0.0.1:14541``."""
        return [f"vehicle {vid} ({m.flavour.name}, sysid {m.sysid}): {m.url}" for vid, m in self.mocks.items()]

    def counts(self) -> dict:
        """What every mock dropped or refused (its counters) and the Zenoh payloads dropped."""
        return {"zenoh_dropped": self.drops.as_dict(),
                **{f"mock{vid}": {k: v for k, v in sorted(m.counters.items())
                                  if not k.startswith("cmd_") and k not in ("sent", "received")}
                   for vid, m in self.mocks.items()}}

    def stop(self) -> None:
        if self.mocks:
            # (one line either way, naming only what counted something; a warning only when
            # something was dropped, refused or repeated)
            counts = {k: v for k, v in self.counts().items() if v}
            log.log(logging.WARNING if counts else logging.INFO, "bridge counters at exit: %s", counts or "none")
        if self._group is not None:
            self._group.stop()  # stops its mocks
            self._group = None
        for m in self.mocks.values():
            m.stop()
        self.mocks.clear()
        for sub in (self._sub, self._alive_sub, self._ready_sub):
            if sub is not None:
                sub.undeclare()
        self._sub = self._alive_sub = self._ready_sub = None
        for token in self._tokens:
            token.undeclare()
        self._tokens = []
        for p in self._pubs.values():
            p.undeclare()
        self._pubs.clear()
        if self._session is not None:
            self._session.close()
            self._session = None

    def __enter__(self) -> "Bridge":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
