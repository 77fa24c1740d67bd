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
* one "agent" process per UAV (or, with ``hosts``, that many agent processes of several
  agents each on one shared session, :class:`onboard.bus.SharedSession`, their ticks stepped
  by one :class:`onboard.steps.HostLoop` and their UDP replies read by one receiver thread,
  as ``run``'s agent hosts; ``threads``: a thread an agent, as ``run.host_loop =
  "threads"``), a Zenoh client: on the tick's clock it waits for the tiles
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

from .common import REPO, failed_row, load_avg, median, percentile, proc_cpu_s

__all__ = ["floor_row", "floor_latency_row"]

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
        self._watch: tuple[str, int, int, object] | None = None  # (kind, tick, count, wake) of a host loop's wait

    def add(self, kind: str, tick: int) -> None:
        with self.cond:
            n = self.seen.get((kind, tick), 0) + 1
            self.seen[(kind, tick)] = n
            self.cond.notify_all()
            w = self._watch
            if w is not None and w[0] == kind and w[1] == tick and n >= w[2]:
                self._watch = None
                w[3]()

    def watch(self, kind: str, tick: int, count: int, wake) -> bool:
        """Whether ``count`` messages of ``(kind, tick)`` came (then they are taken, as by
        :meth:`wait`); if not, ``wake()`` is called once they have (``wake`` None: not)."""
        with self.cond:
            if self.seen.get((kind, tick), 0) >= count:
                self.seen.pop((kind, tick), None)
                self._watch = None
                return True
            self._watch = None if wake is None else (kind, tick, count, wake)
            return False

    def wait(self, kind: str, tick: int, count: int, timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while self.seen.get((kind, tick), 0) < count:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"floor: {kind} of tick {tick}: {self.seen.get((kind, tick), 0)} of {count}")
                self.cond.wait(left)
            self.seen.pop((kind, tick), None)


class _Count:
    """:meth:`_Waiter.wait` as a step of :mod:`onboard.steps` (its value: whether they came)."""

    def __init__(self, w: _Waiter, kind: str, tick: int, count: int, timeout_s: float = 30.0):
        self.w, self.kind, self.tick, self.count, self.timeout_s = w, kind, tick, count, timeout_s
        self.deadline = time.monotonic() + timeout_s

    def attempt(self, wake):
        late = time.monotonic() >= self.deadline
        got = self.w.watch(self.kind, self.tick, self.count, None if late else wake)
        return got or late, got

    def block(self) -> bool:
        self.w.wait(self.kind, self.tick, self.count, self.timeout_s)
        return True


def _need(w: _Waiter, kind: str, tick: int, count: int, timeout_s: float = 30.0):
    if not (yield _Count(w, kind, tick, count, timeout_s)):
        raise TimeoutError(f"floor: {kind} of tick {tick}: fewer than {count}")


def _subscriber(scope, key: str, cls, w: _Waiter, kind: str, skip_vid: int | None = None) -> None:
    def cb(sample):
        msg = wire.decode(sample.payload.to_bytes(), expected=cls)
        if skip_vid is None or getattr(msg, "vehicle_id", None) != skip_vid:
            w.add(kind, msg.tick)
    scope.subscriber(key, cb)


def _on(w: _Waiter, kind: str, skip_vid: int | None = None):
    """A bus handler (the message is already decoded, once for the whole host)."""
    def handler(msg):
        if skip_vid is None or getattr(msg, "vehicle_id", None) != skip_vid:
            w.add(kind, msg.tick)
    return handler


def _host(args) -> int:
    """Several floor agents in one process, on one shared Zenoh session (the layout of
    ``onboard.host``, with its :class:`onboard.bus.SharedSession`)."""
    from onboard.bus import SharedSession
    from sprayswarm.vehicle_ids import parse_ids

    vids = parse_ids(args.vids)
    ports = [int(p) for p in args.udp_ports.split(",")]
    codes: dict[int, int] = {}
    with open_session(client_config([args.router])) as scope:
        shared = SharedSession(scope, shared=len(vids) > 1)
        loop = rx = None
        if args.loop and len(vids) > 1:  # run's agent hosts: one loop thread, one UDP receiver thread
            from onboard.steps import HostLoop

            loop, rx = HostLoop("floor-loop"), _Replies(args.realtime)

        def one(vid, port):
            try:
                codes[vid] = _agent(args, vid, port, shared.view(), loop, rx)
            except Exception as e:  # noqa: BLE001 - the parent sees the exit code
                print(f"floor agent {vid}: {type(e).__name__}: {e}", file=sys.stderr, flush=True)
                codes[vid] = 1
        threads = [threading.Thread(target=one, args=(v, p), daemon=True) for v, p in zip(vids, ports)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        if rx is not None:
            rx.stop()
    return max(codes.values(), default=1)


class _Replies:
    """The host loop's floor: one thread reads every agent's UDP socket (as the MAVLink
    receiver reads every link of a host) and counts the replies into its waiter (real time:
    drops them, the telemetry stream)."""

    def __init__(self, realtime: bool):
        self.realtime = realtime
        self.sel = selectors.DefaultSelector()
        self.running = True
        self.thread = threading.Thread(target=self._run, name="floor-rx", daemon=True)
        self.thread.start()

    def add(self, udp, w: _Waiter) -> None:
        udp.setblocking(False)
        self.sel.register(udp, selectors.EVENT_READ, w)  # (epoll takes it while the thread selects)

    def remove(self, udp) -> None:
        self.sel.unregister(udp)

    def stop(self) -> None:
        self.running = False
        self.thread.join(2.0)

    def _run(self) -> None:
        while self.running:
            if not self.sel.get_map():
                time.sleep(0.05)
                continue
            for key, _ in self.sel.select(0.05):
                try:
                    key.fileobj.recv(512)
                except OSError:  # (unregistered and closed meanwhile)
                    continue
                if not self.realtime:
                    key.data.add("reply", 0)


def _agent(args, vid: int, udp_port: int, bus, loop=None, rx: "_Replies | None" = None) -> int:
    n = args.n
    w = _Waiter()
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    udp.settimeout(30.0)
    bridge = ("127.0.0.1", udp_port)
    out = bytes(DATAGRAM_OUT)
    try:
        bus.subscriber(f"{NS}/clock", wire.ClockTick, _on(w, "clock"))
        bus.subscriber(f"{NS}/tile/*", wire.SensorBatch, _on(w, "tile"))
        bus.subscriber(f"{NS}/uav/*/state", wire.UavState, _on(w, "state", skip_vid=vid))
        bus.subscriber(f"{NS}/uav/*/cell", wire.UavCell, _on(w, "cell", skip_vid=vid))
        pub_state = bus.publisher(f"{NS}/uav/{vid}/state")
        pub_cell = bus.publisher(f"{NS}/uav/{vid}/cell")
        pub_ready = bus.publisher(f"{NS}/ready/{vid}")
        udp.sendto(b"hello", bridge)  # the bridge learns this agent's address
        udp.recv(64)
        time.sleep(1.0)  # every declaration reaches the router
        pub_ready.put(b"1")
        if loop is not None:
            rx.add(udp, w)
            try:
                steps = (_realtime_steps(args, vid, w, udp, bridge, pub_state, pub_cell, bus) if args.realtime
                         else _lockstep_steps(args, vid, w, udp, bridge, pub_state, pub_cell))
                return loop.run(steps, f"floor{vid}")
            finally:
                rx.remove(udp)
        if args.realtime:
            return _agent_realtime(args, vid, w, udp, bridge, pub_state, pub_cell, bus)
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
    finally:
        bus.close()
        udp.close()
    return 0


def _cell(vid: int, k: int) -> bytes:
    return wire.encode(wire.UavCell(vehicle_id=vid, tick=k, t_s=k * PERIOD_S, p_total=0.5, centroid_east_m=0.5,
                                    centroid_north_m=0.5, mean_concentration=0.1, in_area=True, sprayed_total=0.0))


def _state(vid: int, k: int) -> bytes:
    return wire.encode(wire.UavState(vehicle_id=vid, tick=k, t_s=k * PERIOD_S, east_m=0.5, north_m=0.5, alt_m=2.0,
                                     vel_east_mps=0.0, vel_north_mps=0.0))


def _lockstep_steps(args, vid: int, w: _Waiter, udp, bridge, pub_state, pub_cell):
    """The lockstep agent of :func:`_agent` as steps, for the host loop (its replies counted
    by the host's :class:`_Replies`)."""
    out = bytes(DATAGRAM_OUT)
    for k in range(args.ticks):
        yield from _need(w, "clock", k, 1)
        yield from _need(w, "tile", k, TILES)
        if k:
            yield from _need(w, "state", k, args.n - 1)
        pub_cell.put(_cell(vid, k))
        yield from _need(w, "cell", k, args.n - 1)
        udp.sendto(out, bridge)
        yield from _need(w, "reply", 0, len(REPLIES))
        pub_state.put(_state(vid, k + 1))
    return 0


def _realtime_steps(args, vid: int, w: _Waiter, udp, bridge, pub_state, pub_cell, bus):
    """The real-time agent of :func:`_agent_realtime` as steps (the host drains the stream)."""
    pub_status = bus.publisher(f"{NS}/uav/{vid}/status")
    out = bytes(DATAGRAM_OUT)
    for k in range(args.ticks):
        yield from _need(w, "clock", k, 1)
        udp.sendto(out, bridge)
        pub_status.put(_status(vid, k))
        pub_state.put(_state(vid, k))
        pub_cell.put(_cell(vid, k))
    return 0


def _status(vid: int, k: int) -> bytes:
    return wire.encode(wire.UavStatus(vehicle_id=vid, tick=k, t_s=k * PERIOD_S, mode="OFFBOARD", armed=True,
                                      battery_pct=90.0, spray_rate=0.1, tank_left=1.0, setpoint_east_m=0.5,
                                      setpoint_north_m=0.5, controller_mode=1, link_age_s=0.0, failsafe=""))


def _agent_realtime(args, vid: int, w: _Waiter, udp, bridge, pub_state, pub_cell, bus) -> int:
    """Real time: nothing waits but for the clock. Setpoint datagram, then ``UavStatus``, then
    state and cell for the others; a thread drains the telemetry stream."""
    pub_status = bus.publisher(f"{NS}/uav/{vid}/status")
    udp.settimeout(0.5)
    stop = threading.Event()

    def drain():
        while not stop.is_set():
            try:
                udp.recv(512)
            except OSError:
                continue
    threading.Thread(target=drain, daemon=True).start()
    out = bytes(DATAGRAM_OUT)
    for k in range(args.ticks):
        w.wait("clock", k, 1, timeout_s=30.0)
        udp.sendto(out, bridge)
        pub_status.put(_status(vid, k))
        pub_state.put(wire.encode(wire.UavState(vehicle_id=vid, tick=k, t_s=k * PERIOD_S, east_m=0.5, north_m=0.5,
                                                alt_m=2.0, vel_east_mps=0.0, vel_north_mps=0.0)))
        pub_cell.put(wire.encode(wire.UavCell(vehicle_id=vid, tick=k, t_s=k * PERIOD_S, p_total=0.5,
                                              centroid_east_m=0.5, centroid_north_m=0.5, mean_concentration=0.1,
                                              in_area=True, sprayed_total=0.0)))
    stop.set()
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
    agents: dict[int, tuple] = {}
    stream_s = 1.0 / 20.0  # real time: LOCAL_POSITION_NED and GLOBAL_POSITION_INT at 20 Hz each
    next_stream = time.monotonic()
    with open_session(client_config([args.router])) as scope:
        pubs = {vid: scope.publisher(f"{NS}/uav/{vid}/truth") for vid in socks}
        done = 0
        deadline = time.monotonic() + 30.0 + args.ticks * PERIOD_S
        while done < args.n and time.monotonic() < deadline:
            if args.realtime and time.monotonic() >= next_stream:
                next_stream += stream_s
                for vid, addr in agents.items():
                    for r in replies[1:]:
                        socks[vid].sendto(r, addr)
            for key, _ in sel.select(stream_s / 4 if args.realtime else 30.0):
                vid = key.data
                data, addr = key.fileobj.recvfrom(512)
                if data == b"hello":
                    agents[vid] = addr
                    key.fileobj.sendto(b"ok", addr)
                    continue
                for r in replies[:1] if args.realtime else replies:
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


def _tiles() -> list[tuple[int, tuple[int, ...]]]:
    """(tile, sensor ids) of the 2 × 2 tiles."""
    per = math.ceil(SENSORS / TILES)
    return [(c, tuple(range(c * per, min(SENSORS, (c + 1) * per)))) for c in range(TILES)]


def _cpu_now(procs: list[subprocess.Popen]) -> float | None:
    """CPU seconds used so far by this process and ``procs`` (None if any is unreadable)."""
    parts = [proc_cpu_s(p.pid) for p in procs]
    return None if None in parts else time.process_time() + sum(parts)


def _run_floor(n_uav: int, ticks: int, realtime: bool, hosts: int | None = None, threads: bool = False
               ) -> tuple[list[float], list[float], float | None]:
    """One floor run: (tick completion stamps, lockstep) or (sensor-to-status latencies in
    ms, real time), and the CPU seconds every floor process used between the first and the
    last tick stamp. Children are killed on the way out, whatever happened."""
    port = free_tcp_port()
    router = f"tcp/127.0.0.1:{port}"
    procs: list[subprocess.Popen] = []
    w = _Waiter()
    sent: dict[int, float] = {}
    lat_ms: list[float] = []
    lock = threading.Lock()
    cpu: list[float | None] = []

    def on_status(sample):
        st = wire.decode(sample.payload.to_bytes(), expected=wire.UavStatus)
        now = time.monotonic()
        with lock:
            if st.tick in sent:
                lat_ms.append((now - sent[st.tick]) * 1e3)

    try:
        with open_session(router_config([router])) as scope:
            _subscriber(scope, f"{NS}/uav/*/truth", wire.VehicleTruth, w, "truth")
            scope.subscriber(f"{NS}/uav/*/status", on_status)
            ready = _Waiter()
            scope.subscriber(f"{NS}/ready/*", lambda s: ready.add("ready", 0))
            common = ["--router", router, "--n", str(n_uav), "--ticks", str(ticks), *(["--realtime"] if realtime else [])]
            bridge = subprocess.Popen([sys.executable, "-m", "benchmarks.floor", "bridge", *common], cwd=REPO,
                                      stdout=subprocess.PIPE, text=True)
            procs.append(bridge)
            ports = bridge.stdout.readline().strip().split(",")  # one line, or "" if it died
            if len(ports) != n_uav:
                raise RuntimeError(f"floor bridge gave no ports (exit {bridge.poll()})")
            n_proc = n_uav if hosts is None else min(hosts, n_uav)
            for h in range(n_proc):  # contiguous blocks of vehicles, as onboard.host.host_groups cuts them
                lo, hi = h * n_uav // n_proc, (h + 1) * n_uav // n_proc
                procs.append(subprocess.Popen([sys.executable, "-m", "benchmarks.floor", "agent",
                                               "--vids", f"{lo + 1}-{hi}", "--udp-ports", ",".join(ports[lo:hi]),
                                               *common, *(["--threads"] if threads else [])], cwd=REPO))
            ready.wait("ready", 0, n_uav, timeout_s=60.0)
            pubs = {c: scope.publisher(f"{NS}/tile/{c}", remote_only=True) for c in range(TILES)}
            clock = scope.publisher(f"{NS}/clock", remote_only=True)
            tiles = _tiles()
            stamps = []
            wall0 = time.monotonic()
            for k in range(ticks):
                t = k * PERIOD_S
                if realtime:
                    time.sleep(max(0.0, wall0 + t - time.monotonic()))
                    with lock:
                        sent[k] = time.monotonic()
                for c, ids in tiles:
                    pubs[c].put(wire.encode(wire.SensorBatch(tick=k, t_s=t, tile=c, sensor_ids=ids,
                                                             values=tuple(0.01 * i for i in range(len(ids))))))
                clock.put(wire.encode(wire.ClockTick(tick=k, t_s=t, period_s=PERIOD_S,
                                                     mode="realtime" if realtime else "lockstep",
                                                     phase="sense", silent=())))
                if not realtime:
                    w.wait("truth", k + 1, n_uav)
                stamps.append(time.monotonic())
                if k in (0, ticks - 1):
                    cpu.append(_cpu_now(procs))
            if realtime:
                time.sleep(0.5)  # the last statuses
        for p in procs:
            if p.wait(timeout=30) != 0:
                raise RuntimeError(f"floor child exited with {p.returncode}")
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    used = None if len(cpu) != 2 or None in cpu else cpu[1] - cpu[0]
    return stamps, lat_ms, used


def _layout(hosts: int | None, threads: bool) -> str:
    return "per_vehicle" if hosts is None else f"{hosts} agent hosts" + (", a thread an agent" if threads else "")


def floor_row(n_uav: int = 4, ticks: int = 200, hosts: int | None = None, threads: bool = False) -> dict:
    """The transport-floor lockstep speed for ``n_uav`` agents over ``ticks`` ticks, one
    process per agent or in ``hosts`` agent hosts (their agents on one host loop, as ``run``'s;
    ``threads``: on a thread each)."""
    layout = _layout(hosts, threads)
    name = f"transport floor (no work), {n_uav} UAVs, tiles 2x2, {layout}"
    base = {"table": "lockstep speed (simulated s per wall s, ticks only)", "benchmark": name, "n_uav": n_uav,
            "sim_s": ticks * PERIOD_S}
    try:
        stamps, _, cpu_s = _run_floor(n_uav, ticks, realtime=False, hosts=hosts, threads=threads)
    except Exception as e:  # noqa: BLE001 - reported as a failed row
        return failed_row(name, e, **{k: v for k, v in base.items() if k != "benchmark"})
    gaps = [b - a for a, b in zip(stamps, stamps[1:])]
    span = stamps[-1] - stamps[0]
    return {**base, "runs": 1, "ticks": ticks, "x_real_time": (ticks - 1) * PERIOD_S / span,
            "tick_median_ms": median(gaps) * 1e3,
            "cpu_ms_per_tick": None if cpu_s is None else cpu_s / (ticks - 1) * 1e3,
            "cores_used": None if cpu_s is None else cpu_s / span, "load_avg": load_avg(),
            "target": "(the ceiling: no work)", "met": None}


def floor_latency_row(n_uav: int = 16, ticks: int = 100, hosts: int | None = None, threads: bool = False) -> dict:
    """The transport-floor sensor-to-status latency in real time (the burst of every agent
    answering one tick's readings at once, with a 20 Hz telemetry stream per vehicle)."""
    layout = _layout(hosts, threads)
    name = f"transport floor (no work), realtime, {n_uav} UAVs, tiles 2x2, {layout}"
    base = {"table": "real-time sensor-to-setpoint latency", "benchmark": name, "n_uav": n_uav,
            "sim_s": ticks * PERIOD_S}
    try:
        _, lat, _ = _run_floor(n_uav, ticks, realtime=True, hosts=hosts, threads=threads)
        if not lat:
            raise RuntimeError("no status matched a published tick")
    except Exception as e:  # noqa: BLE001 - reported as a failed row
        return failed_row(name, e, **{k: v for k, v in base.items() if k != "benchmark"})
    return {**base, "ticks": ticks, "samples": len(lat), "latency_median_ms": median(lat),
            "latency_p99_ms": percentile(lat, 99), "load_avg": load_avg(),
            "target": "(the floor: no work)", "met": None}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.floor")
    ap.add_argument("role", choices=["agent", "bridge", "run"])
    ap.add_argument("--router", default="")
    ap.add_argument("--n", type=int, default=4)
    ap.add_argument("--ticks", type=int, default=200)
    ap.add_argument("--udp-ports", default="", help="agent: the bridge's UDP port for each of --vids")
    ap.add_argument("--vids", default="1", help="agent: the vehicle ids this agent process hosts, e.g. 1-8")
    ap.add_argument("--hosts", type=int, default=None, help="run: agent hosts (default: one process per agent)")
    ap.add_argument("--realtime", action="store_true", help="the real-time pattern (run: the latency row)")
    ap.add_argument("--threads", dest="loop", action="store_false",
                    help="agent: each hosted agent on a thread of its own (default: one host loop, as run's hosts)")
    args = ap.parse_args(argv)
    if args.role == "run":
        print((floor_latency_row if args.realtime else floor_row)(args.n, args.ticks, args.hosts))
        return 0
    return (_host if args.role == "agent" else _bridge)(args)


if __name__ == "__main__":
    sys.exit(main())
