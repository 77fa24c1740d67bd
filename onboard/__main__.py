"""``python -m onboard``: onboard agents. One per UAV on its companion computer, or several in
one process (an agent host, :mod:`onboard.host`) in a software run.

  python -m onboard --config CONFIG --vehicle ID [--mavlink URL] [--tlog FILE]
  python -m onboard --config CONFIG --vehicles 1-16 [--tlog-dir DIR] [--journal-dir DIR]
  python -m onboard --mission NAME --router tcp/HOST:PORT (--vehicle ID | --vehicles LIST)

With ``--mission`` the agents start with only the mission name and a router endpoint and
fetch the mission config from the ground station's queryable. ``--router`` also overrides
the mission's endpoint with ``--config``: an agent host on another machine connects to the
ground station's router, or to a router of its own (``python -m ground_station router``).
Exit codes: 0 mission done, 2 bad config or arguments, 3 autopilot/link failure (a host:
the first failing agent's code).
"""

from __future__ import annotations

import argparse
import faulthandler
import logging
import math
import signal
import sys

from sprayswarm.config import ConfigError, load_mission
from sprayswarm.process import any_flying, install_stop_handlers, warm_argv, watch_parent

from .host import (EXIT_LINK, EXIT_USAGE, RouterUnreachable, build_agents, check_alone, close_links, format_ids,
                   open_router_scope, parse_ids, run_host)

__all__ = ["main", "EXIT_USAGE", "EXIT_LINK"]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m onboard", description="sprayswarm onboard agents")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--config", help="mission TOML (or resolved JSON) file")
    src.add_argument("--mission", help="mission name: fetch the config from the router's queryable")
    p.add_argument("--router", action="append", help="Zenoh router endpoint (default: the mission's)")
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--vehicle", type=int, help="this UAV's vehicle id")
    who.add_argument("--vehicles", help="several vehicle ids in one process, e.g. 1-16 or 1,3,5-8")
    p.add_argument("--mavlink", help="autopilot URL (default: the vehicle's connection / mock port; one vehicle only)")
    p.add_argument("--tlog", help="write a MAVLink telemetry log (.tlog) here (one vehicle only)")
    p.add_argument("--tlog-dir", help="write uav<id>.tlog here for every vehicle")
    p.add_argument("--arm", action="store_true", help="confirm arming a real autopilot (required for real vehicles)")
    p.add_argument("--start-timeout", type=float, default=300.0, metavar="S",
                   help="longest wait, once airborne, for the ground station to start the mission (default 300 s)")
    p.add_argument("--security", help="mission security bundle (python -m ground_station keys): mTLS + signing")
    p.add_argument("--insecure", action="store_true",
                   help="fly a real autopilot without a security bundle (plain Zenoh, unsigned MAVLink)")
    p.add_argument("--journal", help="spray journal file: rewritten every tick, read back after a restart "
                   "(one vehicle only)")
    p.add_argument("--journal-dir", help="keep uav<id>.journal here for every vehicle")
    p.add_argument("--zenoh-lease-s", type=float, metavar="S",
                   help="Zenoh link lease of this process's sessions (default: the --config mission's "
                        "run.zenoh_lease_s; with --mission, 10 s, as the sessions open before the mission is fetched)")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


STACK_DUMP_SIGNAL = getattr(signal, "SIGUSR1", None)  # (POSIX; none on Windows)
"""The signal on which an agent (or agent host) writes its threads' stacks to stderr."""


def _preload() -> None:
    """What a host imports before its first agent runs (a warm process does it first)."""
    import numpy  # noqa: F401
    import zenoh  # noqa: F401

    import onboard.agent  # noqa: F401
    import onboard.autopilot.pymavlink_backend  # noqa: F401
    import sprayswarm.zenoh_conf  # noqa: F401


def _config_router(mission, vids: list[int], config: str) -> list[str] | None:
    """The router the agents of ``vids`` dial when only ``--config`` names it: the mission's
    ``run.router_listen``, a wildcard host read as this machine's loopback, which is right only
    where the ground station runs on this machine too. A real vehicle's agent runs on its companion
    computer, where loopback is not the ground station: it needs ``--router`` (it dialled its own
    loopback, and systemd restarted it for ever). ``None`` (after the error line) if so."""
    from sprayswarm.zenoh_conf import WILDCARD_HOSTS, dial_endpoints, endpoint_host

    listen = list(mission.run.router_listen)
    real = [v.id for v in mission.vehicles if v.id in vids and v.connection != "mock"]
    wild = [ep for ep in listen if endpoint_host(ep) in WILDCARD_HOSTS]
    if real and wild:
        print(f"error: {config}: run.router_listen {wild[0]!r} is the address the ground station listens on, "
              f"not one vehicle {real[0]}'s companion computer can dial; expected --router tcp/GROUND_STATION:PORT "
              "(the ground station's address on the vehicles' network)", file=sys.stderr)
        return None
    return dial_endpoints(listen)


def _positive(seconds: float) -> None:
    if not (math.isfinite(seconds) and seconds > 0):
        raise ValueError(f"expected seconds > 0, got {seconds:g}")


def _lease(seconds: float) -> None:
    from sprayswarm.config_schema import ZENOH_LEASE_RANGE_S

    lo, hi = ZENOH_LEASE_RANGE_S
    if not (math.isfinite(seconds) and lo <= seconds <= hi):
        raise ValueError(f"expected a lease of {lo:g} to {hi:g} s (run.zenoh_lease_s), got {seconds:g}")


def main(argv: list[str] | None = None) -> int:
    argv = warm_argv(sys.argv[1:] if argv is None else argv, _preload)
    p = _parser()
    a = p.parse_args(argv)
    try:
        vids = [a.vehicle] if a.vehicle is not None else parse_ids(a.vehicles)
    except ValueError as e:
        print(f"error: --vehicles: {e}", file=sys.stderr)
        return EXIT_USAGE
    from sprayswarm.config_schema import validate_mavlink_url
    from sprayswarm.zenoh_conf import ZENOH_LEASE_S, lease_ms, validate_endpoint

    for flag, check in (("--mavlink", lambda: a.mavlink is None or validate_mavlink_url(a.mavlink)),
                        ("--router", lambda: [validate_endpoint(ep) for ep in a.router or []]),
                        ("--start-timeout", lambda: _positive(a.start_timeout)),
                        ("--zenoh-lease-s", lambda: a.zenoh_lease_s is None or _lease(a.zenoh_lease_s))):
        try:  # checked before anything starts (a bad --router showed only as "no heartbeat" 15 s later)
            check()
        except ValueError as e:
            print(f"error: {flag}: {e}", file=sys.stderr)
            return EXIT_USAGE
    if len(vids) > 1 and (a.mavlink or a.tlog or a.journal):
        print("error: --mavlink, --tlog and --journal name one vehicle's files; with --vehicles use --tlog-dir "
              "and --journal-dir", file=sys.stderr)
        return EXIT_USAGE
    # a host's line names the agent it speaks for, whichever shared thread logged it (onboard.logtag)
    who = f"agent{vids[0]}" if len(vids) == 1 else f"host[{format_ids(vids)}] %(speaker)s"
    logging.basicConfig(level=logging.DEBUG if a.verbose else logging.INFO,
                        format=f"%(asctime)s {who} %(levelname)s %(name)s: %(message)s")
    if len(vids) > 1:
        from onboard.logtag import SpeakerFilter

        for handler in logging.getLogger().handlers:
            handler.addFilter(SpeakerFilter())
    # `kill -USR1 PID` writes every thread's stack to stderr (the agent's log under `run`),
    # and the agent goes on: what a start-up that hangs is waiting on, without stopping it
    if STACK_DUMP_SIGNAL is not None:
        faulthandler.register(STACK_DUMP_SIGNAL, all_threads=True, chain=False)
    import time

    from sprayswarm.process import interrupted_exit_code, startup_age_s

    from onboard.autopilot.base import AutopilotError

    up_s, warm = startup_age_s()
    t0 = time.monotonic()

    # SIGTERM → the same clean shutdown as Ctrl-C (deferred to a safe point during the mission)
    install_stop_handlers()
    # a child of `run`: stop with it, even if it was killed outright; in flight only once the
    # link-loss failsafe has done its part (the agent then leaves by itself)
    watch_parent(hold=any_flying)
    scope = None
    try:
        bundle = None
        if a.security:
            from sprayswarm.security import load_bundle, tls_endpoints

            bundle = load_bundle(a.security)
        tls_of = (lambda vid: bundle.client_tls(vid)) if bundle else (lambda vid: None)
        if not a.config and not a.router:
            print("error: --mission needs --router tcp/HOST:PORT", file=sys.stderr)
            return EXIT_USAGE
        mission = load_mission(a.config) if a.config else None
        if a.zenoh_lease_s is not None:  # every session of this process, the fetching one included
            lease_s = a.zenoh_lease_s
        else:
            lease_s = mission.run.zenoh_lease_s if mission is not None else ZENOH_LEASE_S
        router = a.router or _config_router(mission, vids, a.config)
        if router is None:
            return EXIT_USAGE
        if bundle is not None:  # a secured router listens on tls/ only, whichever way its endpoint came
            router = tls_endpoints(router)
        if mission is None:  # --mission: fetched from the ground station's queryable
            from onboard.agent import fetch_mission

            if bundle is None:  # the session the agents will share fetches the config too
                scope = open_router_scope(router, lease_ms=lease_ms(lease_s))
            mission = fetch_mission(router, a.mission, tls=tls_of(vids[0]), scope=scope)
        missing = [v for v in vids if v not in mission.vehicle_ids]
        if missing:
            print(f"error: vehicle {format_ids(missing)} is not in mission {mission.name!r} "
                  f"(vehicles {mission.vehicle_ids})", file=sys.stderr)
            return EXIT_USAGE
        real = [v for v in vids if mission.vehicle(v).connection != "mock"]
        if real and not a.security and not a.insecure:
            veh = mission.vehicle(real[0])
            print(f"error: vehicle {veh.id} is a real autopilot ({veh.connection}): refusing to fly it without "
                  "a security bundle (--security DIR, from `python -m ground_station keys`): anyone on the "
                  "network could read and command the mission; pass --insecure to fly without one",
                  file=sys.stderr)
            return EXIT_USAGE
        if mission.run.zenoh_lease_s != lease_s:  # the sessions this process opens hold the lease it was given
            if a.zenoh_lease_s is None:  # (--mission: its sessions opened with the default)
                logging.getLogger("onboard").warning(
                    "the mission's run.zenoh_lease_s is %g s, but this process's sessions were opened before it "
                    "was fetched and keep %g s: pass --zenoh-lease-s %g", mission.run.zenoh_lease_s, lease_s,
                    mission.run.zenoh_lease_s)
            mission = mission.model_copy(update={"run": mission.run.model_copy(update={"zenoh_lease_s": lease_s})})
        if bundle is not None:  # each vehicle signs MAVLink with its own key from the bundle
            vehicles = [v.model_copy(update={"signing_key_file": str(bundle.signing_key_file(v.id))})
                        if v.id in vids else v for v in mission.vehicles]
            mission = mission.model_copy(update={"vehicles": vehicles})
        log = logging.getLogger("onboard")
        log.info("start-up of the process: %s %s s, mission config %.2f s",
                 "hand-over (a warm process: imported before it)" if warm else "interpreter and imports",
                 "?" if up_s is None else f"{up_s:.2f}", time.monotonic() - t0)
        if len(vids) == 1:  # before it opens its autopilot link: is this vehicle's agent live elsewhere?
            scope = check_alone(router, mission.name, vids[0], tls=tls_of(vids[0]), scope=scope,
                                lease_s=lease_s) or scope
        agents = build_agents(mission, vids, router, mavlink=a.mavlink, tlog=a.tlog, tlog_dir=a.tlog_dir,
                              journal=a.journal, journal_dir=a.journal_dir, arm=a.arm, tls_of=tls_of,
                              start_timeout_s=a.start_timeout)
        try:
            return run_host(mission, agents, router, tls_of, session=scope)
        finally:  # a link the host opened for an agent that never ran (its Zenoh session failed)
            close_links(h.agent.autopilot for h in agents if h.agent.autopilot is not None)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except ValueError as e:  # SecurityError, bad keys and the like: a user error
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except (AutopilotError, TimeoutError, RouterUnreachable) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_LINK
    except OSError as e:  # a log or journal directory that cannot be made or written
        print(f"error: {e.filename or ''}: {e.strerror or e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"agent {format_ids(vids)}: interrupted, stopped", file=sys.stderr)
        return interrupted_exit_code()
    finally:
        if scope is not None:
            scope.close()


if __name__ == "__main__":
    from sprayswarm.process import run_main

    run_main(main, "agent")
