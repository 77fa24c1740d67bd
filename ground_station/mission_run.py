"""``run``: the distributed mission in software (or with real vehicles).

The ground-station process hosts the Zenoh router (a router-mode session), the
plume simulator and the mission-config queryable. It starts the mock autopilots
(``python -m sim_bridge``) and the agents (``python -m onboard``: one process per UAV, or
agent hosts of several, ``run.agent_hosts``), and supervises them: a child that crashes is
reported: an agent process (one agent or a host of several) that dies is the loss of each
vehicle it held (:func:`vehicles_lost` → :meth:`LostVehicles.lose`) and the mission flies
on without them; any other child that dies ends the run cleanly.

Lockstep tick ``k`` (deterministic; mirrors ``simulate``):
  publish every sensor reading of ρ(t_k), then ``ClockTick(k, "sense")``;
  the agents exchange states/cells and send MAVLink spray commands and setpoints
  stamped t_k; each mock steps once and publishes ``VehicleTruth`` at t_{k+1};
  once every truth is in, the plume advances to t_{k+1} with the sinks at the
  true positions and actual spray rates.
"""

from __future__ import annotations

import contextlib
import logging
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from onboard.host import host_groups
from sprayswarm import keys, layout, wire
from sprayswarm.config import Mission, mission_to_toml
from sprayswarm.vehicle_ids import format_ids
from sprayswarm.process import check_stop, deferred_interrupts
from sprayswarm.zenoh_conf import ZENOH_LEASE_S, SessionScope, dial_endpoints, lease_ms, router_config, zerror_text

from .live import LiveOutputs
from .lost import LostVehicles
from .simulate import PlumeTracker, SimResult, TickRecord
from .supervisor import ChildFailed, RunFailed, Supervisor

log = logging.getLogger(__name__)

__all__ = ["RunOptions", "run_mission", "RunFailed", "with_free_ports"]


MOCKS_PER_BRIDGE = 64
"""Mock autopilots per ``sim_bridge`` process (up to 64 vehicles: one bridge, as before)."""
CHECKLISTS_IN_FULL = 8
"""Up to this many vehicles, ``run`` prints every vehicle's pre-flight checklist as it comes.
In a larger swarm a mock vehicle's checklist that passes is folded into one line (a 64-UAV run
would print 448 lines of them, seven a vehicle); a real vehicle's, and any checklist with a failed item, is printed
in full whatever the swarm's size. Each agent's log and the run's events keep every one."""


@dataclass
class RunOptions:
    out: Path
    quiet: bool = False
    tick_timeout_s: float = 30.0
    start_timeout_s: float = 120.0
    progress: object = None
    extra_agent_args: list[str] = field(default_factory=list)
    security_dir: Path | None = None
    """A bundle from ``python -m ground_station keys``: mTLS router with the ACL, signed MAVLink."""
    dashboard_port: int | None = None
    """Serve the live dashboard on this port during the run (0 = any free port)."""
    arm: bool = False
    """The operator's confirmation that real autopilots may arm."""
    insecure: bool = False
    """Fly real vehicles without a security bundle (refused otherwise)."""
    on_dashboard: object = None
    external: tuple[int, ...] = ()
    """Vehicles whose agents and mock autopilots run elsewhere (agent hosts on other
    machines, started by the operator): ``run`` starts nothing for them and waits for them."""
    warm: object = None
    """A :class:`~ground_station.warm.WarmPool` of children started before this run knew their
    arguments (``run`` makes one first of all); None: every child starts cold."""
    on_connected: object = None
    """Called once every agent has connected to its autopilot, before the take-off: ``run``
    lets its figure renderers import matplotlib then (:class:`~.figure_worker.FigureWorker`)."""
    on_ticks_done: object = None
    """Called with the run's :class:`SimResult` as soon as its last tick has run and the end
    has gone out, before the vehicles land and the agents exit (its ``extra`` comes later):
    ``run`` hands the figures their data here, so they are drawn during the landing."""


def with_free_ports(m: Mission) -> Mission:
    """The same mission on free loopback ports (router and every mock), for tests.

    Every socket stays bound until all ports are chosen, so no two vehicles get the same one."""
    import random
    import socket

    held = []
    rnd = random.SystemRandom()
    try:
        def grab(kind) -> int:
            # below the kernel's ephemeral range, so no socket bound to port 0 (a mock's own
            # sending socket, say) can take a port meant for an agent
            for _ in range(200):
                sock = socket.socket(socket.AF_INET, kind)
                try:
                    sock.bind(("127.0.0.1", rnd.randrange(20000, 32000)))
                except OSError:
                    sock.close()
                    continue
                held.append(sock)
                return sock.getsockname()[1]
            raise RunFailed("no free loopback port in 20000-32000")

        vehicles = [v.model_copy(update={"mavlink_port": grab(socket.SOCK_DGRAM)}) if v.connection == "mock" else v
                    for v in m.vehicles]
        run = m.run.model_copy(update={"router_listen": [f"tcp/127.0.0.1:{grab(socket.SOCK_STREAM)}"]})
    finally:
        for sock in held:
            sock.close()
    return m.model_copy(update={"vehicles": vehicles, "run": run})


from .run_inbox import TrafficLog, _Inbox  # noqa: E402
from .run_timing import _cpu_s, run_timing, timing_line  # noqa: E402,F401


def _mission_router(listen, tls, acl, lease_s: float):
    """The ground station's router session (a context manager that closes it), with the
    mission's Zenoh lease. Raises :class:`RunFailed` in one line when it cannot listen, say on a
    port another run holds."""
    try:
        return contextlib.closing(SessionScope(zenoh.open(router_config(listen, tls=tls, acl=acl,
                                                                        lease_ms=lease_ms(lease_s)))))
    except zenoh.ZError as err:
        raise RunFailed(f"cannot open the mission router on {', '.join(listen)}: {zerror_text(err)} (another "
                        "run on these ports? `run --auto-ports` picks free ones)") from None


def check_external(m: Mission, external) -> None:
    """Raise :class:`RunFailed` unless every ``--external`` vehicle is one of ``m``'s."""
    unknown = sorted(set(external) - {v.id for v in m.vehicles})
    if unknown:  # (it would be ignored, and the run would wait for nothing or start what runs elsewhere)
        which = f"vehicles {format_ids(unknown)} are" if len(unknown) > 1 else f"vehicle {unknown[0]} is"
        raise RunFailed(f"--external: {which} not in mission {m.name!r} "
                        f"(its vehicles: {format_ids([v.id for v in m.vehicles])})")


def _above_the_bar(text: str) -> None:
    """``text`` on stderr, above the run's progress bar (which is drawn from the start, so a
    plain write would begin on the bar's line)."""
    try:
        from tqdm import tqdm
    except ImportError:  # (a base install: no bar either)
        sys.stderr.write(text + "\n")
    else:
        tqdm.write(text, file=sys.stderr)
    sys.stderr.flush()


def run_mission(m: Mission, opts: RunOptions) -> SimResult:
    """Fly ``m`` with the distributed stack. ``result.extra["timing_s"]`` holds where the
    wall time went (:func:`timing_line` prints it as ``run`` shows a user)."""
    marks = {"call": time.monotonic()}
    check_external(m, opts.external)
    out = Path(opts.out)
    real = [v for v in m.vehicles if v.connection != "mock"]
    if real and not opts.arm:
        raise RunFailed(f"vehicles {[v.id for v in real]} are real autopilots "
                        f"({', '.join(v.connection for v in real)}): pass --arm to confirm arming")
    if real and opts.security_dir is None and not opts.insecure:
        raise RunFailed(f"vehicles {[v.id for v in real]} are real autopilots: refusing to fly them without a "
                        "security bundle (--security DIR); pass --insecure to fly without one")
    bundle = None
    listen = list(m.run.router_listen)
    router_tls = acl = None
    if opts.security_dir is not None:
        from sprayswarm.security import load_bundle, tls_endpoints

        bundle = load_bundle(opts.security_dir)
        listen = tls_endpoints(listen)
        router_tls, acl = bundle.router_tls(), bundle.acl(m.name)
        # every vehicle signs MAVLink with its own key (mocks enforce it); an external one's key
        # is on its own host (the ground station's copy of the bundle need not have it)
        m = m.model_copy(update={"vehicles": [
            v if v.id in set(opts.external) else
            v.model_copy(update={"signing_key_file": str(bundle.signing_key_file(v.id))}) for v in m.vehicles]})
        m = m.model_copy(update={"run": m.run.model_copy(update={"router_listen": listen})})
        # every identity this run will use, now: a bundle of fewer vehicles failed when its agents started
        from sprayswarm.security import GROUND_STATION, MONITOR, SIM_BRIDGE

        from .keys import check_identity

        for who in [GROUND_STATION] + ([SIM_BRIDGE] if _local_mocks(m, opts.external) else []) + (
                [MONITOR] if opts.dashboard_port is not None else []) + [
                v.id for v in m.vehicles if v.id not in set(opts.external)]:
            check_identity(bundle, who)  # present, signed by the mission's CA, its key the certificate's
    # the checks above make nothing: a bad bundle leaves no --out behind
    out.mkdir(parents=True, exist_ok=True)
    from .outputs import REPORT_PAGE, clear_earlier_run

    clear_earlier_run(out, ("logs", "tlogs", REPORT_PAGE))  # (the rest it writes again; before any child)
    (out / "tlogs").mkdir(exist_ok=True)
    mission_toml = mission_to_toml(m)
    (out / "mission.toml").write_text(mission_toml)
    lockstep = m.run.clock == "lockstep"
    endpoint = dial_endpoints(listen[:1])[0]
    inbox = _Inbox()
    ids = m.vehicle_ids
    mock_ids = [v.id for v in m.vehicles if v.connection == "mock"]
    traffic = TrafficLog(out / "zenoh_traffic.csv")

    def on(cls, fn, *, own_key: bool = False):
        """A subscriber callback: decode ``cls`` (a malformed one dropped and counted) and hand it to
        ``fn``. ``own_key``: a message under ``…/uav/<id>/…`` must be vehicle ``id``'s own: a vehicle
        speaks only for itself (the ACL lets it write only under its own id, but its payload could
        name another's: a forged truth moved the plume's sprayer, a forged Ready marked it airborne)."""
        def cb(sample, parts: list[str]):  # (parts: the key's chunks, split once by the traffic log)
            msg = wire.decode_or_count(sample.payload.to_bytes(), inbox.drops, log, expected=cls,
                                       key=sample.key_expr)
            if msg is None:
                return
            if own_key and str(msg.vehicle_id) != parts[3]:
                n = inbox.drops.add("IdMismatch")
                log.log(logging.WARNING if n == 1 else logging.DEBUG, "dropped %s on %s: vehicle_id %s",
                        cls.__name__, sample.key_expr, msg.vehicle_id)
                return
            fn(msg)
        return cb

    folded = set(mock_ids) if len(ids) > CHECKLISTS_IN_FULL else set()  # passing checklists: one line for all
    checklists: dict[int, str] = {}  # vehicle -> the severity of its checklist, as they come

    def on_event(ev: wire.Event):
        with inbox.cond:
            inbox.events.append(ev)
            inbox.cond.notify_all()  # (a wait for an agent's last events)
        if ev.kind == "preflight" and not opts.quiet:
            with inbox.cond:  # checklists arrive on two receive threads: never interleave lines
                first = ev.vehicle_id not in checklists
                checklists[ev.vehicle_id] = ev.severity
                if ev.severity != "info" or ev.vehicle_id not in folded:
                    _above_the_bar(ev.text)
                elif first and folded <= checklists.keys():
                    passed = sorted(v for v in folded if checklists[v] == "info")
                    _above_the_bar(f"pre-flight checklists of vehicles {format_ids(passed)}: every item passed "
                                   "(each in its agent's log and in summary.json's events)")
        if ev.severity in ("error", "critical"):
            log.warning("event from %s: %s", ev.source, ev.text)

    sup = Supervisor(out / "logs", warm=opts.warm)  # its on_lost hook is set with the lost vehicles' record
    lost = None
    try:
        with deferred_interrupts(), _mission_router(listen, router_tls, acl, m.run.zenoh_lease_s) as scope:
            cfg_msg = wire.encode(wire.MissionConfig.from_toml(m.name, mission_toml))

            def serve_config(query):
                query.reply(keys.config(m.name), cfg_msg)

            scope.queryable(keys.config(m.name), serve_config)
            # one subscriber for the whole mission: it logs every sample and hands the ones the
            # ground station uses to their handler (a sample matching two subscribers would be
            # delivered, and paid for, twice)
            def on_uav_event(ev: wire.Event):
                on_event(ev)
                if ev.kind in ("rejoined", "stays_out") and inbox.lost is not None:
                    inbox.lost.back(ev.vehicle_id, ev.kind, ev.text)

            per_uav = {kind: on(cls, fn, own_key=True) for kind, cls, fn in (
                ("truth", wire.VehicleTruth, inbox.put_truth), ("cell", wire.UavCell, inbox.put_cell),
                ("status", wire.UavStatus, inbox.put_status), ("ready", wire.Ready, inbox.put_agent_ready),
                ("mock_ready", wire.Ready, inbox.put_mock_ready),
                ("event", wire.Event, on_uav_event))}
            if len(mock_ids) < len(ids):  # real vehicles: the plume takes their position from telemetry
                per_uav["state"] = on(wire.UavState, inbox.put_state, own_key=True)
            top = {"events": on(wire.Event, on_event), "command": on(wire.Command, inbox.put_command)}

            def on_sample(sample):
                parts = traffic(sample)
                if len(parts) >= 5 and parts[2] == "uav":  # …/uav/<id>/<kind>[/<zone>]
                    handler = per_uav.get(parts[4]) if parts[4] != "event" or len(parts) == 5 else None
                elif len(parts) == 3:
                    handler = top.get(parts[2])
                else:
                    handler = None
                if handler is not None:
                    handler(sample, parts)

            scope.subscriber(keys.mission_all(m.name), on_sample)
            clock_pub = traffic.publisher(scope, keys.clock(m.name), lossless=lockstep)
            last_clock = [None]  # the newest ClockTick sent: what an agent started late asks for

            def pub_clock(payload: bytes) -> None:
                last_clock[0] = payload
                clock_pub(payload)

            def serve_clock(query):  # an error reply: the clock has not started yet
                if last_clock[0] is None:
                    query.reply_err(b"not started")
                else:
                    query.reply(keys.clock(m.name), last_clock[0])

            scope.queryable(keys.clock(m.name), serve_clock)
            pub_events = traffic.publisher(scope, keys.events(m.name), lossless=True)

            def record(ev: wire.Event):  # the ground station does not hear its own samples
                with inbox.cond:
                    inbox.events.append(ev)

            def mission_now():
                return inbox.t_s

            # the one hook for a process that flew vehicles and died (and for a liveliness token
            # that went away): the mission flies on without them
            lost = inbox.lost = LostVehicles(ids, lambda ev: pub_events(wire.encode(ev)), record, mission_now)
            sup.on_lost = lambda child, vehicles, reason: vehicles_lost(lost, child, vehicles, reason)

            def on_alive(sample):
                if sample.kind == zenoh.SampleKind.DELETE and lost.state == "flying" and inbox.aborted is None:
                    try:
                        info = keys.parse(str(sample.key_expr), m.name)
                    except ValueError:
                        return
                    if info.kind == "uav_alive":
                        lost.lose([info.id], "its liveliness token went away")

            scope.liveliness_subscriber(keys.uav_all(m.name, "alive"), on_alive)
            sec = ["--security", str(opts.security_dir)] if bundle is not None else []
            if opts.dashboard_port is not None:
                from .dashboard.server import start_dashboard

                dash = start_dashboard(m, [endpoint], opts.dashboard_port,
                                       tls=bundle.client_tls("monitor") if bundle else None)
                scope.own(dash)  # closed with the session scope
                print(f"dashboard: {dash.url}", file=sys.stderr, flush=True)
                if opts.on_dashboard:
                    opts.on_dashboard(dash.url)

            if opts.external:  # what to start elsewhere, and where it must connect (--auto-ports: a new port)
                print(f"waiting up to {opts.start_timeout_s:g} s for the external vehicles {format_ids(opts.external)} "
                      f"of mission {m.name!r}: their agents and mock autopilots connect to the router at "
                      f"{', '.join(m.run.router_listen)}", file=sys.stderr, flush=True)
            # children: the mock autopilots, then the agents (alone or in hosts); `-v` (this
            # process at DEBUG) makes their logs (logs/*.log) debug logs too
            verbose = log.isEnabledFor(logging.DEBUG)
            local_mocks = _local_mocks(m, opts.external)
            n_bridges = bridge_count(len(local_mocks))
            for i in range(n_bridges):
                part = local_mocks[i * len(local_mocks) // n_bridges:(i + 1) * len(local_mocks) // n_bridges]
                sup.start("sim_bridge" if n_bridges == 1 else f"sim_bridge{i + 1}",
                          ["-m", "sim_bridge", "--config", str(out / "mission.toml"),
                           "--clock", m.run.clock, "--zenoh", endpoint,
                           "--tlog-dir", str(out / "tlogs" / "mock"), *sec, "--vehicles", format_ids(part),
                           *(["--log-level", "DEBUG"] if verbose else [])])
            # an airborne agent waits for the start as long as this run waits for every vehicle
            wait = ["--start-timeout", f"{max(300.0, 2 * opts.start_timeout_s):g}"]
            agents = start_agents(sup, m, endpoint, out / "tlogs",
                                  [*sec, *wait, *(["-v"] if verbose else []), *opts.extra_agent_args],
                                  opts.external, insecure=bundle is None)
            marks["spawned"] = time.monotonic()
            # the plume (solver set-up, sensor mesh) is made while the vehicles start up
            tracker = PlumeTracker(m, np.random.default_rng(m.run.seed), history=False)  # ∫ρ to mass.csv
            ours = set(ids) - set(opts.external)

            def startup_check():  # a child gone, or an agent of ours that gave up (in a host, which lives on)
                check_stop()
                sup.check()
                with inbox.cond:
                    failed = [e.text for e in inbox.events if e.kind == "startup_failed" and e.vehicle_id in ours]
                if failed:
                    more = f" (and {len(failed) - 1} more)" if len(failed) > 1 else ""
                    raise RunFailed(f"{failed[0]}{more}; see {out / 'logs'}")

            ok = inbox.wait(lambda: all("connected" in inbox.ready.get(v, ()) for v in ids),
                            opts.start_timeout_s, check=startup_check)
            marks["connected"] = time.monotonic()
            if ok and opts.on_connected is not None:
                opts.on_connected()
            left_s = opts.start_timeout_s - (marks["connected"] - marks["spawned"])
            ok = ok and inbox.wait(lambda: all("airborne" in inbox.ready.get(v, ()) for v in ids),
                                   left_s, check=startup_check)
            if not ok:
                missing = [v for v in ids if "airborne" not in inbox.ready.get(v, ())]
                dumped = sup.dump_stacks(missing)  # what each of them waits on, into its log
                stacks = f"; their thread stacks are in {', '.join(f'{n}.log' for n in dumped)}" if dumped else ""
                raise RunFailed(f"vehicles {missing} not airborne within {opts.start_timeout_s:.0f} s "
                                f"(see {out / 'logs'}{stacks})")

            def start_clock():  # once the plume loop is set up: its first tick follows at once
                pub_clock(wire.encode(wire.ClockTick(tick=0, t_s=0.0, period_s=m.control.period_s,
                                                     mode=m.run.clock, phase="start")))
                if lockstep and mock_ids:
                    ok = inbox.wait(lambda: all("lockstep" in inbox.ready.get(v, ()) for v in mock_ids),
                                    opts.start_timeout_s, check=lambda: (check_stop(), sup.check()))
                    if not ok:
                        raise RunFailed("sim_bridge did not confirm lockstep start")
                marks["airborne"] = time.monotonic()
                lost.state = "flying"

            try:
                result = _plume_loop(m, scope, inbox, sup, opts, pub_clock, traffic, marks, tracker, start_clock)
            finally:
                lost.state = "over"
            end_tick = wire.encode(wire.ClockTick(tick=len(result.ticks), t_s=result.t_final,
                                                  period_s=m.control.period_s, mode=m.run.clock, phase="end"))
            # the end must arrive even where the real-time clock's samples may be dropped (a
            # congested or just-restored link): it goes lossless, and again until every agent
            # run elsewhere (--external, or restarted) has reported its mission's end, or 15 s
            # have passed
            pub_end = traffic.publisher(scope, keys.clock(m.name), lossless=True)
            last_clock[0] = end_tick
            pub_end(end_tick)
            if opts.on_ticks_done is not None:
                opts.on_ticks_done(result)
            # flown to the end by a process this run does not supervise: an agent run elsewhere,
            # or one restarted after its vehicle was lost, that has rejoined (its own process
            # knows nothing of the run's; the mocks must not stop under it while it lands)
            gone = lost.lost_now()
            elsewhere = [v for v in ids if v not in gone and (v in opts.external or lost.ever_lost([v]))]

            def ended() -> bool:
                done = {e.vehicle_id for e in inbox.events if e.kind == "mission_end"}
                return all(v in done for v in elsewhere)

            deadline = time.monotonic() + 15.0
            while elsewhere and not inbox.wait(ended, 2.0) and time.monotonic() < deadline:
                pub_end(end_tick)
            still = sup.wait_exit(agents, 30.0)
            if still:
                log.warning("agents %s did not exit after the end of the mission", [c.name for c in still])
            # an agent's last event (its mission's end) can still be on its way through the router
            # when its process has exited: wait for those of the agents that exited cleanly, briefly
            # (a loaded machine once lost every mission_end of a run from its events)
            expected = {v for c in agents if c.proc.returncode == 0 for v in c.vehicles if not lost.ever_lost([v])}
            inbox.wait(lambda: expected <= {e.vehicle_id for e in inbox.events if e.kind == "mission_end"}, 1.0)
            for c in agents:
                # an agent process that failed after the mission, its vehicles never lost (a
                # host whose agent was lost during it exits with that agent's code)
                if c.proc.returncode not in (0, None) and not c.reported and not lost.ever_lost(c.vehicles):
                    raise RunFailed(f"{c.name} exited with code {c.proc.returncode}: {c.stderr_tail()}")
            result.extra.update(lost.summary())
            result.extra["events"] = [dict(t_s=e.t_s, source=e.source, severity=e.severity, kind=e.kind,
                                           text=e.text, vehicle_id=e.vehicle_id) for e in inbox.events]
            result.extra["dropped_messages"] = inbox.drops.as_dict()
            if inbox.aborted:
                result.extra["aborted"] = inbox.aborted
            marks["end"] = time.monotonic()
            result.extra["timing_s"] = run_timing(marks, len(result.ticks), m.control.period_s)
            lat = inbox.latency_s
            result.extra["sensor_to_setpoint_ms"] = (
                {"median": lat.quantile(0.5) * 1e3, "p99": lat.quantile(0.99) * 1e3, "n": lat.n} if lat.n else {})
            return result
    except ChildFailed as e:
        raise RunFailed(str(e)) from None
    finally:
        sup.close()
        traffic.close()


def _local_mocks(m: Mission, external=()) -> list[int]:
    """The mock vehicles whose autopilots this run's bridges serve (not the external ones)."""
    return [v.id for v in m.vehicles if v.connection == "mock" and v.id not in set(external)]


def bridge_count(n_mocks: int) -> int:
    """One bridge per :data:`MOCKS_PER_BRIDGE` mock vehicles: a large swarm's autopilots spread
    over processes (cores), as they would over vehicles."""
    return -(-n_mocks // MOCKS_PER_BRIDGE)


def planned_children(m: Mission, external=()) -> dict[str, int]:
    """How many processes of each module ``run`` will start for ``m``: ``sim_bridge`` (the
    mocks' bridges) and ``onboard`` (agents, alone or in hosts: :func:`start_agents`)."""
    return {"sim_bridge": bridge_count(len(_local_mocks(m, external))),
            "onboard": len(host_groups(m, exclude=external))}


def vehicles_lost(lost: LostVehicles, child, vehicles: tuple[int, ...], reason: str) -> list[int]:
    """The agents of ``vehicles`` are gone: their process (``child``, an agent or an agent
    host) ended. The one place that decides what that does to the mission: each vehicle is
    lost (:meth:`LostVehicles.lose`) and the mission flies on without them; before the mission
    starts it fails the start-up (:class:`ChildFailed`, one line naming the process and its
    vehicles). Returns the newly lost vehicles."""
    who = child.name if len(vehicles) == 1 else f"{child.name} (vehicles {format_ids(vehicles)})"
    return lost.lose(vehicles, f"{who} {reason}", dead_since_wall=child.alive_wall)


def start_agents(sup: Supervisor, m: Mission, endpoint: str, tlog_dir: Path, extra: list[str],
                 external=(), insecure: bool = False) -> list:
    """One child per group of :func:`onboard.host.host_groups`: ``agent<id>`` for a process
    with one agent, ``host<i>`` for an agent host. Each writes its agents' tlogs and spray
    journals into ``tlog_dir`` (tlogs: MAVSDK through a tap on UDP, TCP or serial; a link no
    tap can sit on gets none). ``insecure``: no security bundle, which ``run`` refused for real
    vehicles unless the operator passed ``--insecure``; their agents get it too."""
    children = []
    hosts = 0
    for group in host_groups(m, exclude=external):
        if len(group) == 1:
            name, who = f"agent{group[0]}", ["--vehicle", str(group[0])]
        else:
            hosts += 1
            name, who = f"host{hosts}", ["--vehicles", format_ids(group)]
        real = any(m.vehicle(v).connection != "mock" for v in group)
        arm = (["--arm"] + (["--insecure"] if insecure else [])) if real else []
        # (the agents' sessions open before they fetch the mission: its lease goes on the command line)
        lease = [] if m.run.zenoh_lease_s == ZENOH_LEASE_S else ["--zenoh-lease-s", f"{m.run.zenoh_lease_s:g}"]
        children.append(sup.start(name, ["-m", "onboard", "--mission", m.name, "--router", endpoint, *who,
                                         "--tlog-dir", str(tlog_dir), "--journal-dir", str(tlog_dir), *arm,
                                         *lease, *extra], vehicles=group))
    return children


def _from_telemetry(inbox: _Inbox, vid: int, sprayed: float, dt: float):
    """A real vehicle's position (its agent's telemetry) and commanded spray, as a truth."""
    st, status = inbox.state.get(vid), inbox.status.get(vid)
    if st is None:
        return None
    rate = status.spray_rate if status is not None else 0.0
    return wire.VehicleTruth(vehicle_id=vid, tick=st.tick, t_s=st.t_s, east_m=st.east_m, north_m=st.north_m,
                             alt_m=st.alt_m, vel_east_mps=st.vel_east_mps, vel_north_mps=st.vel_north_mps,
                             spray_rate=rate, tank_left=status.tank_left if status is not None else math.inf,
                             sprayed_total=sprayed + rate * dt)


def _plume_loop(m: Mission, scope, inbox: _Inbox, sup: Supervisor, opts: RunOptions, pub_clock,
                traffic: TrafficLog, marks: dict, tracker: PlumeTracker, start_clock=lambda: None) -> SimResult:
    """The mission's ticks. ``start_clock`` publishes the start once the loop's publishers and
    outputs exist, so that the first tick follows the start without a set-up gap (a real-time
    agent would count that gap as a silent link)."""
    dt = m.control.period_s
    n_ticks = layout.tick_count(m)
    mesh = tracker.mesh
    ids = m.vehicle_ids
    mock_set = {v.id for v in m.vehicles if v.connection == "mock"}

    def check():  # after an abort, agents leaving early is what should happen
        check_stop()
        if inbox.aborted is None:
            sup.check()
    n = len(ids)
    lockstep = m.run.clock == "lockstep"
    channel_of = layout.sensor_channels(m)
    tiles = m.sensors.transport == "tiles"
    pubs = {int(c): traffic.publisher(scope, layout.channel_key(m, int(c)), lossless=lockstep)
            for c in np.unique(channel_of)}
    members = {c: np.flatnonzero(channel_of == c) for c in pubs}
    pos = layout.start_positions(m)
    sprayed = np.zeros(n)
    live = LiveOutputs(opts.out, m, tracker, extra=lambda: {
        "events": [dict(t_s=e.t_s, source=e.source, severity=e.severity, kind=e.kind, text=e.text,
                        vehicle_id=e.vehicle_id) for e in list(inbox.events)],
        **(inbox.lost.summary() if inbox.lost is not None else {})})
    seq = 0
    start_clock()
    wall0 = marks["first_tick"] = time.monotonic()
    wall_per_s = 1.0 / m.speedup  # wall seconds per mission second (run.speedup, real time)
    marks["cpu_first_tick"] = _cpu_s(sup)
    debug = log.isEnabledFor(logging.DEBUG)
    pending = None  # the last tick's outcome, recorded once the next tick's readings are out

    def record(k, t, new_pos, rate, cum, mass_start, rep, err) -> float:
        """Record tick ``k`` (its cells, the run directory, the progress); returns its ms."""
        nonlocal pos, sprayed
        t0 = time.perf_counter()
        with inbox.cond:
            cells = [inbox.cells.pop((v, k), None) for v in ids]
            for key in [key for key in inbox.cells if key[1] <= k]:  # late ones (real time) never get used
                del inbox.cells[key]
        in_area = np.array([bool(c.in_area) if c else False for c in cells])
        p_total = np.array([c.p_total if c else np.nan for c in cells])
        rec = TickRecord(tick=k, t_s=t, pos=pos, setpoint=new_pos, spray_rate=rate, sprayed=cum,
                         in_area=in_area, mode=np.zeros(n, int), p_total=p_total, mass_start=mass_start,
                         removed=rep.removed, wasted=rep.wasted, balance_error=err)
        pos, sprayed = new_pos, cum
        traffic.flush()
        live.tick(rec, pos, sprayed)  # to the run directory: valid if this process is killed, and memory stays flat
        if opts.progress is not None:
            opts.progress(rec)
        return (time.perf_counter() - t0) * 1e3

    try:
        for k in range(n_ticks):
            t = k * dt
            inbox.t_s = t
            check_stop()
            perf = [time.perf_counter()]
            if not lockstep:
                while time.monotonic() < wall0 + t * wall_per_s:
                    time.sleep(min(0.005, max(0.0, wall0 + t * wall_per_s - time.monotonic())))
            values = tracker.read_sensors()
            if tiles:  # one batch per tile, as a mesh gateway forwards its nodes' readings
                for c, idx in members.items():
                    ok = idx[~np.isnan(values[idx])]
                    pubs[c](wire.encode(wire.SensorBatch(tick=k, t_s=t, tile=c, sensor_ids=tuple(ok.tolist()),
                                                             values=tuple(values[ok].tolist()))))
            else:
                for sid, val in enumerate(values):
                    if np.isnan(val):
                        continue  # a failed sensor does not publish
                    x, y = mesh.positions[sid]
                    pubs[sid](wire.encode(wire.SensorReading(sensor_id=sid, east_m=float(x), north_m=float(y),
                                                                 value=float(val), t_s=t, tick=k, seq=seq)))
                    seq += 1
            with inbox.cond:
                inbox.sense_wall[k] = time.monotonic()
                inbox.sense_wall.pop(k - 100, None)  # a status 10 s late is not a latency sample any more
            perf.append(time.perf_counter())
            silent = tuple(int(i) for i in np.flatnonzero(np.isnan(values)))
            pub_clock(wire.encode(wire.ClockTick(tick=k, t_s=t, period_s=dt, mode=m.run.clock, phase="sense",
                                                     silent=silent)))
            # lockstep: the tick before is recorded now, while the swarm works on this one, off
            # the tick's critical path (nothing here reads what it writes). Real time: once the
            # period is over, not beside the agents' burst on these readings
            rec_ms = 0.0
            if lockstep and pending is not None:
                done, pending = pending, None  # (taken first: a record that fails is not tried again)
                rec_ms = record(*done)
            perf.append(time.perf_counter())
            t_next = (k + 1) * dt
            if inbox.aborted:
                break
            if lockstep:
                ok = inbox.wait_truths(ids, t_next, opts.tick_timeout_s, check=check)
                if inbox.aborted:
                    break
                if not ok:
                    with inbox.cond:
                        missing = inbox.truths_behind(ids, t_next)
                    raise RunFailed(f"tick {k}: no vehicle truth from {missing} within {opts.tick_timeout_s:.0f} s")
            else:
                check()
                while time.monotonic() < wall0 + t_next * wall_per_s:
                    time.sleep(min(0.005, max(0.0, wall0 + t_next * wall_per_s - time.monotonic())))
                if pending is not None:
                    done, pending = pending, None
                    rec_ms = record(*done)
            perf.append(time.perf_counter())
            with inbox.cond:
                truths = [inbox.truth.get(v) if v in mock_set else _from_telemetry(inbox, v, sprayed[j], dt)
                          for j, v in enumerate(ids)]
            new_pos = np.array([[tr.east_m, tr.north_m] if tr else pos[j] for j, tr in enumerate(truths)])
            rate = np.array([tr.spray_rate if tr else 0.0 for tr in truths])
            cum = np.array([tr.sprayed_total if tr else sprayed[j] for j, tr in enumerate(truths)])
            mass_start, rep, err = tracker.advance(new_pos, rate)
            perf.append(time.perf_counter())
            pending = (k, t, new_pos, rate, cum, mass_start, rep, err)
            if debug:
                log.debug("tick %d phases ms (read+publish, record the tick before (lockstep), wait truths "
                          "or the period, plume): %s (record %.2f)",
                          k, " ".join(f"{(b - a) * 1e3:.2f}" for a, b in zip(perf, perf[1:])), rec_ms)
    finally:  # (an interrupted or failed run keeps its last tick, as before)
        if pending is not None:
            done, pending = pending, None
            record(*done)
    marks["last_tick"] = time.monotonic()
    marks["cpu_last_tick"] = _cpu_s(sup)
    return live.result(pos, sprayed)  # read back from the run directory
