"""``python -m fuzz`` (``make fuzz``): structured fuzzing of every process of a live mission.

  python -m fuzz [--inputs N] [--seed S] [--out DIR]

It starts a real-time ``run`` of the consensus paper case (ground station with its router,
``sim_bridge`` with four mocks, one PX4 and one ArduPilot among them, four agents), waits until
the swarm flies, then sends, per process type, N structured inputs (:mod:`fuzz.generators`):

- N MAVLink 2 frames of every dialect type with random fields to the mocks' sockets (found in
  ``/proc``) and N to the agents' MAVLink ports, from the vehicle's own system id so they get
  past the agents' source filter and into their handlers;
- N wire payloads of every message type, random field values and wrong types, on every Zenoh
  key of the mission (sensors, tiles, clock, command, events, and every vehicle's keys).

The mission's link failsafe waits 30 s (``run.link_timeout_s``) instead of 3: on a shared
machine, a ground station starved of CPU for 6 s (by the flood and the machine's other work)
would otherwise send every agent home, which is the link failsafe working (its own tests cover
it), not bad input handled.

Then it checks that every process is still running, ends the mission with a real ``abort``,
and reads what each process counted as dropped (the summary's ``dropped_messages``, each
agent's and the bridge's exit line). Exit 0 when nothing crashed; 1 otherwise, with the reason.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
CONFIG = REPO / "config/paper/consensus.toml"


def _pids(pattern: str) -> list[int]:
    out = subprocess.run(["pgrep", "-f", pattern], capture_output=True, text=True).stdout.split()
    return [int(p) for p in out]


def udp_ports_of(pid: int) -> list[int]:
    """The local ports of the UDP sockets process ``pid`` holds (from /proc)."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    ports = []
    for line in Path(f"/proc/{pid}/net/udp").read_text().splitlines()[1:]:
        cols = line.split()
        if cols[9] in inodes:
            ports.append(int(cols[1].split(":")[1], 16))
    return sorted(ports)


def wire_keys(m) -> list[str]:
    from sprayswarm import keys

    name, out = m.name, []
    out += [keys.sensor(name, i) for i in (0, 7, 420, 840, 99999)]
    out += [keys.sensor_tile(name, i) for i in (0, 3, 63)]
    out += [keys.clock(name), keys.command(name), keys.events(name), keys.config(name) + "/x"]
    for v in list(m.vehicle_ids) + [9, 250]:
        out += [f(name, v) for f in (keys.uav_state, keys.uav_cell, keys.uav_status, keys.uav_truth, keys.ready,
                                      keys.uav_event)]
        out += [keys.uav_state(name, v) + "/z0_0", keys.uav_cell(name, v) + "/z1_1"]
    return out


def _wait_flying(out: Path, proc: subprocess.Popen, timeout_s: float = 180.0) -> None:
    deadline = time.monotonic() + timeout_s
    traffic = out / "zenoh_traffic.csv"
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"run exited early with code {proc.returncode}")
        if traffic.exists() and ",ClockTick," in traffic.read_text()[-200000:]:
            return
        time.sleep(0.5)
    raise RuntimeError("the swarm never started flying")


def fuzz(inputs: int, seed: int, out: Path, log=print) -> dict:
    from pymavlink.dialects.v20 import ardupilotmega as mav

    from fuzz.generators import mavlink_frame, wire_payload
    from ground_station.live import mission_time_reached
    from sprayswarm.config import load_mission
    from sprayswarm.zenoh_conf import client_config, open_session

    rng = np.random.default_rng(seed)
    out.mkdir(parents=True, exist_ok=True)
    cfg = out / "fuzz.toml"
    cfg.write_text(f'extends = "{CONFIG}"\n[run]\nclock = "realtime"\nduration_s = 3600.0\nagent_hosts = \"per_vehicle\"\n'
                   "link_timeout_s = 30.0\n"  # a ground station starved of CPU is not what is fuzzed
                   "[sensors]\ntransport = \"tiles\"\n"
                   + "".join(f"[[vehicles]]\nid = {v.id}\nstart_east_m = {v.start_east_m}\n"
                             f"start_north_m = {v.start_north_m}\n"
                             + ('flavour = "ardupilot"\n' if v.id == 2 else "")
                             for v in load_mission(CONFIG).vehicles))
    run_dir = out / "run"
    proc = subprocess.Popen([sys.executable, "-m", "ground_station", "run", str(cfg), "--out", str(run_dir),
                             "--auto-ports", "--quiet"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    report = {"inputs_per_process_type": inputs}
    try:
        _wait_flying(run_dir, proc)
        m = load_mission(run_dir / "mission.toml")
        router = m.run.router_listen[0].replace("0.0.0.0", "127.0.0.1")
        agents = {v.id: _pids(f"onboard --mission {m.name} --router {router} --vehicle {v.id} ")[0] for v in m.vehicles}
        bridge = _pids(f"sim_bridge --config {run_dir / 'mission.toml'}")[0]
        mock_ports = [p for p in udp_ports_of(bridge) if p not in {v.port for v in m.vehicles}]
        log(f"fuzz: swarm flying; agents {sorted(agents)}, mock sockets {mock_ports}")
        udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        gcs = mav.MAVLink(None, srcSystem=255, srcComponent=190)
        as_vehicle = {v.id: mav.MAVLink(None, srcSystem=v.sysid, srcComponent=v.component_id) for v in m.vehicles}
        t0 = time.monotonic()
        for i in range(inputs):  # MAVLink to the mocks, as a ground station would send
            udp.sendto(mavlink_frame(rng, gcs), ("127.0.0.1", mock_ports[i % len(mock_ports)]))
            if i % 200 == 199:
                time.sleep(0.02)
        report["mavlink_to_mocks_s"] = time.monotonic() - t0
        t0 = time.monotonic()
        for i in range(inputs):  # MAVLink to the agents, as their own autopilot would send
            v = m.vehicles[i % len(m.vehicles)]
            udp.sendto(mavlink_frame(rng, as_vehicle[v.id]), ("127.0.0.1", v.port))
            if i % 200 == 199:
                time.sleep(0.02)
        udp.close()
        report["mavlink_to_agents_s"] = time.monotonic() - t0
        t0 = time.monotonic()
        ks = wire_keys(m)
        with open_session(client_config([router])) as scope:
            for i in range(inputs):
                scope.session.put(ks[int(rng.integers(len(ks)))], wire_payload(rng))
                if i % 200 == 199:
                    time.sleep(0.02)
        report["zenoh_s"] = time.monotonic() - t0
        report["sent"] = {"mavlink_to_mocks": inputs, "mavlink_to_agents": inputs, "zenoh": inputs}
        mt = mission_time_reached(run_dir)  # how far the mission got while it was fuzzed
        report["mission_s_at_end_of_fuzz"] = None if mt is None else round(mt, 1)
        time.sleep(2.0)
        dead = [f"agent{v}" for v, pid in agents.items() if not Path(f"/proc/{pid}").exists()]
        dead += ["sim_bridge"] if not Path(f"/proc/{bridge}").exists() else []
        dead += ["ground station"] if proc.poll() is not None else []
        report["dead"] = dead
        subprocess.run([sys.executable, "-m", "ground_station", "abort", "--mission", m.name, "--router", router,
                        "--reason", "fuzz done"], cwd=REPO, capture_output=True, timeout=60)
        stdout, stderr = proc.communicate(timeout=180)
        report["run_exit"] = proc.returncode
        if proc.returncode != 0:
            report["run_error"] = stderr.strip().splitlines()[-1:] if stderr.strip() else []
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for pid in _pids(str(run_dir)):
            os.kill(pid, 9)
    summary = json.loads((run_dir / "summary.json").read_text()) if (run_dir / "summary.json").exists() else {}
    report["ground_station_dropped"] = summary.get("dropped_messages")
    report["lost_vehicles"] = summary.get("lost_vehicles")
    logs = {p.stem: p.read_text(errors="replace") for p in (run_dir / "logs").glob("*.log")}
    report["tracebacks"] = sorted(n for n, t in logs.items() if "Traceback" in t)
    for name, text in sorted(logs.items()):
        found = re.findall(r"(dropped at exit: .*|bridge counters at exit: .*)", text)
        if found:
            report[f"{name}_counted"] = found[-1][:600]
    failed = [name for name, bad in (
        ("dead", bool(report.get("dead"))),
        ("run_exit", report.get("run_exit") != 0),
        ("tracebacks", bool(report["tracebacks"])),
        ("lost_vehicles", report["lost_vehicles"] != []),
    ) if bad]
    report["failed_checks"] = failed
    report["ok"] = not failed
    return report


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m fuzz", description="structured fuzzing of a live mission")
    p.add_argument("--inputs", type=int, default=100_000, help="inputs per process type (default 100000)")
    p.add_argument("--seed", type=int, default=0)
    from ground_station.argtypes import out_path

    p.add_argument("--out", type=out_path, help="keep the run directory here (default: a temporary one)")
    a = p.parse_args(argv)
    if a.inputs < 1:
        print("error: --inputs: expected at least 1", file=sys.stderr)
        return 2
    try:
        with tempfile.TemporaryDirectory(prefix="fuzz-") as d:
            # absolute: the run it starts works in the repository, not here
            report = fuzz(a.inputs, a.seed, (a.out if a.out is not None else Path(d)).absolute())
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except OSError as e:
        if e.filename is None:
            raise
        print(f"error: --out {a.out}: {e.filename}: {e.strerror or e}", file=sys.stderr)
        return 2
    for k, v in report.items():
        print(f"{k}: {v}")
    if not report["ok"]:
        detail = {k: report.get(k) for k in report["failed_checks"]}
        if report.get("run_error"):
            detail["run_error"] = report["run_error"]
        print(f"error: fuzz: failed checks {report['failed_checks']}: {detail}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
