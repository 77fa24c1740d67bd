"""An agent host: several onboard agents in one process, for software runs.

In the field every agent runs alone on its own companion computer. A software swarm on a
few cores cannot afford a Python process per UAV (README, *Benchmarks*), so ``run`` puts
several agents in one process. The host is only a shell around unchanged agents:

* each hosted agent is an :class:`onboard.agent.Agent` with its own ``Brain``, its own
  MAVLink link to its own autopilot, its own thread, and what it knows only from Zenoh. Its
  thread starts it up and lands it; its wait for the start and its mission ticks are steps
  that one loop thread runs for every agent of the host (:class:`onboard.steps.HostLoop`,
  ``run.host_loop = "shared"``), each waiting for its messages without a thread of its own,
  while a blocking action (a failsafe's mode change) goes back to the agent's thread. ``"threads"`` runs each agent's ticks on its
  own thread, as a lone agent does;
* the agents share one Zenoh session (:class:`onboard.bus.SharedSession`), on which a
  sample several of them subscribe to is decoded once, plus one quiet session for the
  swarm's liveliness tokens (a dead agent is news that must not wait behind readings). With
  a security bundle each agent keeps its own certificate, so each gets sessions of its own:
  the router's ACL still lets a vehicle speak only for itself;
* an agent that fails is reported with its vehicle id and ends alone (its liveliness token
  goes: the ground station and the swarm fly on without it); the others fly on. The host's
  exit code is the first failure's (in vehicle order), 0 when all finished.

:func:`host_groups` is the layout ``run`` uses (``run.agent_hosts``): ``"per_vehicle"``, a
number of hosts, or ``"auto"`` (one per usable core). A vehicle whose ``connection`` is not
``mock`` always gets a process of its own: it stands for a real companion computer.
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from sprayswarm.config import ConfigError, Mission
from sprayswarm.process import usable_cores
from sprayswarm.zenoh_conf import TOKEN_GRACE_S, ZENOH_LEASE_S, lease_ms, token_grace_s, tokens_still_held
from sprayswarm.vehicle_ids import format_ids, parse_ids

from .logtag import agent_label

log = logging.getLogger(__name__)

__all__ = ["parse_ids", "format_ids", "host_groups", "auto_host_count", "usable_cores", "HostedAgent", "run_host",
           "EXIT_USAGE", "EXIT_LINK", "RouterUnreachable", "hear_autopilot", "open_router_scope", "DuplicateAgent",
           "refuse_a_second_agent", "check_alone", "DUPLICATE_GRACE_S"]

EXIT_USAGE = 2
EXIT_LINK = 3


DUPLICATE_GRACE_S = TOKEN_GRACE_S
"""How long a live token of this vehicle's agent, found at start-up, may take to go before this
agent refuses to start (:func:`sprayswarm.zenoh_conf.tokens_still_held`)."""


class DuplicateAgent(ValueError):
    """Another agent of this vehicle is live on the mission's router: this one does not start
    (exit code :data:`EXIT_USAGE`)."""


def refuse_a_second_agent(scope, key: str, vid: int, grace_s: float = DUPLICATE_GRACE_S,
                          clock=time.monotonic, sleep=time.sleep) -> None:
    """Raise :class:`DuplicateAgent` if an agent of vehicle ``vid`` holds its liveliness token
    ``key`` on ``scope`` (an agent's bus or a session scope) for longer than ``grace_s``. A
    second agent for a flying vehicle (a host started twice, a wrong ``--vehicle``) took the
    vehicle's link over: the first lost its telemetry and died, and the lockstep mission
    stalled. A lone agent asks before it opens its autopilot link (:func:`check_alone`), a
    hosted one before it opens its own."""
    if tokens_still_held(lambda: scope.live_tokens(key), grace_s, clock, sleep):
        raise DuplicateAgent(f"vehicle {vid}: another agent of this vehicle is live on the mission's router "
                             f"(liveliness token {key}); refusing to start a second one")


def check_alone(router: list[str], mission: str, vid: int, tls=None, scope=None, lease_s: float = ZENOH_LEASE_S):
    """A lone agent, before it opens its autopilot link (on Linux two processes may bind one
    UDP port, and the newer one takes the datagrams): :class:`DuplicateAgent` if vehicle
    ``vid`` has a live agent on the mission's router. Asks on ``scope`` or on a session opened
    for it (with the mission's lease ``lease_s``, whose grace it gives a held token); returns the
    session it opened (without TLS, for the agent to go on with) or None.
    An unreachable router is not this check's to report: the agent hears its autopilot first,
    then fails on the router as before."""
    from sprayswarm import keys

    own = None
    if scope is None:
        try:
            own = open_router_scope(router, tls, lease_ms(lease_s))
        except RouterUnreachable:
            return None
    try:
        refuse_a_second_agent(scope or own, keys.uav_alive(mission, vid), vid, token_grace_s(lease_s))
    except BaseException:
        if own is not None:
            own.close()
        raise
    if own is not None and tls is not None:  # (the host opens its TLS sessions itself)
        own.close()
        return None
    return own


class RouterUnreachable(ConnectionError):
    """No Zenoh router answered the agents' session (exit code :data:`EXIT_LINK`)."""


AUTO_MIN_AGENTS_PER_HOST = 8
"""``"auto"`` gives a host at least this many agents: a small swarm gets one host, not one per core.
Measured (docs/benchmark-log.md): 4 UAVs in one host start about a second sooner than in two (two
hosts' interpreters and imports compete with the ground station's and the bridge's on 2 cores)
and fly as fast; 16 UAVs fly faster in two, with lower real-time latency."""


def auto_host_count(n_mock: int, cores: int | None = None) -> int:
    """The hosts ``"auto"`` gives ``n_mock`` mock vehicles: one per usable core, but at least
    :data:`AUTO_MIN_AGENTS_PER_HOST` agents a host (0 without mock vehicles)."""
    return min(cores or usable_cores(), -(-n_mock // AUTO_MIN_AGENTS_PER_HOST))


def host_groups(mission: Mission, cores: int | None = None, exclude=()) -> list[tuple[int, ...]]:
    """The vehicle ids of each agent process ``run`` starts, in vehicle order.

    Mock vehicles are cut into ``run.agent_hosts`` contiguous groups of near-equal size
    (``"auto"``: one per usable core, but at least :data:`AUTO_MIN_AGENTS_PER_HOST` agents a
    host; ``"per_vehicle"``: one each); every other vehicle gets a group of its own. Vehicles in
    ``exclude`` (run elsewhere) are in none."""
    ours = [v for v in mission.vehicles if v.id not in set(exclude)]
    mock = [v.id for v in ours if v.connection == "mock"]
    real = [(v.id,) for v in ours if v.connection != "mock"]
    setting = mission.run.agent_hosts
    if setting == "per_vehicle":
        n = len(mock)
    elif setting == "auto":
        n = auto_host_count(len(mock), cores)
    else:
        n = min(len(mock), int(setting))
    groups: list[tuple[int, ...]] = []
    start = 0
    for i in range(n):
        size = len(mock) // n + (1 if i < len(mock) % n else 0)
        groups.append(tuple(mock[start:start + size]))
        start += size
    order = {v: i for i, v in enumerate(mission.vehicle_ids)}
    return sorted(groups + real, key=lambda g: order[g[0]])


@dataclass
class HostedAgent:
    """One agent of a host: its vehicle, the options it runs with, and how it ended."""

    vid: int
    agent: object
    code: int | None = None
    error: str | None = None


def _exit_code(e: BaseException) -> int:
    from onboard.autopilot.base import AutopilotError
    from sprayswarm.process import interrupted_exit_code

    if isinstance(e, KeyboardInterrupt):  # 128 + the signal: 130 for Ctrl-C, 143 for SIGTERM
        return interrupted_exit_code()
    if isinstance(e, (ConfigError, ValueError)):  # SecurityError, bad keys and the like
        return EXIT_USAGE
    if isinstance(e, (AutopilotError, TimeoutError)):
        return EXIT_LINK
    return 1


def _run_one(h: HostedAgent, bus, prefix: str) -> None:
    from sprayswarm.process import profiled_call

    try:
        if threading.current_thread() is not threading.main_thread():
            # a hosted agent's own thread, profiled on its own (cProfile sees one thread; the
            # main thread is run_main's profile already)
            h.code = profiled_call(h.agent.run, agent_label(h.vid), bus)
        else:
            h.code = h.agent.run(bus)
    except BaseException as e:  # noqa: BLE001 - every ending of an agent is reported
        h.code = _exit_code(e)
        if isinstance(e, KeyboardInterrupt):
            h.error = f"agent {h.vid}: interrupted, stopped"
        else:
            text = str(e)
            h.error = f"error: {text}" if text.startswith(f"vehicle {h.vid}") else f"error: {prefix}{text}"
            if h.code == 1:
                log.error("agent %d failed", h.vid, exc_info=True)
        print(h.error, file=sys.stderr, flush=True)


def run_host(mission: Mission, agents: list[HostedAgent], router: list[str], tls_of: Callable[[int], object],
             session=None) -> int:
    """Fly every agent of ``agents`` (already built) until each has finished; returns the
    host's exit code. ``tls_of(vid)``: the vehicle's TLS identity or None; agents without
    one share one Zenoh session (``session``: an open scope to use for them)."""
    from sprayswarm.process import STOP, deferred_interrupts, interrupted_exit_code

    from .bus import SharedSession

    def open_scope(tls=None):
        return open_router_scope(router, tls, lease_ms(mission.run.zenoh_lease_s))

    prefix = "" if len(agents) == 1 else "vehicle {vid}: "
    scopes = []
    try:
        shared = None
        buses = {}
        for h in agents:
            tls = tls_of(h.vid)
            if tls is None:
                if shared is None:
                    scope = session
                    if scope is None:
                        scope = open_scope()
                        scopes.append(scope)
                    ctl = open_scope()  # the swarm's liveliness
                    scopes.append(ctl)
                    shared = SharedSession(scope, shared=len(agents) > 1, ctl=ctl)
                buses[h.vid] = shared.view(agent_label(h.vid))
            else:  # its own identity, its own sessions
                scope = open_scope(tls)
                scopes.append(scope)
                ctl = open_scope(tls)
                scopes.append(ctl)
                buses[h.vid] = SharedSession(scope, shared=False, ctl=ctl).view(agent_label(h.vid))
        if len(agents) == 1:  # a lone agent runs in the main thread, exactly as it always did
            h = agents[0]
            _run_one(h, buses[h.vid], prefix)
            return h.code
        loop = None
        if mission.run.host_loop == "shared":  # one thread runs every agent's mission ticks
            from .steps import HostLoop

            loop = HostLoop("host-loop")
            for h in agents:
                h.agent.host_loop = loop
            log.info("host loop: %d agents' mission ticks on one thread", len(agents))
        threads = [threading.Thread(target=_run_one, args=(h, buses[h.vid], prefix.format(vid=h.vid)),
                                    name=agent_label(h.vid), daemon=True) for h in agents]
        interrupted = False
        try:
            with deferred_interrupts():  # a signal sets STOP; every agent stops at a safe point
                for t in threads:
                    t.start()
                while any(t.is_alive() for t in threads):
                    for t in threads:
                        t.join(0.2)
                    if STOP.is_set() and not interrupted:
                        interrupted = True
                        for h in agents:
                            h.agent.interrupt()
        except KeyboardInterrupt:
            interrupted = True
        if loop is not None:
            log.info("host loop: %d passes, %d agent steps, %.2f s of CPU stepping agents",
                     loop.passes, loop.steps, loop.busy_s)
        failed = [h for h in agents if h.code not in (0, None)]
        if interrupted:
            return interrupted_exit_code()
        return failed[0].code if failed else 0
    finally:
        for scope in reversed(scopes):
            scope.close()


def open_router_scope(router: list[str], tls=None, lease_ms: int | None = None):
    """A client session (a :class:`~sprayswarm.zenoh_conf.SessionScope`) on ``router`` with the
    Zenoh lease ``lease_ms`` (None: Zenoh's); no router answering is :class:`RouterUnreachable`,
    one line (the agents' link failure)."""
    import zenoh

    from sprayswarm.zenoh_conf import SessionScope, client_config, zerror_text

    try:
        return SessionScope(zenoh.open(client_config(router, tls=tls, lease_ms=lease_ms)))
    except zenoh.ZError as err:
        raise RouterUnreachable(f"zenoh router {', '.join(router)}: {zerror_text(err)}") from None


def hear_autopilot(mission: Mission, vid: int, *, url: str | None = None, tlog_path: str | None = None):
    """Open vehicle ``vid``'s autopilot link, wait for the autopilot's heartbeat and start
    sending the GCS heartbeat its failsafe counts (``FS_GCS``): a lone agent's first step, so
    that on a companion computer the autopilot hears its GCS before the agent loads its
    controller and joins the swarm (Zenoh sessions, sensor subscriptions). The agent then
    runs its pre-flight on this link exactly as on one it opened itself. Raises
    :class:`~onboard.autopilot.base.AutopilotTimeout` (the link closed) if no heartbeat
    comes within ``run.autopilot_timeout_s``."""
    import time

    from onboard.autopilot import open_autopilot

    t0 = time.monotonic()
    ap = open_autopilot(mission.vehicle(vid), mission, url=url, tlog_path=tlog_path)
    try:
        ap.connect(mission.run.autopilot_timeout_s)
        ap.send_gcs_heartbeat(1.0 * mission.speedup)
    except BaseException:
        ap.close()
        raise
    log.info("autopilot heard %.2f s after opening its link; GCS heartbeat started", time.monotonic() - t0)
    return ap


def build_agents(mission: Mission, vids: list[int], router: list[str], *, mavlink: str | None = None,
                 tlog: str | None = None, tlog_dir: str | None = None, journal: str | None = None,
                 journal_dir: str | None = None, arm: bool = False,
                 tls_of: Callable[[int], object] = lambda vid: None,
                 start_timeout_s: float = 300.0) -> list[HostedAgent]:
    """One :class:`HostedAgent` per vehicle id. ``tlog_dir`` gets ``uav<id>.tlog`` for each
    vehicle whose link can write one (the MAVSDK backend only through a tap); ``journal_dir``
    gets each vehicle's spray journal ``uav<id>.journal``. Each agent gets its own seeded link
    faults (``[link_faults]``). A lone agent hears its autopilot first (:func:`hear_autopilot`),
    before the agent's own modules load; the agents of a host connect in :meth:`Agent.run`,
    a few at a time (the start-up gate)."""
    from onboard.autopilot import default_url
    from onboard.autopilot.tlog_tap import tap_supported

    for d in (tlog_dir, journal_dir):  # like the mocks' --tlog-dir: made if missing
        if d is not None:
            Path(d).mkdir(parents=True, exist_ok=True)
    tlogs = {}
    for vid in vids:
        v = mission.vehicle(vid)
        tlogs[vid] = tlog
        if tlog_dir is not None and (v.backend == "pymavlink" or tap_supported(default_url(v))):
            tlogs[vid] = str(Path(tlog_dir) / f"uav{vid}.tlog")
    links = {}
    if len(vids) == 1:
        links[vids[0]] = hear_autopilot(mission, vids[0], url=mavlink, tlog_path=tlogs[vids[0]])
    try:
        from onboard.agent import Agent, AgentOptions
        from onboard.linkfaults import link_faults

        out = []
        slots = mission.run.host_startup_slots  # agents between opening their link and being airborne
        gate = threading.BoundedSemaphore(slots) if len(vids) > slots else None
        for vid in vids:
            jpath = str(Path(journal_dir) / f"uav{vid}.journal") if journal_dir is not None else journal
            opts = AgentOptions(router=router, mavlink_url=mavlink, tlog_path=tlogs[vid], arm_confirmed=arm,
                                tls=tls_of(vid), startup_gate=gate, start_timeout_s=start_timeout_s,
                                journal_path=jpath, link_faults=link_faults(mission, vid),
                                lease_ms=lease_ms(mission.run.zenoh_lease_s))
            out.append(HostedAgent(vid, Agent(mission, vid, opts, autopilot=links.get(vid))))
        return out
    except BaseException:
        close_links(links.values())
        raise


def close_links(links) -> None:
    """Close autopilot links (each at most once: closing a closed link does nothing)."""
    for ap in links:
        try:
            ap.close()
        except Exception:  # noqa: BLE001 - best effort on the way out
            log.debug("closing an autopilot link failed", exc_info=True)
