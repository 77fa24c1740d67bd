"""``python -m onboard``: one onboard agent (one per UAV, on its companion computer).

  python -m onboard --config CONFIG --vehicle ID [--mavlink URL]
  python -m onboard --mission NAME --router tcp/HOST:PORT --vehicle ID [--mavlink URL]

With ``--mission`` the agent starts with only the mission name and a router
endpoint and fetches the mission config from the ground station's queryable.
Exit codes: 0 mission done, 2 bad config or arguments, 3 autopilot/link failure.
"""

from __future__ import annotations

import argparse
import logging
import sys

from sprayswarm.config import ConfigError, load_mission
from sprayswarm.process import install_stop_handlers

EXIT_USAGE = 2
EXIT_LINK = 3


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m onboard", description="sprayswarm onboard agent")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--config", help="mission TOML (or resolved JSON) file")
    src.add_argument("--mission", help="mission name: fetch the config from the router's queryable")
    p.add_argument("--router", action="append", help="Zenoh router endpoint (default: the mission's)")
    p.add_argument("--vehicle", type=int, required=True, help="this UAV's vehicle id")
    p.add_argument("--mavlink", help="autopilot URL (default: the vehicle's connection / mock port)")
    p.add_argument("--tlog", help="write a MAVLink telemetry log (.tlog) here")
    p.add_argument("--arm", action="store_true", help="confirm arming a real autopilot (required for real vehicles)")
    p.add_argument("--security", help="mission security bundle (python -m ground_station keys): mTLS + signing")
    p.add_argument("--insecure", action="store_true",
                   help="fly a real autopilot without a security bundle (plain Zenoh, unsigned MAVLink)")
    p.add_argument("--journal", help="spray journal file: rewritten every tick, read back after a restart")
    p.add_argument("-v", "--verbose", action="store_true")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if a.verbose else logging.INFO,
                        format=f"%(asctime)s agent{a.vehicle} %(levelname)s %(name)s: %(message)s")
    from onboard.agent import Agent, AgentOptions, fetch_mission
    from onboard.linkfaults import link_faults
    from onboard.autopilot.base import AutopilotError

    # SIGTERM → the same clean shutdown as Ctrl-C (deferred to a safe point during the mission)
    install_stop_handlers()
    tls = None
    try:
        if a.security:
            from sprayswarm.security import load_bundle, tls_endpoints

            bundle = load_bundle(a.security)
            tls = bundle.client_tls(a.vehicle)
            if a.router:
                a.router = tls_endpoints(a.router)
        if a.config:
            mission = load_mission(a.config)
            router = a.router or [e.replace("0.0.0.0", "127.0.0.1") for e in mission.run.router_listen]
        else:
            if not a.router:
                print("error: --mission needs --router tcp/HOST:PORT", file=sys.stderr)
                return EXIT_USAGE
            router = a.router
            mission = fetch_mission(router, a.mission, tls=tls)
        if a.security:  # the vehicle signs MAVLink with its key from the bundle
            vehicles = [v.model_copy(update={"signing_key_file": str(bundle.signing_key_file(v.id))})
                        if v.id == a.vehicle else v for v in mission.vehicles]
            mission = mission.model_copy(update={"vehicles": vehicles})
        if a.vehicle not in mission.vehicle_ids:
            print(f"error: vehicle {a.vehicle} is not in mission {mission.name!r} "
                  f"(vehicles {mission.vehicle_ids})", file=sys.stderr)
            return EXIT_USAGE
        veh = mission.vehicle(a.vehicle)
        if veh.connection != "mock" and not a.security and not a.insecure:
            print(f"error: vehicle {a.vehicle} is a real autopilot ({veh.connection}): refusing to fly it without "
                  "a security bundle (--security DIR, from `python -m ground_station keys`): anyone on the "
                  "network could read and command the mission; pass --insecure to fly without one",
                  file=sys.stderr)
            return EXIT_USAGE
        agent = Agent(mission, a.vehicle, AgentOptions(router=router, mavlink_url=a.mavlink, tlog_path=a.tlog,
                                                       arm_confirmed=a.arm, tls=tls, journal_path=a.journal,
                                                       link_faults=link_faults(mission, a.vehicle)))
        return agent.run()
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except ValueError as e:  # SecurityError, bad keys and the like: a user error
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except (AutopilotError, TimeoutError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_LINK
    except KeyboardInterrupt:
        print(f"agent {a.vehicle}: interrupted, stopped", file=sys.stderr)
        return 130


if __name__ == "__main__":
    from sprayswarm.process import run_main

    run_main(main, "agent")
