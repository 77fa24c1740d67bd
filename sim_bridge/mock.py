"""MockAutopilot: one simulated vehicle speaking real MAVLink 2 on its own UDP socket.

Following the PX4 SITL convention the mock *sends to* ``127.0.0.1:<port>``
(vehicle ``i`` to ``14540+i``), so a ground station listening with
``udpin:127.0.0.1:<port>`` (pymavlink) or ``udpin://127.0.0.1:<port>`` (MAVSDK)
reaches it, and it answers whoever talks back to its socket.

What differs between PX4 and ArduPilot lives in :mod:`sim_bridge.flavours`.
Horizontal dynamics, pump and tank use :func:`sprayswarm.vehicle.step`, the same
function as the in-process ``sim``; the wire codecs are :mod:`sprayswarm.linkmodel`.

Clock modes:
- ``"realtime"``: a physics thread steps at ``physics_rate_hz`` with wall ``dt``.
- ``"lockstep"``: pre-flight and takeoff run in wall time with the horizontal state
  frozen at the start position; after :meth:`MockAutopilot.begin_lockstep` mission
  time starts at 0 and the horizontal state advances by exactly one
  ``vehicle.step(..., period_s, ...)`` per setpoint stamped with the current mission
  time (``time_boot_ms == round(tick*period_s*1000)``). Only RTL flies horizontally
  in wall time (the end-of-mission return).
"""

from __future__ import annotations

import heapq
import logging
import math
import os
import selectors
import socket
import struct
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import ardupilotmega as mav  # noqa: E402

from sim_bridge import failsafe  # noqa: E402
from sim_bridge.faults import Faults  # noqa: E402
from sim_bridge.flavours import FLAVOURS, Z_MASK, Flavour  # noqa: E402
from sprayswarm import linkmodel  # noqa: E402
from sprayswarm import vehicle as vmodel  # noqa: E402
from sprayswarm.geo import GeoFrame  # noqa: E402
from sprayswarm.signing import SIGNING_EPOCH_S, enable_signing, signing_timestamp_now  # noqa: E402,F401 - re-exported

log = logging.getLogger(__name__)

__all__ = ["MockAutopilot", "MockGroup", "Truth", "SIGNING_EPOCH_S", "signing_timestamp_now", "SpraySettings"]

LANDED_ON_GROUND = mav.MAV_LANDED_STATE_ON_GROUND
LANDED_IN_AIR = mav.MAV_LANDED_STATE_IN_AIR
LANDED_TAKEOFF = mav.MAV_LANDED_STATE_TAKEOFF
LANDED_LANDING = mav.MAV_LANDED_STATE_LANDING
OFFBOARD_TAKEOFF_MIN_M = 0.3
"""PX4 takes off in OFFBOARD when the setpoint is this much above the vehicle (m)."""
FORCE_DISARM_MAGIC = 21196

SENSORS = (
    mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mav.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mav.MAV_SYS_STATUS_SENSOR_GPS
    | mav.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mav.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mav.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mav.MAV_SYS_STATUS_AHRS
    | mav.MAV_SYS_STATUS_SENSOR_BATTERY
    | mav.MAV_SYS_STATUS_PREARM_CHECK
)

GLOBAL_FRAMES_AMSL = {mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT}
GLOBAL_FRAMES_REL = {
    mav.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    mav.MAV_FRAME_GLOBAL_TERRAIN_ALT,
    mav.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
}


@dataclass(frozen=True)
class SpraySettings:
    """Mission spray wire settings (duck-type compatible with ``config.Spray``)."""

    pwm_min_us: int = 1000
    pwm_max_us: int = 2000
    servo_output: int = 9
    actuator_index: int = 1
    px4_pump_output: int = 5


@dataclass(frozen=True)
class Truth:
    """Ground truth of one vehicle after one lockstep tick (fields of ``wire.VehicleTruth``)."""

    vehicle_id: int
    tick: int
    t_s: float
    east_m: float
    north_m: float
    alt_m: float
    vel_e: float
    vel_n: float
    spray_rate: float
    tank_left: float
    sprayed_total: float


DEFAULT_INTERVALS_S = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "GPS_RAW_INT": 1.0,
    "GLOBAL_POSITION_INT": 0.1,
    "LOCAL_POSITION_NED": 0.1,
    "ATTITUDE": 0.1,
    "HOME_POSITION": 1.0,
    "GPS_GLOBAL_ORIGIN": 1.0,
    "BATTERY_STATUS": 1.0,
    "EXTENDED_SYS_STATE": 1.0,
    "SERVO_OUTPUT_RAW": 0.2,
    "ACTUATOR_OUTPUT_STATUS": 0.2,
    "VFR_HUD": 0.5,
}


class _Writer:
    """File-like sink for the tx MAVLink object: faults, delay, UDP, tlog."""

    def __init__(self, mock: "MockAutopilot"):
        self.m = mock

    def write(self, buf: bytes) -> None:
        self.m._emit(bytes(buf))


class MockAutopilot:
    """One simulated vehicle (see module doc). Start with :meth:`start`, stop with :meth:`stop`
    (or use it as a context manager)."""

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
        self.origin_xy = linkmodel.vehicle_origin_xy(geo, self.start_xy)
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
        self.gcs_failsafe = False
        self.orphaned = False
        """Lockstep: its agent is gone and the bridge steps it on the ground-station clock."""
        self._origin_announced = False
        self._params: dict[str, list] = {k: [float(v), t] for k, (v, t) in flavour.default_params(spray_cfg, tank_capacity).items()}
        # what a new link gets unasked; SET_MESSAGE_INTERVAL with interval 0 gives DEFAULT_INTERVALS_S
        self._intervals: dict[str, float | None] = dict(flavour.unasked_intervals_s)
        self.stuck_takeoff_since: float | None = None
        self._next_due: dict[str, float] = {}

        # Lockstep
        self.lockstep_active = False
        self.period_s = 0.0
        self.tick = 0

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
        self._tlog = open(tlog_path, "wb") if tlog_path else None
        self._tlog_lock = threading.Lock()
        self.tx = mav.MAVLink(_Writer(self), srcSystem=self.sysid, srcComponent=self.compid)
        self.rx = mav.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
        self.rx.robust_parsing = True
        self.signing_key = signing_key
        if signing_key is not None:
            enable_signing(signing_key, self.tx, self.rx)
        self._t0 = self._now()
        self._handlers = {
            "HEARTBEAT": self._on_heartbeat,
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_sp_local,
            "SET_POSITION_TARGET_GLOBAL_INT": self._on_sp_global,
            "SET_MODE": self._on_set_mode,
            "SYSTEM_TIME": self._ignore,
            "TIMESYNC": self._on_timesync,
            "PING": self._on_ping,
            "MISSION_REQUEST_LIST": self._on_mission_request_list,
        }
        self._commands = {
            mav.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            mav.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm,
            mav.MAV_CMD_NAV_TAKEOFF: lambda p, msg: self.flavour.takeoff(self, list(p)),
            mav.MAV_CMD_NAV_LAND: self._cmd_land,
            mav.MAV_CMD_NAV_RETURN_TO_LAUNCH: self._cmd_rtl,
            mav.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_interval,
            mav.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: lambda p, msg: self._request("AUTOPILOT_VERSION"),
            mav.MAV_CMD_GET_HOME_POSITION: lambda p, msg: self._request("HOME_POSITION"),
            mav.MAV_CMD_DO_SET_SERVO: self._refusable_spray(lambda p: self.flavour.set_servo(self, p[0], p[1])),
            mav.MAV_CMD_DO_SET_ACTUATOR: self._refusable_spray(lambda p: self.flavour.set_actuator(self, list(p[:6]))),
            mav.MAV_CMD_DO_SPRAYER: self._refusable_spray(lambda p: self.flavour.sprayer(self, p[0])),
        }
        self._producers = {
            "HEARTBEAT": self._msg_heartbeat,
            "SYS_STATUS": self._msg_sys_status,
            "GPS_RAW_INT": self._msg_gps_raw,
            "GLOBAL_POSITION_INT": self._msg_global_position,
            "LOCAL_POSITION_NED": self._msg_local_position,
            "ATTITUDE": self._msg_attitude,
            "HOME_POSITION": self._msg_home,
            "GPS_GLOBAL_ORIGIN": self._msg_origin,
            "BATTERY_STATUS": self._msg_battery,
            "EXTENDED_SYS_STATE": self._msg_ext_state,
            "AUTOPILOT_VERSION": self._msg_autopilot_version,
            "VFR_HUD": self._msg_vfr_hud,
            self.flavour.output_message: self._msg_outputs,
        }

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
        failsafe.apply_params(mock, {**failsafe.mission_params(mock.flavour.name, mission.spray), **v.autopilot_params})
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
        with self._tlog_lock:
            if self._tlog is not None:
                self._tlog.close()
                self._tlog = None

    def __enter__(self) -> "MockAutopilot":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def url(self) -> str:
        """MAVSDK-style URL a ground station uses to reach this vehicle."""
        return f"udpin://{self.host}:{self.port}"

    @property
    def local_address(self) -> tuple[str, int]:
        """The mock's own socket address (where replies arrive)."""
        assert self._sock is not None
        return self._sock.getsockname()

    # Clocks --------------------------------------------------------------------
    def uptime_s(self) -> float:
        return self._now() - self._t0

    @property
    def mission_t(self) -> float:
        return self.tick * self.period_s

    def clock_s(self) -> float:
        """Mission time in active lockstep, wall uptime otherwise."""
        return self.mission_t if self.lockstep_active else self.uptime_s()

    def time_boot_ms(self) -> int:
        if self.lockstep_active:
            return int(round(self.mission_t * 1000.0))
        return int(self.uptime_s() * 1000.0) & 0xFFFFFFFF

    def time_usec(self) -> int:
        return int(self.time_boot_ms() * 1000)

    def begin_lockstep(self, period_s: float) -> None:
        """Switch to mission time t=0 with control period ``period_s`` (see module doc)."""
        if not period_s > 0:
            raise ValueError(f"period_s: expected > 0, got {period_s}")
        with self._lock:
            self.period_s = float(period_s)
            self.tick = 0
            self.lockstep_active = True
            if self.last_setpoint_t is not None:
                self.last_setpoint_t = 0.0
            log.info("mock %d: lockstep begins, period %.3f s", self.vehicle_id, period_s)

    # Parameters -------------------------------------------------------------------
    def param(self, name: str, default: float | None = None) -> float:
        p = self._params.get(name)
        if p is None:
            if default is None:
                raise KeyError(f"no parameter {name!r} on the {self.flavour.name} mock")
            return default
        return p[0]

    def set_param(self, name: str, value: float) -> None:
        with self._lock:
            self._params[name][0] = float(value)

    # State helpers used by flavours ------------------------------------------------
    def on_ground(self) -> bool:
        return self.landed_state == LANDED_ON_GROUND

    def airborne(self) -> bool:
        return self.landed_state == LANDED_IN_AIR

    def offboard_signal_ok(self) -> bool:
        """PX4 proof of life: a setpoint within the last COM_OF_LOSS_T seconds."""
        if self.last_setpoint_t is None:
            return False
        return self.clock_s() - self.last_setpoint_t <= self.param("COM_OF_LOSS_T", 1.0)

    def role(self) -> str | None:
        for r, m in self.flavour.roles.items():
            if m == self.mode and r not in ("initial", "takeoff"):
                return r
        return None

    def begin_takeoff(self, alt_rel_m: float) -> None:
        self.target_alt = float(alt_rel_m)
        self.target_xy = self.state.pos[0].copy()
        self.landed_state = LANDED_TAKEOFF

    def set_mode(self, mode: str, announce: bool = True) -> None:
        if mode == self.mode:
            return
        log.info("mock %d: mode %s -> %s", self.vehicle_id, self.mode, mode)
        self.mode = mode
        self.rtl_landing = False
        role = self.role()
        pos = self.state.pos[0].copy()
        if role == "guided":
            if self.flavour.needs_offboard_stream and self.last_setpoint is not None and self.airborne():
                xy, alt = self.last_setpoint
                self.target_xy = xy.copy()
                if alt is not None:
                    self.target_alt = alt
            else:
                self.target_xy, self.target_alt = pos, self.alt_m
        elif role == "hold":
            self.target_xy, self.target_alt = pos, self.alt_m
        elif role == "land":
            self.target_xy = pos
            if not self.on_ground():
                self.landed_state = LANDED_LANDING
        elif role == "rtl":
            self.target_alt = max(self.alt_m, 0.0)
        if announce:
            self.statustext(f"Mode {mode}", mav.MAV_SEVERITY_INFO)

    def statustext(self, text: str, severity: int = mav.MAV_SEVERITY_INFO) -> None:
        self.send(self.tx.statustext_encode(severity, text.encode()[:50]))

    def _warn_once(self, key: str, msg: str, *args) -> None:
        if key not in self._warned:
            self._warned.add(key)
            log.warning(msg, *args)

    # Sending ----------------------------------------------------------------------
    def send(self, msg) -> None:
        """Pack (sign) and send one message through faults, delay and tlog."""
        with self._tx_lock:
            self.tx.send(msg)

    def _emit(self, buf: bytes) -> None:
        f = self.faults
        if f.link_lost or f.drop_outgoing():
            self.counters["dropped_out"] += 1
            return
        for _ in range(2 if f.duplicate_outgoing() else 1):
            delay = f.delay_outgoing()
            if delay > 0:
                self._delay_seq += 1
                heapq.heappush(self._delayed, (self._now() + delay, self._delay_seq, buf))
            else:
                self._sendto(buf)

    def _sendto(self, buf: bytes) -> None:
        sock = self._sock
        if sock is None:
            return
        for addr in {self._dest} | self._peers:
            try:
                sock.sendto(buf, addr)
            except OSError:
                self.counters["send_error"] += 1
        self.counters["sent"] += 1
        self._write_tlog(buf)

    def _write_tlog(self, buf: bytes) -> None:
        with self._tlog_lock:
            if self._tlog is not None:
                self._tlog.write(struct.pack(">Q", int(time.time() * 1e6)) + buf)
                now = time.monotonic()
                if now - getattr(self, "_tlog_flushed", 0.0) > 0.5:  # a reader (or a kill) sees all but 0.5 s
                    self._tlog.flush()
                    self._tlog_flushed = now

    # Threads ----------------------------------------------------------------------
    def _rx_loop(self) -> None:
        while not self._stop.is_set():
            if self._sock is None or not self.receive_one():
                if self._sock is None or self._stop.is_set():
                    return

    def receive_one(self) -> bool:
        """Receive and handle one datagram if there is one (blocking up to the socket's
        timeout when it has one). Returns False when the socket is closed or failed."""
        sock = self._sock
        if sock is None:
            return False
        try:
            data, addr = sock.recvfrom(65535)
        except (socket.timeout, BlockingIOError):
            return True
        except OSError:
            return False
        if self.faults.link_lost:
            self.counters["dropped_in"] += 1
            return True
        if addr != self._dest:
            self._peers.add(addr)
        delay = self.faults.delay_incoming()
        if delay > 0:
            self._delay_seq += 1
            heapq.heappush(self._delayed_in, (self._now() + delay, self._delay_seq, data))
            return True
        for _ in range(2 if self.faults.duplicate_incoming() else 1):
            self._handle_datagram(data)
        return True

    def _handle_datagram(self, data: bytes) -> None:
        with self._rx_lock:  # the receive thread, and the tick thread for delayed datagrams
            self._parse_and_dispatch(data)

    def _parse_and_dispatch(self, data: bytes) -> None:
        try:
            msgs = self.rx.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - the parser must never kill the loop
            msgs = []
            self.counters["bad_frame"] += 1
        if self.rx.buf_len() > 0:  # a truncated frame: UDP datagrams carry whole frames
            self.counters["bad_frame"] += 1
            self.rx.buf = bytearray()
            self.rx.buf_index = 0
            self.rx.expected_length = mav.HEADER_LEN_V1 + 2
        prev_bad = False
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                reason = str(getattr(m, "reason", ""))
                if "signature" in reason.lower():
                    self.counters["signing_rejected"] += 1
                elif not prev_bad:
                    self.counters["bad_frame"] += 1
                prev_bad = True
                continue
            prev_bad = False
            if self.faults.drop_incoming():
                self.counters["dropped_in"] += 1
                continue
            self.counters["received"] += 1
            self._write_tlog(bytes(m.get_msgbuf()))
            self._dispatch(m)

    def _dispatch(self, m) -> None:
        t = m.get_type()
        handler = self._handlers.get(t)
        if handler is None:
            self.counters["unknown_type"] += 1
            self._warn_once(f"type:{t}", "mock %d: no handler for %s (ignored; warned once)", self.vehicle_id, t)
            return
        try:
            with self._lock:
                handler(m)
        except Exception:  # noqa: BLE001 - isolate each message
            self.counters["handler_error"] += 1
            log.exception("mock %d: handler for %s failed", self.vehicle_id, t)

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

    def _flush_delayed(self, now: float) -> None:
        while self._delayed and self._delayed[0][0] <= now:
            _, _, buf = heapq.heappop(self._delayed)
            self._sendto(buf)
        while self._delayed_in and self._delayed_in[0][0] <= now:
            _, _, data = heapq.heappop(self._delayed_in)
            self._handle_datagram(data)

    def _announce(self) -> None:
        if not self._origin_announced and self.flavour.origin_ready(self):
            self._origin_announced = True
            self.statustext("EKF3 IMU0 origin set", mav.MAV_SEVERITY_INFO)
            self._request("GPS_GLOBAL_ORIGIN")
            self._request("HOME_POSITION")

    # Physics --------------------------------------------------------------------
    def _spray_cmd(self) -> float:
        rate = self.flavour.spray_command(self, self.clock_s())
        return rate if self.armed else 0.0

    def _physics(self, dt: float) -> None:
        self.battery_pct = max(0.0, self.battery_pct - (self.battery_drain * dt if self.armed else 0.0))
        climb = self.climb_rate_mps * dt
        role = self.role()
        if self.landed_state == LANDED_TAKEOFF:
            self.alt_m = min(self.alt_m + climb, self.target_alt)
            if self.alt_m >= self.target_alt - 1e-9:
                self.landed_state = LANDED_IN_AIR
                self.set_mode(self.flavour.after_takeoff_mode(self), announce=False)
        elif self.landed_state == LANDED_LANDING:
            self.alt_m = max(self.alt_m - climb, 0.0)
            if self.alt_m <= 0.0:
                self._touchdown()
        elif self.landed_state == LANDED_IN_AIR:
            d = self.target_alt - self.alt_m
            self.alt_m += max(-climb, min(climb, d))
        if self.on_ground():
            self.spray_rate_actual = 0.0
            if self.state.vel.any():
                self.state = vmodel.VehicleState(self.state.pos, np.zeros((1, 2)), self.state.tank, self.state.sprayed)
            return
        if role == "rtl":
            self.target_xy = self.origin_xy.copy()
            dist = float(np.hypot(*(self.state.pos[0] - self.origin_xy)))
            if dist < 0.05 and not self.rtl_landing and self.landed_state == LANDED_IN_AIR:
                self.rtl_landing = True
                self.landed_state = LANDED_LANDING
        frozen = self.clock == "lockstep" and (role != "rtl" or self.orphaned)  # orphan: on the GS clock
        if frozen:
            return
        self.state, rate = vmodel.step(self.state, self.target_xy, np.array([self._spray_cmd()]), dt, self.params_vehicle)
        self.spray_rate_actual = float(rate[0])

    def _touchdown(self) -> None:
        self.alt_m = 0.0
        self.landed_state = LANDED_ON_GROUND
        self.rtl_landing = False
        if self.armed:
            self.armed = False
            self.statustext("Landing detected, disarmed", mav.MAV_SEVERITY_INFO)

    def _publish_truth(self) -> None:
        if self.truth_callback is not None:
            p, v = self.state.pos[0], self.state.vel[0]
            truth = Truth(
                vehicle_id=self.vehicle_id, tick=self.tick, t_s=self.clock_s(),
                east_m=float(p[0]), north_m=float(p[1]), alt_m=float(self.alt_m),
                vel_e=float(v[0]), vel_n=float(v[1]), spray_rate=self.spray_rate_actual,
                tank_left=float(self.state.tank[0]), sprayed_total=float(self.state.sprayed[0]),
            )
            try:
                self.truth_callback(truth)
            except Exception:  # noqa: BLE001
                self.counters["truth_callback_error"] += 1
                log.exception("mock %d: truth callback failed", self.vehicle_id)

    def _lockstep_step(self) -> None:
        cmd = self._spray_cmd()
        self.state, rate = vmodel.step(self.state, self.target_xy, np.array([cmd]), self.period_s, self.params_vehicle)
        self.spray_rate_actual = float(rate[0])
        self.tick += 1
        self._publish_truth()
        for name in ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"):
            self._request(name)

    # Telemetry ------------------------------------------------------------------
    def _telemetry(self, now: float) -> None:
        for name, interval in self._intervals.items():
            if interval is None or name not in self._producers:
                continue
            due = self._next_due.get(name, now)
            if now >= due:
                self._next_due[name] = max(due + interval, now - interval)  # catch up without bursts
                try:
                    self._request(name)
                except Exception:  # noqa: BLE001 - one bad stream must not stop the others
                    self.counters["tick_error"] += 1
                    self._warn_once(f"stream:{name}", "mock %d: producing %s failed", self.vehicle_id, name)

    def _request(self, name: str) -> int:
        fn = self._producers.get(name)
        if fn is None:
            return mav.MAV_RESULT_UNSUPPORTED
        msg = fn()
        if msg is None:
            return mav.MAV_RESULT_FAILED
        if msg is not True:
            self.send(msg)
        return mav.MAV_RESULT_ACCEPTED

    def _msg_heartbeat(self):
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.role() == "guided":
            base |= mav.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        status = mav.MAV_STATE_ACTIVE if self.armed else mav.MAV_STATE_STANDBY
        if self.gcs_failsafe or self.faults.battery_low:
            status = mav.MAV_STATE_CRITICAL
        return self.tx.heartbeat_encode(
            self.flavour.mav_type, self.flavour.autopilot, base, self.flavour.custom_mode(self.mode), status
        )

    def _msg_sys_status(self):
        health = SENSORS
        if not self.flavour.origin_ready(self):
            health &= ~mav.MAV_SYS_STATUS_SENSOR_GPS
        if self.faults.arm_refusal or self.flavour.arm_refusal(self) is not None and not self.armed:
            health &= ~mav.MAV_SYS_STATUS_PREARM_CHECK
        pct = self._battery_pct()
        return self.tx.sys_status_encode(
            SENSORS, SENSORS, health, 200, int(self._battery_mv(pct)), 1000, int(pct), 0, 0, 0, 0, 0, 0
        )

    def _battery_pct(self) -> float:
        return min(self.battery_pct, 10.0) if self.faults.battery_low else self.battery_pct

    @staticmethod
    def _battery_mv(pct: float) -> float:
        return 1000.0 * (4 * 3.5 + 4 * 0.7 * pct / 100.0)  # 4S pack 14.0..16.8 V

    def _msg_battery(self):
        pct = self._battery_pct()
        mv = int(self._battery_mv(pct) / 4)
        cells = [mv] * 4 + [65535] * 6
        return self.tx.battery_status_encode(
            0, mav.MAV_BATTERY_FUNCTION_ALL, mav.MAV_BATTERY_TYPE_LIPO, 2500, cells, 1000, -1, -1, int(pct)
        )

    def _ned(self):
        n, e = linkmodel.encode_setpoint_local(self.state.pos[0], self.origin_xy)
        vn, ve = linkmodel.encode_velocity(self.state.vel[0])
        return float(n), float(e), float(vn), float(ve)

    def _vz_down(self) -> float:
        if self.landed_state == LANDED_TAKEOFF:
            return -self.climb_rate_mps
        if self.landed_state == LANDED_LANDING:
            return self.climb_rate_mps
        return 0.0

    def _msg_local_position(self):
        if not self.flavour.origin_ready(self):
            return None  # ArduCopter: silent until the EKF origin exists
        n, e, vn, ve = self._ned()
        return self.tx.local_position_ned_encode(self.time_boot_ms(), n, e, -self.alt_m, vn, ve, self._vz_down())

    def _msg_global_position(self):
        lat, lon, alt = self.geo.to_global_int(self.state.pos[0], self.alt_m)
        v = self.state.vel[0]
        hdg = int(math.degrees(math.atan2(v[0], v[1])) % 360 * 100) if v.any() else 65535
        return self.tx.global_position_int_encode(
            self.time_boot_ms(), lat, lon, alt, int(round(self.alt_m * 1000)),
            int(round(v[1] * 100)), int(round(v[0] * 100)), int(round(self._vz_down() * 100)), hdg,
        )

    def _msg_gps_raw(self):
        ok = self.flavour.origin_ready(self)
        lat, lon, alt = self.geo.to_global_int(self.state.pos[0], self.alt_m)
        speed = int(round(float(np.hypot(*self.state.vel[0])) * 100))
        if not ok:
            return self.tx.gps_raw_int_encode(self.time_usec(), mav.GPS_FIX_TYPE_NO_FIX, 0, 0, 0, 65535, 65535, 0, 65535, 0)
        return self.tx.gps_raw_int_encode(self.time_usec(), mav.GPS_FIX_TYPE_3D_FIX, lat, lon, alt, 80, 120, speed, 65535, 12)

    def _msg_attitude(self):
        return self.tx.attitude_encode(self.time_boot_ms(), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    def _msg_home(self):
        if not self.flavour.origin_ready(self):
            return None
        lat, lon, alt = self.geo.to_global_int(self.origin_xy, 0.0)
        return self.tx.home_position_encode(lat, lon, alt, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, self.time_usec())

    def _msg_origin(self):
        if not self.flavour.origin_ready(self):
            return None
        if self.flavour.origin_on_change_only:
            return True  # PX4: sent when the origin changes, which it never does here
        lat, lon, alt = self.geo.to_global_int(self.origin_xy, 0.0)
        return self.tx.gps_global_origin_encode(lat, lon, alt, self.time_usec())

    def _msg_ext_state(self):
        return self.tx.extended_sys_state_encode(mav.MAV_VTOL_STATE_UNDEFINED, self.landed_state)

    def _msg_vfr_hud(self):
        speed = float(np.hypot(*self.state.vel[0]))
        return self.tx.vfr_hud_encode(speed, speed, 0, 50 if self.armed else 0, self.alt_m + self.geo.alt0_m, -self._vz_down())

    def _msg_outputs(self):
        self.flavour.send_outputs(self)
        return True

    def _msg_autopilot_version(self):
        uid = 0x5350_0000_0000 + self.sysid
        return self.tx.autopilot_version_encode(
            self.flavour.capabilities, self.flavour.flight_sw_version, 0, 0, 0,
            [0] * 8, [0] * 8, [0] * 8, 0x1209, 0x5740, uid,
        )

    # Handlers --------------------------------------------------------------------
    def _for_me(self, msg) -> bool:
        return getattr(msg, "target_system", 0) in (0, self.sysid)

    def _ignore(self, msg) -> None:
        pass

    def _on_heartbeat(self, msg) -> None:
        if msg.get_srcSystem() == int(self.param("SYSID_MYGCS", 255)) and msg.type == mav.MAV_TYPE_GCS:
            self.last_gcs_heartbeat = self.uptime_s()
            if self.gcs_failsafe:
                self.gcs_failsafe = False
                self.statustext("GCS Failsafe Cleared", mav.MAV_SEVERITY_INFO)

    def _on_timesync(self, msg) -> None:
        if msg.tc1 == 0:
            self.send(self.tx.timesync_encode(int(self.uptime_s() * 1e9), msg.ts1))

    def _on_ping(self, msg) -> None:
        if msg.target_system == 0:
            self.send(self.tx.ping_encode(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()))

    def _on_mission_request_list(self, msg) -> None:
        if self._for_me(msg):
            self.send(self.tx.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(), 0, getattr(msg, "mission_type", 0)))

    def _ack(self, msg, command: int, result: int) -> None:
        self.send(self.tx.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))

    def _run_command(self, msg, command: int, p: list[float]) -> None:
        if not self._for_me(msg) or getattr(msg, "target_component", 0) not in (0, self.compid):
            return
        handler = self._commands.get(command)
        if handler is None:
            result = mav.MAV_RESULT_UNSUPPORTED
        else:
            try:
                result = handler(p, msg)
            except Exception:  # noqa: BLE001
                log.exception("mock %d: command %d failed", self.vehicle_id, command)
                self.counters["handler_error"] += 1
                result = mav.MAV_RESULT_FAILED
        self.counters[f"cmd_{command}"] += 1
        after = None
        if isinstance(result, tuple):
            result, after = result
        self._ack(msg, command, result)
        if after is not None:
            after()

    def _on_command_long(self, msg) -> None:
        p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        self._run_command(msg, msg.command, p)

    def _on_command_int(self, msg) -> None:
        p = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z]
        self._run_command(msg, msg.command, p)

    def _enter_mode(self, mode: str | None) -> int:
        if mode is None:
            return mav.MAV_RESULT_DENIED
        refusal = self.flavour.mode_refusal(self, mode)
        if refusal is not None:
            result, text = refusal
            self.statustext(text, mav.MAV_SEVERITY_CRITICAL)
            return result
        self.set_mode(mode, announce=False)
        return mav.MAV_RESULT_ACCEPTED

    def _refusable_spray(self, apply: Callable[[list[float]], int]) -> Callable[[list[float], object], int]:
        """A spray command handler that honours ``faults.spray_refusal``: refused (DENIED, the
        reason as a STATUSTEXT) and the pump left as it was."""
        def handler(p, msg) -> int:
            reason = self.faults.spray_refusal
            if reason is not None:
                self.statustext(reason, mav.MAV_SEVERITY_CRITICAL)
                return mav.MAV_RESULT_DENIED
            return apply(p)
        return handler

    def _cmd_set_mode(self, p, msg) -> int:
        if not int(p[0]) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mav.MAV_RESULT_DENIED
        return self._enter_mode(self.flavour.decode_mode(p[1], p[2]))

    def _on_set_mode(self, msg) -> None:
        if msg.target_system in (0, self.sysid) and msg.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self._enter_mode(self.flavour.mode_name(msg.custom_mode))

    def _cmd_arm(self, p, msg) -> int:
        if p[0] == 1.0:
            if self.armed:
                return mav.MAV_RESULT_ACCEPTED
            reason = self.faults.arm_refusal or self.flavour.arm_refusal(self)
            if reason is not None:
                self.statustext(reason, mav.MAV_SEVERITY_CRITICAL)
                return mav.MAV_RESULT_FAILED
            self.armed = True
            self.gcs_failsafe = False
            self.statustext("Arming motors", mav.MAV_SEVERITY_INFO)
            return mav.MAV_RESULT_ACCEPTED
        if p[0] == 0.0:
            if not self.on_ground() and int(p[1]) != FORCE_DISARM_MAGIC:
                self.statustext("Disarming denied: not landed", mav.MAV_SEVERITY_CRITICAL)
                return mav.MAV_RESULT_FAILED
            self.armed = False
            if not self.on_ground():  # forced disarm in the air: it falls
                self._touchdown()
            return mav.MAV_RESULT_ACCEPTED
        return mav.MAV_RESULT_DENIED

    def _cmd_land(self, p, msg) -> int:
        if self.on_ground():
            return mav.MAV_RESULT_DENIED
        self.set_mode(self.flavour.roles["land"], announce=False)
        return mav.MAV_RESULT_ACCEPTED

    def _cmd_rtl(self, p, msg) -> int:
        if self.on_ground():
            return mav.MAV_RESULT_DENIED
        self.set_mode(self.flavour.roles["rtl"], announce=False)
        return mav.MAV_RESULT_ACCEPTED

    def _cmd_set_interval(self, p, msg) -> int:
        msg_id = int(p[0])
        cls = mav.mavlink_map.get(msg_id)
        name = cls.msgname if cls is not None else None
        if name not in self._producers:
            return mav.MAV_RESULT_UNSUPPORTED
        us = p[1]
        if us == -1:
            self._intervals[name] = None
        elif us == 0:
            self._intervals[name] = DEFAULT_INTERVALS_S.get(name)
        elif us > 0:
            self._intervals[name] = max(us / 1e6, 1.0 / self.physics_rate_hz)
        else:
            return mav.MAV_RESULT_DENIED
        self._next_due.pop(name, None)
        return mav.MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, p, msg):
        cls = mav.mavlink_map.get(int(p[0]))
        name = cls.msgname if cls is not None else None
        if name not in self._producers:
            return mav.MAV_RESULT_UNSUPPORTED
        if name in ("LOCAL_POSITION_NED", "HOME_POSITION", "GPS_GLOBAL_ORIGIN") and not self.flavour.origin_ready(self):
            return mav.MAV_RESULT_FAILED
        return mav.MAV_RESULT_ACCEPTED, (lambda: self._request(name))

    # Parameters -------------------------------------------------------------------
    def _send_param(self, name: str, index: int) -> None:
        value, ptype = self._params[name]
        self.send(
            self.tx.param_value_encode(name.encode(), self.flavour.encode_param(value, ptype), ptype, len(self._params), index)
        )

    def _on_param_request_list(self, msg) -> None:
        if not self._for_me(msg):
            return
        for i, name in enumerate(self._params):
            self._send_param(name, i)

    def _on_param_request_read(self, msg) -> None:
        if not self._for_me(msg):
            return
        names = list(self._params)
        if msg.param_index >= 0:
            if msg.param_index < len(names):
                self._send_param(names[msg.param_index], msg.param_index)
            return
        name = msg.param_id
        if name in self._params:
            self._send_param(name, names.index(name))

    def _on_param_set(self, msg) -> None:
        if not self._for_me(msg):
            return
        name = msg.param_id
        if name not in self._params:
            self._warn_once(f"param:{name}", "mock %d: PARAM_SET of unknown %s ignored", self.vehicle_id, name)
            return
        ptype = self._params[name][1]
        value = self.flavour.decode_param(msg.param_value, ptype)
        if not math.isfinite(value):
            return
        self._params[name][0] = value
        self._send_param(name, list(self._params).index(name))

    # Setpoints --------------------------------------------------------------------
    def _on_sp_local(self, msg) -> None:
        if not self._for_me(msg):
            return
        self._note_setpoint()
        if msg.coordinate_frame != mav.MAV_FRAME_LOCAL_NED:
            self.counters["setpoint_bad_frame"] += 1
            self._warn_once("frame_local", "mock %d: SET_POSITION_TARGET_LOCAL_NED frame %d ignored", self.vehicle_id, msg.coordinate_frame)
            return
        if not self.flavour.accepts_target(msg.type_mask):
            self.counters["setpoint_ignored"] += 1
            return
        xy = linkmodel.decode_setpoint_local(msg.x, msg.y, self.origin_xy)
        alt = None if msg.type_mask & Z_MASK else -float(np.float32(msg.z))
        self._apply_setpoint(xy, alt, msg.time_boot_ms)

    def _on_sp_global(self, msg) -> None:
        if not self._for_me(msg):
            return
        self._note_setpoint()
        frame = msg.coordinate_frame
        if frame not in GLOBAL_FRAMES_AMSL | GLOBAL_FRAMES_REL:
            self.counters["setpoint_bad_frame"] += 1
            return
        if not self.flavour.accepts_target(msg.type_mask):
            self.counters["setpoint_ignored"] += 1
            return
        xy = linkmodel.decode_setpoint_global(self.geo, msg.lat_int, msg.lon_int)
        alt = None
        if not msg.type_mask & Z_MASK:
            alt = float(np.float32(msg.alt)) - (self.geo.alt0_m if frame in GLOBAL_FRAMES_AMSL else 0.0)
        self._apply_setpoint(xy, alt, msg.time_boot_ms)

    def _note_setpoint(self) -> None:
        self.last_setpoint_t = self.clock_s()
        self.setpoints_received += 1

    def _apply_setpoint(self, xy: np.ndarray, alt: float | None, stamp_ms: int) -> None:
        self.last_setpoint = (np.asarray(xy, dtype=float), alt)
        if self.role() == "guided" and self.armed and self.airborne():
            self.target_xy = np.asarray(xy, dtype=float).copy()
            if alt is not None:
                self.target_alt = alt
        elif (self.flavour.offboard_takeoff and self.role() == "guided" and self.armed and self.on_ground()
              and alt is not None and alt > self.alt_m + OFFBOARD_TAKEOFF_MIN_M):
            self.begin_takeoff(alt)  # PX4: armed in OFFBOARD, a setpoint above: it takes off, stays OFFBOARD
        if self.lockstep_active:
            if stamp_ms == int(round(self.mission_t * 1000.0)):
                failsafe.adopt(self)
                self._lockstep_step()
            elif self.tick > 0 and stamp_ms == int(round((self.tick - 1) * self.period_s * 1000.0)):
                # the stamp of the step just taken, again: its telemetry was lost on the way
                # to the agent (UDP). Send the position again; never step twice on one stamp
                self.counters["lockstep_repeat"] += 1
                failsafe.adopt(self)  # an orphan stepped on the clock first: the agent is back
                for name in ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"):
                    self._request(name)


class MockGroup:
    """Many mock autopilots on two threads instead of two each: one selector over every
    socket, one timer that ticks every mock. With 64 vehicles in one process that is 2
    threads instead of 128 fighting for the GIL. Each mock behaves exactly as when started
    alone (the same :meth:`MockAutopilot.receive_one` and :meth:`MockAutopilot.tick_once`)."""

    def __init__(self, mocks: list[MockAutopilot], rate_hz: float):
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz: expected a finite rate > 0, got {rate_hz!r}")
        self.mocks = list(mocks)
        self.rate_hz = float(rate_hz)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._sel: selectors.BaseSelector | None = None

    def start(self) -> "MockGroup":
        self._sel = selectors.DefaultSelector()
        for m in self.mocks:
            m.start(threads=False)
            self._sel.register(m._sock, selectors.EVENT_READ, m)
        for name, fn in (("rx", self._rx_loop), ("tick", self._tick_loop)):
            t = threading.Thread(target=fn, name=f"mocks-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def _rx_loop(self) -> None:
        sel = self._sel
        while not self._stop.is_set():
            try:
                ready = sel.select(0.05)
            except (OSError, ValueError):  # a socket closed under us: stopping
                return
            for key, _ in ready:
                key.data.receive_one()

    def _tick_loop(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            for m in self.mocks:
                m.tick_once(m._now())
            next_t += period
            self._stop.wait(max(0.0, next_t - time.monotonic()))
            if time.monotonic() - next_t > 1.0:
                next_t = time.monotonic()

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads.clear()
        if self._sel is not None:
            self._sel.close()
            self._sel = None
        for m in self.mocks:
            m.stop()
