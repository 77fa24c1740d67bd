"""The transport floor of a distributed lockstep tick: the same processes and messages as
``ground_station run``, with no work in them.

It answers: how fast could a lockstep tick go on this machine if the plume, the controller,
pymavlink and the mock's physics cost nothing? The topology and every message of a real
4-UAV tick (``sensors.transport = "tiles"``, 2 × 2 tiles) are kept:

* this process hosts the Zenoh router (router mode) and, per tick, publishes four
  ``SensorBatch`` tiles of the paper's 29 × 29 mesh and a ``ClockTick``, then waits for
  every ``VehicleTruth``;
* one "bridge" process holds a UDP socket per vehicle; a datagram from an agent is answered
  with three (COMMAND_ACK, GLOBAL_POSITION_INT, LOCAL_POSITION_NED sized) and a
  ``VehicleTruth`` on Zenoh;
* one "agent" process per UAV, a Zenoh client: on the tick's clock it waits for the tiles
  and its neighbours' states, publishes its ``UavCell``, waits for theirs, sends one
  datagram (COMMAND_LONG + SET_POSITION_TARGET_LOCAL_NED sized), waits for the replies and
  publishes the next tick's ``UavState``.

Messages are real ``sprayswarm.wire`` messages, encoded and decoded (validated) as in the
stack; MAVLink frames are pre-built bytes of the right sizes (no pymavlink per tick).
Speed = ``(ticks − 1) · 0.1 s / wall``, as in :mod:`benchmarks.distributed`.

Subprocess roles: ``python -m benchmarks.floor agent|bridge ...`` (started by :func:`floor_row`).
"""

from __future__ import annotations

import argparse
import math
import selectors
import socket
import subprocess
import sys
import threading
import time

from sprayswarm import wire
from sprayswarm.zenoh_conf import client_config, free_tcp_port, open_session, router_config

from .common import REPO, failed_row, load_avg, median

__all__ = ["floor_row"]

PERIOD_S = 0.1
NS = "bench-floor"
SENSORS = 29 * 29
TILES = 4
DATAGRAM_OUT = 33 + 53 + 2 * 12  # COMMAND_LONG + SET_POSITION_TARGET_LOCAL_NED, MAVLink 2 framing
REPLIES = (10 + 12, 28 + 12, 28 + 12)  # COMMAND_ACK, GLOBAL_POSITION_INT, LOCAL_POSITION_NED


class _Waiter:
    """Counts messages per tick and wakes the one waiter when its count is reached."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.seen: dict[tuple[str, int], int] = {}

    def add(self, kind: str, tick: int) -> None:
        with self.cond:
            n = self.seen.get((kind, tick), 0) + 1
            self.seen[(kind, tick)] = n
            self.cond.notify_all()

    def wait(self, kind: str, tick: int, count: int, timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while self.seen.get((kind, tick), 0) < count:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"floor: {kind} of tick {tick}: {self.seen.get((kind, tick), 0)} of {count}")
                self.cond.wait(left)
            self.seen.pop((kind, tick), None)


def _subscriber(scope, key: str, cls, w: _Waiter, kind: str, skip_vid: int | None = None) -> None:
    def cb(sample):
        msg = wire.decode(sample.payload.to_bytes(), expected=cls)
        if skip_vid is None or getattr(msg, "vehicle_id", None) != skip_vid:
            w.add(kind, msg.tick)
    scope.subscriber(key, cb)


def _agent(args) -> int:
    vid, n = args.vid, args.n
    w = _Waiter()
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    udp.settimeout(30.0)
    bridge = ("127.0.0.1", args.udp_port)
    out = bytes(DATAGRAM_OUT)
    with open_session(client_config([args.router])) as scope:
        _subscriber(scope, f"{NS}/clock", wire.ClockTick, w, "clock")
        _subscriber(scope, f"{NS}/tile/*", wire.SensorBatch, w, "tile")
        _subscriber(scope, f"{NS}/uav/*/state", wire.UavState, w, "state", skip_vid=vid)
        _subscriber(scope, f"{NS}/uav/*/cell", wire.UavCell, w, "cell", skip_vid=vid)
        pub_state = scope.publisher(f"{NS}/uav/{vid}/state", remote_only=True)
        pub_cell = scope.publisher(f"{NS}/uav/{vid}/cell", remote_only=True)
        pub_ready = scope.publisher(f"{NS}/ready/{vid}")
        udp.sendto(b"hello", bridge)  # the bridge learns this agent's address
        udp.recv(64)
        time.sleep(1.0)  # every declaration reaches the router
        pub_ready.put(b"1")
        for k in range(args.ticks):
            w.wait("clock", k, 1)
            w.wait("tile", k, TILES)
            if k:
                w.wait("state", k, n - 1)
            pub_cell.put(wire.encode(wire.UavCell(vehicle_id=vid, tick=k, t_s=k * PERIOD_S, p_total=0.5,
                                                  centroid_east_m=0.5, centroid_north_m=0.5, mean_concentration=0.1,
                                                  in_area=True, sprayed_total=0.0)))
            w.wait("cell", k, n - 1)
            udp.sendto(out, bridge)
            for _ in REPLIES:
                udp.recv(512)
            pub_state.put(wire.encode(wire.UavState(vehicle_id=vid, tick=k + 1, t_s=(k + 1) * PERIOD_S, east_m=0.5,
                                                    north_m=0.5, alt_m=2.0, vel_east_mps=0.0, vel_north_mps=0.0)))
    return 0


def _bridge(args) -> int:
    sel = selectors.DefaultSelector()
    socks = {}
    for vid in range(1, args.n + 1):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        sel.register(s, selectors.EVENT_READ, vid)
        socks[vid] = s
    print(",".join(str(s.getsockname()[1]) for s in socks.values()), flush=True)  # the parent hands them out
    replies = [bytes(r) for r in REPLIES]
    ticks = dict.fromkeys(socks, 0)
    with open_session(client_config([args.router])) as scope:
        pubs = {vid: scope.publisher(f"{NS}/uav/{vid}/truth") for vid in socks}
        done = 0
        while done < args.n:
            for key, _ in sel.select(30.0):
                vid = key.data
                data, addr = key.fileobj.recvfrom(512)
                if data == b"hello":
                    key.fileobj.sendto(b"ok", addr)
                    continue
                for r in replies:
                    key.fileobj.sendto(r, addr)
                k = ticks[vid]
                ticks[vid] = k + 1
                pubs[vid].put(wire.encode(wire.VehicleTruth(vehicle_id=vid, tick=k + 1, t_s=(k + 1) * PERIOD_S,
                                                            east_m=0.5, north_m=0.5, alt_m=2.0, vel_east_mps=0.0,
                                                            vel_north_mps=0.0, spray_rate=0.0, sprayed_total=0.0,
                                                            tank_left=1.0)))
                if k + 1 == args.ticks:
                    done += 1
    return 0


def _tiles() -> list[wire.SensorBatch]:
    per = math.ceil(SENSORS / TILES)
    return [(c, tuple(range(c * per, min(SENSORS, (c + 1) * per)))) for c in range(TILES)]


def floor_row(n_uav: int = 4, ticks: int = 200) -> dict:
    """The transport-floor speed for ``n_uav`` agents over ``ticks`` lockstep ticks."""
    name = f"transport floor (no work), {n_uav} UAVs, tiles 2x2"
    base = {"table": "lockstep speed (simulated s per wall s, ticks only)", "benchmark": name, "n_uav": n_uav,
            "sim_s": ticks * PERIOD_S}
    port = free_tcp_port()
    router = f"tcp/127.0.0.1:{port}"
    procs: list[subprocess.Popen] = []
    w = _Waiter()
    try:
        with open_session(router_config([router])) as scope:
            _subscriber(scope, f"{NS}/uav/*/truth", wire.VehicleTruth, w, "truth")
            ready = _Waiter()
            scope.subscriber(f"{NS}/ready/*", lambda s: ready.add("ready", 0))
            common = ["--router", router, "--n", str(n_uav), "--ticks", str(ticks)]
            bridge = subprocess.Popen([sys.executable, "-m", "benchmarks.floor", "bridge", *common], cwd=REPO,
                                      stdout=subprocess.PIPE, text=True)
            procs.append(bridge)
            ports = bridge.stdout.readline().strip().split(",")  # one line, or "" if it died
            if len(ports) != n_uav:
                raise RuntimeError(f"floor bridge gave no ports (exit {bridge.poll()})")
            for vid, udp in zip(range(1, n_uav + 1), ports):
                procs.append(subprocess.Popen([sys.executable, "-m", "benchmarks.floor", "agent", "--vid", str(vid),
                                               "--udp-port", udp, *common], cwd=REPO))
            ready.wait("ready", 0, n_uav, timeout_s=60.0)
            pubs = {c: scope.publisher(f"{NS}/tile/{c}", remote_only=True) for c in range(TILES)}
            clock = scope.publisher(f"{NS}/clock", remote_only=True)
            tiles = _tiles()
            stamps = []
            for k in range(ticks):
                t = k * PERIOD_S
                for c, ids in tiles:
                    pubs[c].put(wire.encode(wire.SensorBatch(tick=k, t_s=t, tile=c, sensor_ids=ids,
                                                             values=tuple(0.01 * i for i in range(len(ids))))))
                clock.put(wire.encode(wire.ClockTick(tick=k, t_s=t, period_s=PERIOD_S, mode="lockstep",
                                                     phase="sense", silent=())))
                w.wait("truth", k + 1, n_uav)
                stamps.append(time.monotonic())
        for p in procs:
            if p.wait(timeout=30) != 0:
                raise RuntimeError(f"floor child exited with {p.returncode}")
    except Exception as e:  # noqa: BLE001 - reported as a failed row
        return failed_row(name, e, **{k: v for k, v in base.items() if k != "benchmark"})
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    gaps = [b - a for a, b in zip(stamps, stamps[1:])]
    return {**base, "runs": 1, "ticks": ticks, "x_real_time": (ticks - 1) * PERIOD_S / (stamps[-1] - stamps[0]),
            "tick_median_ms": median(gaps) * 1e3, "load_avg": load_avg(),
            "target": "(the ceiling: no work)", "met": None}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.floor")
    ap.add_argument("role", choices=["agent", "bridge", "run"])
    ap.add_argument("--router", default="")
    ap.add_argument("--n", type=int, default=4)
    ap.add_argument("--ticks", type=int, default=200)
    ap.add_argument("--udp-port", type=int, default=0, help="agent: the bridge's UDP port for this vehicle")
    ap.add_argument("--vid", type=int, default=1)
    args = ap.parse_args(argv)
    if args.role == "run":
        print(floor_row(args.n, args.ticks))
        return 0
    return (_agent if args.role == "agent" else _bridge)(args)


if __name__ == "__main__":
    sys.exit(main())
