"""``python layering_probe.py PACKAGE CONFIG``: import every module of one of our packages
with the packages it must not depend on blocked, then do real work with it.

A finder at the front of ``sys.meta_path`` refuses the blocked top-level packages, so an
import of one anywhere (at module level or inside a function the work calls) fails, and
every attempt is recorded in case some code swallows the ImportError. For the packages a
vehicle runs (``sprayswarm``, ``onboard``, ``sim_bridge``) the ground station's extras
(figures, progress bars, certificates, reports) are refused too.

The work:

- ``sprayswarm``: the mission layout and a wire round trip;
- ``onboard``: an :class:`onboard.agent.Agent` built from the config (its Brain, layout and
  links) runs one cell and one plan on synthetic readings;
- ``sim_bridge``: a mock autopilot started from the config answers a pymavlink client with
  its heartbeat;
- ``ground_station``: a short one-process ``simulate`` of the config.

It prints ``ok PACKAGE: N modules; WORK`` and exits 0, or prints the failure and exits 1.
It needs only the project and its base dependencies, so the lean-install test runs it in a
fresh venv too.
"""

from __future__ import annotations

import importlib
import importlib.abc
import pkgutil
import sys

PROJECT = ("sprayswarm", "onboard", "sim_bridge", "ground_station", "benchmarks")
GROUND_EXTRAS = ("matplotlib", "tqdm", "cryptography", "tomli_w", "jinja2", "markdown", "markdown_it")
ALLOWED = {
    "sprayswarm": {"sprayswarm"},
    "onboard": {"sprayswarm", "onboard"},
    "sim_bridge": {"sprayswarm", "sim_bridge"},
    "ground_station": {"sprayswarm", "onboard", "ground_station"},  # it starts sim_bridge as a process
}


class Blocker(importlib.abc.MetaPathFinder):
    def __init__(self, blocked: set[str]):
        self.blocked = blocked
        self.attempts: list[str] = []

    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in self.blocked:
            self.attempts.append(name)
            raise ModuleNotFoundError(f"layering: {name} is blocked here", name=name)
        return None


def import_all(package: str) -> list[str]:
    pkg = importlib.import_module(package)
    names = [package]
    for info in pkgutil.walk_packages(pkg.__path__, prefix=package + "."):
        if info.name.endswith(".__main__"):  # an entry point runs when imported
            continue
        importlib.import_module(info.name)
        names.append(info.name)
    return names


def work_sprayswarm(config: str) -> str:
    from sprayswarm import layout, wire
    from sprayswarm.config import load_mission

    m = load_mission(config)
    xy = layout.sensor_positions(m)
    msg = wire.UavState(1, 3, 0.3, 0.25, 0.5, 10.0, 0.1, 0.0)
    assert wire.decode(wire.encode(msg), expected=wire.UavState) == msg
    return f"{len(xy)} sensors, {layout.tick_count(m)} ticks, wire round trip"


def work_onboard(config: str) -> str:
    import numpy as np

    from onboard.agent import Agent, AgentOptions
    from sprayswarm.config import load_mission

    m = load_mission(config)
    vid = m.vehicle_ids[0]
    agent = Agent(m, vid, AgentOptions(router=["tcp/127.0.0.1:1"]))  # no session is opened
    me = np.array([m.vehicles[0].start_east_m, m.vehicles[0].start_north_m])
    values = 50.0 * np.exp(-((agent.sensor_xy - me - 0.05) ** 2).sum(1) / 0.02)  # a plume beside it
    cell = agent.brain.cell(me, {}, values)
    plan = agent.brain.plan(me, np.zeros(2), cell, 0.0, {}, {})
    assert np.all(np.isfinite(plan.setpoint)) and plan.spray_rate > 0, plan
    assert np.hypot(*(plan.setpoint - me)) > 0, "the plan does not move toward the plume"
    return f"agent {vid}: P_total {plan.p_total:.3g}, spray {plan.spray_rate:.3g}, setpoint {plan.setpoint.round(3)}"


def work_sim_bridge(config: str) -> str:
    from pymavlink import mavutil

    from sim_bridge.bridge import Bridge
    from sprayswarm.config import load_mission

    m = load_mission(config)
    # the link binds a port of the kernel's choosing and keeps it (no port released and taken
    # again, which another test's socket could take in between)
    link = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255)
    port = link.port.getsockname()[1]
    v = m.vehicles[0].model_copy(update={"mavlink_port": port})
    m = m.model_copy(update={"vehicles": [v]})
    try:
        with Bridge(m, clock="realtime"):
            hb = link.recv_match(type="HEARTBEAT", blocking=True, timeout=10)
            assert hb is not None, "no heartbeat from the mock"
            return f"mock {v.id} ({v.flavour}) heartbeat, autopilot {hb.autopilot}, sysid {hb.get_srcSystem()}"
    finally:
        link.close()


def work_ground_station(config: str) -> str:
    from ground_station.simulate import simulate
    from sprayswarm.config import load_mission

    m = load_mission(config, ["run.duration_s=0.5"])
    res = simulate(m)
    return f"simulate: {len(res.ticks)} ticks"


def main(argv: list[str]) -> int:
    package, config = argv
    blocked = set(PROJECT) - ALLOWED[package]
    if package != "ground_station":
        blocked |= set(GROUND_EXTRAS)
    blocker = Blocker(blocked)
    sys.meta_path.insert(0, blocker)
    try:
        names = import_all(package)
        done = globals()[f"work_{package}"](config)
    except Exception as e:  # noqa: BLE001 - the probe reports any failure in one line
        print(f"FAIL {package}: {type(e).__name__}: {e}", flush=True)
        return 1
    if blocker.attempts:  # some code caught the ImportError
        print(f"FAIL {package}: imported blocked {sorted(set(blocker.attempts))}", flush=True)
        return 1
    print(f"ok {package}: {len(names)} modules; {done}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
