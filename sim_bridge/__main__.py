"""``python -m sim_bridge --config CONFIG [--clock lockstep|realtime] [--router ENDPOINT]
[--tlog-dir DIR] [--vehicles 1-4,7]``: run the mission's mock autopilots until SIGINT/SIGTERM.

``--router`` (or ``--zenoh``) is the Zenoh router the bridge publishes ``VehicleTruth`` on:
the ground station's, or the router of the agent host it runs on."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading


def _ids(text: str) -> list[int]:
    from sprayswarm.vehicle_ids import parse_ids

    try:
        return parse_ids(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


AGENTS_GONE_S = 10.0
"""With its parent gone, the bridge stops once no mock has heard its agent for this long."""


def _preload() -> None:
    """What the bridge imports before its mocks start (a warm process does it first)."""
    import sim_bridge.bridge  # noqa: F401
    import sprayswarm.config  # noqa: F401


def main(argv: list[str] | None = None) -> int:
    from sprayswarm.process import warm_argv

    argv = warm_argv(sys.argv[1:] if argv is None else argv, _preload)
    ap = argparse.ArgumentParser(prog="python -m sim_bridge", description="Mock MAVLink 2 autopilots (PX4/ArduPilot).")
    ap.add_argument("--config", required=True, help="mission TOML file")
    ap.add_argument("--clock", choices=["lockstep", "realtime"], help="override run.clock")
    ap.add_argument("--zenoh", "--router", dest="zenoh", metavar="ENDPOINT",
                    help="Zenoh router endpoint, e.g. tcp/127.0.0.1:7447 (the ground station's, or this host's own)")
    ap.add_argument("--tlog-dir", metavar="DIR", help="write vehicle<id>.tlog telemetry logs here")
    ap.add_argument("--vehicles", type=_ids, help="only these vehicle ids, e.g. 1,2")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE", help="config override")
    ap.add_argument("--log-level", default="WARNING")
    ap.add_argument("--security", metavar="DIR",
                    help="mission security bundle: mTLS as 'sim-bridge', and each mock's MAVLink signing key")
    args = ap.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")

    from sim_bridge.bridge import Bridge, BridgeError, BridgeUnreachable
    from sprayswarm.config import ConfigError, load_mission
    from sprayswarm.signing import SigningKeyError
    from sprayswarm.zenoh_conf import dial_endpoints

    try:
        mission = load_mission(args.config, args.set)
        if not args.zenoh and (args.clock or mission.run.clock) == "lockstep":
            # a lockstep mock steps on the ground station's clock: without the router it never steps
            # (it ran unconnected, and the mission hung at tick 0); the default is the agents'
            args.zenoh = dial_endpoints(mission.run.router_listen[:1])[0]
        elif not args.zenoh:
            print("sim_bridge: note: no --router: the mocks fly on their own and publish no VehicleTruth "
                  "(a ground station's run needs --router)", file=sys.stderr, flush=True)
        tls = None
        if args.security:
            from sprayswarm.security import load_bundle, tls_endpoints

            bundle = load_bundle(args.security)
            tls = bundle.client_tls("sim-bridge")
            if args.zenoh:
                args.zenoh = tls_endpoints([args.zenoh])[0]
            # each mock checks and signs MAVLink with its vehicle's key from the bundle, as its
            # agent does (without them an agent given the bundle heard only bad signatures)
            served = set(args.vehicles) if args.vehicles else {v.id for v in mission.vehicles if v.connection == "mock"}
            mission = mission.model_copy(update={"vehicles": [
                v.model_copy(update={"signing_key_file": str(bundle.signing_key_file(v.id))}) if v.id in served else v
                for v in mission.vehicles]})
        bridge = Bridge(mission, clock=args.clock, vehicles=args.vehicles, tlog_dir=args.tlog_dir,
                        zenoh_endpoint=args.zenoh, tls=tls)
        bridge.start()
    except (ConfigError, BridgeError, SigningKeyError, ValueError) as e:
        print(f"sim_bridge: error: {e}", file=sys.stderr)
        return 2
    except BridgeUnreachable as e:
        print(f"sim_bridge: error: {e}", file=sys.stderr)
        return 1
    except Exception as e:  # noqa: BLE001 - anything else, in one line
        if isinstance(e, OSError) and e.filename is not None:  # a --tlog-dir that cannot be made or written
            print(f"sim_bridge: error: {e.filename}: {e.strerror or e}", file=sys.stderr)
            return 2
        print(f"sim_bridge: error: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    from sprayswarm.process import watch_parent

    # a child of `run`: stop with it, even if it was killed outright. In real time, once no
    # agent is left (the vehicles fly their link-loss failsafes with their agents first); a
    # lockstep run without the ground station's clock is over at once
    watch_parent(hold=None if bridge.clock == "lockstep" else lambda: bridge.agents_heard_within(AGENTS_GONE_S))
    try:
        for line in bridge.describe():
            print(line, flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        bridge.stop()
    return 0


if __name__ == "__main__":
    from sprayswarm.process import run_main

    run_main(main, "sim_bridge")
