"""MockAutopilot itself: its construction (from arguments or a mission), lifecycle (socket
and threads) and the wall-clock tick that drives physics, failsafes, streams and truth.

The behaviour is split by concern into mixins, one module each: the MAVLink endpoint
(:mod:`.endpoint`), the command handlers (:mod:`.commands`), the vehicle state and physics
(:mod:`.vehicle`) and the telemetry streams (:mod:`.telemetry`). They share one object's
state, set up here, and one lock (``_lock``) held by every handler and tick.
"""

from __future__ import annotations

import logging
import math
import os
import socket
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

os.environ["MAVLINK20"] = "1"

from sim_bridge import failsafe  # noqa: E402
from sim_bridge.faults import Faults  # noqa: E402
from sim_bridge.flavours import FLAVOURS, Flavour  # noqa: E402
from sim_bridge.mock.commands import CommandHandlers  # noqa: E402
from sim_bridge.mock.endpoint import MavlinkEndpoint  # noqa: E402
from sim_bridge.mock.telemetry import TelemetryStreams  # noqa: E402
from sim_bridge.mock.vehicle import LANDED_ON_GROUND, Truth, VehicleSim  # noqa: E402
from sprayswarm import linkmodel, localframe  # noqa: E402
from sprayswarm import vehicle as vmodel  # noqa: E402
from sprayswarm.geo import GeoFrame  # noqa: E402
from sprayswarm.tlog import TlogWriter  # noqa: E402

log = logging.getLogger("sim_bridge.mock")  # one logger for the whole mock, as before the split

__all__ = ["MockAutopilot", "SpraySettings"]


@dataclass(frozen=True)
class SpraySettings:
    """Mission spray wire settings (duck-type compatible with ``config.Spray``)."""

    pwm_min_us: int = 1000
    pwm_max_us: int = 2000
    servo_output: int = 9
    actuator_index: int = 1
    px4_pump_output: int = 5


class MockAutopilot(MavlinkEndpoint, CommandHandlers, VehicleSim, TelemetryStreams):
    """One simulated vehicle (see :mod:`sim_bridge.mock`). Start with :meth:`start`, stop with
    :meth:`stop` (or use it as a context manager)."""

    def __init__(
        self,
        *,
        vehicle_id: int,
        flavour: str | Flavour,
        port: int,
        start_xy: tuple[float, float],
        geo: GeoFrame,
        params: vmodel.VehicleParams = vmodel.VehicleParams(pump_max_rate=10.0),
        sysid: int | None = None,
        component_id: int = 1,
        spray_cfg=SpraySettings(),
        tank_capacity: float = math.inf,
        climb_rate_mps: float = 5.0,
        battery_drain_pct_per_s: float = 0.05,
        clock: str = "realtime",
        physics_rate_hz: float = 50.0,
        prearm_delay_s: float | None = None,
        signing_key: bytes | None = None,
        tlog_path: str | Path | None = None,
        faults: Faults | None = None,
        truth_callback: Callable[[Truth], None] | None = None,
        host: str = "127.0.0.1",
        now: Callable[[], float] = time.monotonic,
    ):
        if clock not in ("realtime", "lockstep"):
            raise ValueError(f"clock: expected 'realtime' or 'lockstep', got {clock!r}")
        if isinstance(flavour, str):
            try:
                flavour = FLAVOURS[flavour]
            except KeyError:
                raise ValueError(f"flavour: expected one of {sorted(FLAVOURS)}, got {flavour!r}") from None
        if not 1 <= port <= 65535:
            raise ValueError(f"port: expected 1..65535, got {port}")
        if signing_key is not None and len(signing_key) != 32:
            raise ValueError(f"signing_key: expected 32 bytes, got {len(signing_key)}")
        self.vehicle_id = int(vehicle_id)
        self.flavour = flavour
        self.sysid = int(sysid if sysid is not None else vehicle_id)
        self.compid = int(component_id)
        self.port = int(port)
        self.host = host
        self.geo = geo
        self.params_vehicle = params
        self.spray_cfg = spray_cfg
        self.climb_rate_mps = float(climb_rate_mps)
        self.battery_drain = float(battery_drain_pct_per_s)
        self.clock = clock
        self.physics_rate_hz = float(physics_rate_hz)
        self.prearm_delay_s = flavour.prearm_delay_s if prearm_delay_s is None else float(prearm_delay_s)
        self.faults = faults or Faults()
        self.truth_callback = truth_callback
        self.truth_period_s = 0.05
        self._next_truth = 0.0
        self._now = now
        self.counters: Counter[str] = Counter()
        self._warned: set[str] = set()

        # Vehicle state
        self.start_xy = np.asarray(start_xy, dtype=float).reshape(2)
        self.origin_xy = linkmodel.vehicle_origin_xy(geo, self.start_xy)  # home (RTL), mission xy
        self.home_e7 = linkmodel.vehicle_origin_e7(geo, self.start_xy)
        self.origin_e7, self.home_ne = self.home_e7, (0.0, 0.0)  # the EKF origin, and home's x/y from it
        if self.faults.ekf_origin_offset_m != (0.0, 0.0):
            lf = localframe.for_flavour(flavour.name)
            h_lat, h_lon = self.home_e7[0] / 1e7, self.home_e7[1] / 1e7
            lat, lon = lf.to_latlon(h_lat, h_lon, *map(float, self.faults.ekf_origin_offset_m))
            self.origin_e7 = (round(lat * 1e7), round(lon * 1e7))
            n, e = lf.to_ne(self.origin_e7[0] / 1e7, self.origin_e7[1] / 1e7, h_lat, h_lon)
            self.home_ne = (float(np.float32(n)), float(np.float32(e)))
        self.state = vmodel.VehicleState.at_rest(self.start_xy.reshape(1, 2), tank_capacity)
        self.alt_m = 0.0
        self.target_xy = self.start_xy.copy()
        self.target_alt = 0.0
        self.armed = False
        self.mode = flavour.roles["initial"]
        self.landed_state = LANDED_ON_GROUND
        self.rtl_landing = False
        self.battery_pct = 100.0
        self.actuator = [-1.0] * 6
        self.servo_pwm = [0] * 16
        self.servo_pwm[spray_cfg.servo_output - 1 if spray_cfg.servo_output <= 16 else 0] = spray_cfg.pwm_min_us
        self.sprayer_running = False
        self.sprayer_state = {"spraying": False, "over_t": None, "under_t": None}
        self.spray_rate_actual = 0.0
        self.last_setpoint_t: float | None = None
        self.last_setpoint: tuple[np.ndarray, float | None] | None = None
        self.setpoints_received = 0
        self.last_gcs_heartbeat: float | None = None
        self.gcs_heard = False  # a GCS heartbeat has come (PX4 sends STATUSTEXT only then)
        self.gcs_failsafe = False
        self.orphaned = False
        """Lockstep: its agent is gone and the bridge steps it on the ground-station clock."""
        self._stages_announced: set[str] = set()  # start-up stages said (Flavour.stage_texts)
        self._health_announced: str | None = None  # the faults.health_failure already named
        self._params: dict[str, list] = {k: [float(v), t] for k, (v, t) in flavour.default_params(spray_cfg, tank_capacity).items()}
        # what a new link gets unasked; SET_MESSAGE_INTERVAL with interval 0 gives DEFAULT_INTERVALS_S
        self._intervals: dict[str, float | None] = dict(flavour.unasked_intervals_s)
        self.armed_at_s: float | None = None  # uptime when last armed
        self._next_due: dict[str, float] = {}
        self._next_due_mission: dict[str, float] = {}  # active lockstep: the same, in mission time

        # Lockstep
        self.lockstep_active = False
        self.period_s = 0.0
        self.tick = 0
        self.last_step_wall_s = -math.inf
        """Wall time of the last lockstep step (the streams' mission-time schedule runs while steps come)."""

        # I/O
        self._lock = threading.RLock()
        self._tx_lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._last_tick: float | None = None
        self._sock: socket.socket | None = None
        self._dest = (host, self.port)
        self._peers: set[tuple[str, int]] = set()
        self._delayed: list[tuple[float, int, bytes]] = []
        self._delayed_in: list[tuple[float, int, bytes]] = []
        self._rx_lock = threading.Lock()
        self._delay_seq = 0
        self._tlog = TlogWriter(tlog_path, append=False) if tlog_path else None
        self._open_mavlink(signing_key)
        self._t0 = self._now()
        self._handlers = self._handler_table()
        self._commands = self._command_table()
        self._producers = self._producer_table()

    # Construction from a mission ------------------------------------------------
    @classmethod
    def from_mission(cls, mission, vehicle_id: int, **kw) -> "MockAutopilot":
        """Build the mock of ``mission.vehicle(vehicle_id)``; ``kw`` overrides (clock, tlog_path, ...)."""
        from sprayswarm.signing import load_signing_key

        v = mission.vehicle(vehicle_id)
        vm = mission.vehicle_model
        params = vmodel.VehicleParams.from_mission(mission)
        args = dict(
            vehicle_id=v.id,
            flavour=v.flavour,
            port=v.port,
            start_xy=(v.start_east_m, v.start_north_m),
            geo=GeoFrame.from_mission(mission.geo),
            params=params,
            sysid=v.sysid,
            component_id=v.component_id,
            spray_cfg=mission.spray,
            tank_capacity=v.tank_capacity,
            climb_rate_mps=vm.climb_rate_mps,
            battery_drain_pct_per_s=vm.battery_drain_pct_per_s,
            clock=mission.run.clock,
            signing_key=load_signing_key(v.signing_key_file) if v.signing_key_file else None,
        )
        args.update(kw)
        mock = cls(**args)
        failsafe.apply_params(mock, {**failsafe.mission_params(mock.flavour.name, mission.spray, v.agent_system_id), **v.autopilot_params})
        return mock

    # Lifecycle -------------------------------------------------------------------
    def start(self, threads: bool = True) -> "MockAutopilot":
        """Open the socket and start the receive and physics threads. ``threads=False``: no
        threads, the socket non-blocking; a :class:`MockGroup` drives :meth:`receive_one` and
        :meth:`tick_once` instead."""
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((self.host, 0))
        self._sock.settimeout(0.05 if threads else 0.0)
        self._t0 = self._now()
        self._last_tick = self._now()
        for name, fn in (("rx", self._rx_loop), ("tick", self._tick_loop)) if threads else ():
            t = threading.Thread(target=fn, name=f"mock{self.vehicle_id}-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        log.info("mock %s (%s, sysid %d) streaming to %s:%d", self.vehicle_id, self.flavour.name, self.sysid, *self._dest)
        return self

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads.clear()
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        if self._tlog is not None:
            self._tlog.close()

    def __enter__(self) -> "MockAutopilot":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # The wall-clock tick ------------------------------------------------------------
    def _tick_loop(self) -> None:
        period = 1.0 / self.physics_rate_hz
        next_t = self._now()
        while not self._stop.is_set():
            self.tick_once(self._now())
            next_t += period
            self._stop.wait(max(0.0, next_t - self._now()))
            if self._now() - next_t > 1.0:
                next_t = self._now()

    def tick_once(self, now: float) -> None:
        """One wall-clock tick: physics since the last one, failsafe timers, streams and (real
        time) the truth. Never raises: a failure is counted and logged once per kind."""
        dt = now - self._last_tick if self._last_tick is not None else 0.0
        self._last_tick = now
        try:
            with self._lock:
                if dt > 0:
                    self._physics(dt)
                self.flavour.on_tick(self, self.clock_s())
                failsafe.on_tick(self)
                self._announce()
                self._telemetry(now)
                if self.clock != "lockstep" and now >= self._next_truth:
                    # real-time: the true state at the physics rate's truth cadence
                    self._next_truth = max(self._next_truth + self.truth_period_s, now - self.truth_period_s)
                    self.tick += 1
                    self._publish_truth()
            self._flush_delayed(now)
        except Exception as e:  # noqa: BLE001
            self.counters["tick_error"] += 1
            if f"tick:{type(e).__name__}" not in self._warned:
                self._warned.add(f"tick:{type(e).__name__}")
                log.exception("mock %d: tick failed (further %s not logged)", self.vehicle_id, type(e).__name__)
