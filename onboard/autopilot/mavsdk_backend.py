"""MAVSDK 4.x backend of :class:`~onboard.autopilot.base.AutopilotLink` (PX4 only).

Uses the native binding (``mavsdk.asyncio``: ``Mavsdk``, ``Configuration``,
``ComponentType``; no ``mavsdk_server``) inside its own event-loop thread, so the
agent keeps the same synchronous API as the pymavlink backend.

What MAVSDK does here: the connection, system discovery, the GCS heartbeat
(MAVSDK sends it at 1 Hz as the configured system id once a system is seen),
``Action.arm/disarm/set_actuator`` and ``MavlinkDirect`` for raw messages and
commands. Position setpoints are sent as raw ``SET_POSITION_TARGET_*`` through
``MavlinkDirect`` rather than ``Offboard.set_position_global``: the wire must
carry exactly the ints/float32 of :mod:`sprayswarm.linkmodel` with type_mask 3576
(position only), while MAVSDK's offboard types take float degrees plus a yaw.
Telemetry is decoded from the same raw messages (JSON fields) by the shared
:class:`~onboard.autopilot.base.TelemetryTracker`.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any

from sprayswarm import linkmodel, localframe
from sprayswarm.geo import GeoFrame

from .base import (
    LatestSetpoint,
    MAV_RESULT_NAMES,
    NO_TICK_MS,
    AutopilotError,
    AutopilotLink,
    AutopilotTimeout,
    CommandFailed,
    read_params_with,
    store_param,
    wait_position_resending,
    CommandTimeout,
    LinkCounters,
    PreflightSequences,
    Telemetry,
    TelemetryTracker,
    UnsupportedAutopilot,
)
from .flavours import MAV_CMD, MAV_CMD_NAMES, Flavour
from .tlog_tap import is_serial, serial_device

log = logging.getLogger(__name__)

__all__ = ["MavsdkLink", "mavsdk_url"]

TYPE_MASK_POSITION = 3576
FRAME_LOCAL_NED = 1
FRAME_GLOBAL_INT = 5
_POSITION_MSG = {"global_int": "GLOBAL_POSITION_INT", "local_ned": "LOCAL_POSITION_NED"}
_MSG_IDS = {
    "HEARTBEAT": 0, "SYS_STATUS": 1, "GPS_RAW_INT": 24, "ATTITUDE": 30, "LOCAL_POSITION_NED": 32,
    "GLOBAL_POSITION_INT": 33, "SERVO_OUTPUT_RAW": 36, "GPS_GLOBAL_ORIGIN": 49, "VFR_HUD": 74,
    "BATTERY_STATUS": 147, "HOME_POSITION": 242, "EXTENDED_SYS_STATE": 245, "STATUSTEXT": 253,
    "ACTUATOR_OUTPUT_STATUS": 375,
}


def mavsdk_url(url: str) -> str:
    """pymavlink-style ``udpin:HOST:PORT`` -> MAVSDK ``udpin://HOST:PORT`` (others pass through)."""
    if "://" in url:
        return url
    for scheme in ("udpin", "udpout", "tcpin", "tcpout", "tcp", "udp"):
        if url.startswith(scheme + ":"):
            rest = url[len(scheme) + 1 :]
            scheme = {"tcp": "tcpout", "udp": "udpin"}.get(scheme, scheme)
            return f"{scheme}://{rest}"
    if is_serial(url):
        device, baud = serial_device(url)
        return f"serial://{device}:{baud}"
    raise ValueError(f"connection: cannot map {url!r} to a MAVSDK URL (expected udpin:/udpout:/tcp:HOST:PORT or /dev/...)")


class MavsdkLink(PreflightSequences, AutopilotLink):
    """PX4 link over MAVSDK 4.x. Same constructor arguments as the pymavlink backend."""

    def __init__(
        self,
        *,
        url: str,
        sysid: int,
        compid: int,
        flavour: Flavour,
        geo: GeoFrame,
        spray_cfg: Any,
        pump_max_rate: float,
        setpoint_frame: str = "global_int",
        vehicle_id: int | None = None,
        gcs_sysid: int = 255,
        gcs_compid: int = 190,
        signing_key: bytes | None = None,
        tlog_path: Any = None,
        clock: Callable[[], float] = time.monotonic,
        command_timeout_s: float = 1.0,
        command_retries: int = 3,
        on_status_text: Callable[[int, str], None] | None = None,
    ):
        self.vehicle_id = vehicle_id if vehicle_id is not None else sysid
        if flavour.name != "px4":
            raise UnsupportedAutopilot(
                f"vehicle {self.vehicle_id}: backend 'mavsdk' drives PX4 only, got flavour {flavour.name!r}; "
                "use backend = 'pymavlink'"
            )
        self._tap = None
        if tlog_path is not None or signing_key is not None:
            # MAVSDK's Python binding writes no tlog and cannot sign: a tap in front of it does
            from .tlog_tap import TlogTap, tap_supported

            if not tap_supported(url):
                what = "signs MAVLink 2" if signing_key is not None else "writes a tlog"
                raise UnsupportedAutopilot(
                    f"vehicle {self.vehicle_id}: backend 'mavsdk' {what} through a tap on udpin:/udpout:/tcp:/"
                    f"tcpin:HOST:PORT or /dev/DEVICE[:BAUD], got {url!r}")
            try:
                self._tap = TlogTap(url, tlog_path, signing_key=signing_key)
            except OSError as e:  # a port in use, an unwritable tlog: one line, not a traceback
                raise AutopilotError(f"vehicle {self.vehicle_id}: cannot open MAVLink connection {url!r} "
                                     f"(tlog {tlog_path}): {e.strerror or e}") from None
        if setpoint_frame not in _POSITION_MSG:
            raise ValueError(f"run.setpoint_frame: expected one of {sorted(_POSITION_MSG)}, got {setpoint_frame!r}")
        self.url = url
        self.sysid, self.compid = int(sysid), int(compid)
        self.gcs_sysid, self.gcs_compid = int(gcs_sysid), int(gcs_compid)
        self.flavour = flavour
        self.geo = geo
        self.spray_cfg = spray_cfg
        self.pump_max_rate = float(pump_max_rate)
        self.setpoint_frame = setpoint_frame
        self.command_timeout_s = float(command_timeout_s)
        self.command_retries = int(command_retries)
        self._clock = clock
        self._counters = LinkCounters()
        self._tracker = TelemetryTracker(
            flavour.mode_name, self._decode_position, _POSITION_MSG[setpoint_frame], clock=clock,
            on_status_text=on_status_text,
            mission_alt0_m=geo.alt0_m,
            local_frame=localframe.for_flavour(flavour.name),
            counters=self._counters,
        )
        self._latest_setpoint = LatestSetpoint(self._setpoint_message, self._tracker, setpoint_frame, self.vehicle_id)
        self._stream_task: asyncio.Task | None = None
        self._setpoint_sent_s = -math.inf  # (time.monotonic) the mission's last own setpoint (not the stream's)
        self._tasks: list[asyncio.Task] = []
        self._param_values: dict[str, float] = {}
        self._param_cond = threading.Condition()
        self._system = None
        self._closed = False
        self.preflight_log: list[str] = []

        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._run_loop, name=f"mavsdk-{self.vehicle_id}", daemon=True)
        self._thread.start()
        try:
            self._call(self._open(), 10.0)
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ loop plumbing
    def _run_loop(self) -> None:
        asyncio.set_event_loop(self._loop)
        self._loop.run_forever()

    def _call(self, coro, timeout_s: float | None):
        fut = asyncio.run_coroutine_threadsafe(coro, self._loop)
        try:
            return fut.result(timeout_s)
        except TimeoutError:
            fut.cancel()
            raise

    async def _open(self) -> None:
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

        cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        cfg.system_id = self.gcs_sysid
        cfg.component_id = self.gcs_compid
        self._mavsdk = Mavsdk(cfg)
        await self._mavsdk.add_any_connection(self._tap.library_url if self._tap else mavsdk_url(self.url))

    async def _find_system(self, timeout_s: float):
        deadline = self._clock() + timeout_s
        while self._clock() < deadline:
            for s in await self._mavsdk.get_systems():
                if await s.get_system_id() == self.sysid and self.compid in await s.component_ids():
                    return s
            await asyncio.sleep(0.05)
        return None

    async def _rx(self) -> None:
        async for m in self._direct.subscribe_message(""):
            try:
                if m.system_id != self.sysid or m.component_id != self.compid:
                    self._counters.foreign += 1
                    continue
                self._counters.received += 1
                name = m.message_name
                if self._tracker.handles(name):
                    self._tracker.update(name, json.loads(m.fields_json))
                elif name == "PARAM_VALUE":
                    f = json.loads(m.fields_json)
                    store_param(self._param_values, self._param_cond, self.flavour, str(f["param_id"]),
                                f["param_value"], f["param_type"])
                else:
                    self._counters.unknown += 1
            except Exception as e:
                self._counters.handler_errors += 1
                log.warning("vehicle %s: handler for %s failed: %s", self.vehicle_id, getattr(m, "message_name", "?"), e)

    def _decode_position(self, mtype: str, f: dict[str, Any], t: Telemetry):
        if mtype == "GLOBAL_POSITION_INT":
            xy = linkmodel.decode_setpoint_global(self.geo, int(f["lat"]), int(f["lon"]))
        else:
            if not t.origin_set:
                return None
            xy = linkmodel.decode_setpoint_local(self.geo, self.flavour.name, f["x"], f["y"],
                                                 (t.origin_lat_e7, t.origin_lon_e7))
        return float(xy[0]), float(xy[1])

    def read_params(self, names, timeout_s: float, done=None) -> dict[str, float]:
        """PARAM_REQUEST_READ through MavlinkDirect, as the pymavlink backend asks; the
        PARAM_VALUEs (libmav's JSON carries the float at full precision, so PX4's bytewise
        integers come back exact) that came within ``timeout_s``."""
        self._require_system()

        def ask(which):
            for n in which:
                self._call(self._direct.send_message(self._message(
                    "PARAM_REQUEST_READ", {"target_system": self.sysid, "target_component": self.compid,
                                           "param_id": n, "param_index": -1})), 5.0)
                self._counters.sent += 1

        return read_params_with(ask, self._param_values, self._param_cond, names, timeout_s, done, self._clock)

    def _require_system(self) -> None:
        if self._system is None:
            raise AutopilotError(f"vehicle {self.vehicle_id}: not connected (call connect() first)")

    # ------------------------------------------------------------------ commands
    def _message(self, name: str, fields: dict[str, Any]):
        from mavsdk.plugins.mavlink_direct import MavlinkMessage

        return MavlinkMessage(
            message_name=name, system_id=self.gcs_sysid, component_id=self.gcs_compid,
            target_system_id=self.sysid, target_component_id=self.compid, fields_json=json.dumps(fields),
        )

    def command_long(self, command: int, params: tuple[float, ...], name: str | None = None) -> None:
        """COMMAND_LONG through MavlinkDirect.send_command (MAVSDK retransmits); ACK awaited."""
        from mavsdk.plugins.mavlink_direct import MavlinkDirectError

        self._require_system()
        name = name or MAV_CMD_NAMES.get(command, f"MAV_CMD {command}")
        # libmav's JSON has no NaN: a NaN param ("unchanged"/"current yaw") goes out as 0.
        p = [0.0 if math.isnan(float(x)) else float(x) for x in params] + [0.0] * (7 - len(params))
        fields = {"target_system": self.sysid, "target_component": self.compid, "command": int(command), "confirmation": 0}
        fields.update({f"param{i + 1}": v for i, v in enumerate(p[:7])})
        budget = self.command_timeout_s * (self.command_retries + 1) + 1.0
        try:
            ack = self._call(self._direct.send_command(self._message("COMMAND_LONG", fields)), budget)
        except MavlinkDirectError as e:
            if e.result.name != "TIMEOUT":
                raise CommandFailed(
                    f"vehicle {self.vehicle_id}: {name} not sent to sysid {self.sysid}: {e.result.name}",
                    command=name, result=e.result.name,
                ) from None
            raise CommandTimeout(
                f"vehicle {self.vehicle_id}: no COMMAND_ACK for {name} from sysid {self.sysid}", command=name
            ) from None
        except TimeoutError as e:
            raise CommandTimeout(
                f"vehicle {self.vehicle_id}: no COMMAND_ACK for {name} from sysid {self.sysid} ({e})", command=name
            ) from None
        result = int(json.loads(ack.fields_json or "{}").get("result", -1))
        if result != 0:
            rname = MAV_RESULT_NAMES.get(result, str(result))
            raise CommandFailed(
                f"vehicle {self.vehicle_id}: {name} rejected by sysid {self.sysid}: {rname}", command=name, result=rname
            )

    def _run_action(self, coro_fn, name: str) -> None:
        from mavsdk.plugins.action import ActionError, ActionResult

        self._require_system()
        try:
            self._call(coro_fn(), self.command_timeout_s * (self.command_retries + 1) + 1.0)
        except ActionError as e:
            if e.result in (ActionResult.TIMEOUT, ActionResult.NO_SYSTEM, ActionResult.CONNECTION_ERROR):
                raise CommandTimeout(f"vehicle {self.vehicle_id}: no COMMAND_ACK for {name}: {e.result.name}", command=name) from None
            raise CommandFailed(
                f"vehicle {self.vehicle_id}: {name} rejected by sysid {self.sysid}: {e.result.name}",
                command=name, result=e.result.name,
            ) from None
        except TimeoutError:
            raise CommandTimeout(f"vehicle {self.vehicle_id}: no COMMAND_ACK for {name}", command=name) from None

    def set_mode(self, mode: str) -> None:
        self.command_long(MAV_CMD["DO_SET_MODE"], self.flavour.set_mode_params(mode), f"DO_SET_MODE {mode}")

    def arm(self) -> None:
        self._run_action(lambda: self._action_plugin.arm(), "COMPONENT_ARM_DISARM arm")

    # ------------------------------------------------------------------ interface
    def connect(self, timeout_s: float) -> None:
        try:
            system = self._call(self._find_system(timeout_s), timeout_s + 5.0)
        except TimeoutError:
            system = None
        if system is not None:
            self._call(self._attach_plugins(system), 10.0)
            left = max(0.5, timeout_s)
            t = self._tracker.wait_for(lambda t: math.isfinite(t.heartbeat_age_s), left)
            if t is not None:
                self.flavour.check_heartbeat(t.autopilot, t.vehicle_type, f"vehicle {self.vehicle_id} on {self.url}")
                return
        raise AutopilotTimeout(
            f"vehicle {self.vehicle_id}: no heartbeat from sysid {self.sysid} component {self.compid} "
            f"on {self.url} within {timeout_s:g} s"
        )

    async def _attach_plugins(self, system) -> None:
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync

        self._system = system
        self._action_plugin = ActionAsync(system)
        self._direct = MavlinkDirectAsync(system)
        self._tasks.append(asyncio.ensure_future(self._rx()))

    def set_rates(self, rates_hz: dict[str, float]) -> None:
        for name, rate in rates_hz.items():
            msg_id = _MSG_IDS.get(name.upper())
            if msg_id is None:
                raise ValueError(f"set_rates: unknown MAVLink message {name!r}, expected one of {sorted(_MSG_IDS)}")
            if not math.isfinite(rate):
                raise ValueError(f"set_rates: rate of {name} must be finite Hz, got {rate!r}")
            interval_us = -1.0 if rate < 0 else (0.0 if rate == 0 else 1e6 / rate)
            self.command_long(MAV_CMD["SET_MESSAGE_INTERVAL"], (float(msg_id), interval_us), f"SET_MESSAGE_INTERVAL {name}")

    def _setpoint_message(self, xy_mission, alt_m: float, time_boot_ms: int):
        xy = (float(xy_mission[0]), float(xy_mission[1]))
        if not (math.isfinite(xy[0]) and math.isfinite(xy[1]) and math.isfinite(alt_m)):
            raise ValueError(f"setpoint: expected finite east_m, north_m, alt_m, got {xy}, {alt_m!r}")
        common = {"time_boot_ms": int(time_boot_ms) & 0xFFFFFFFF, "target_system": self.sysid,
                  "target_component": self.compid, "type_mask": TYPE_MASK_POSITION,
                  "vx": 0.0, "vy": 0.0, "vz": 0.0, "afx": 0.0, "afy": 0.0, "afz": 0.0, "yaw": 0.0, "yaw_rate": 0.0}
        if self.setpoint_frame == "global_int":
            lat, lon = linkmodel.encode_setpoint_global(self.geo, xy)
            f = dict(common, coordinate_frame=FRAME_GLOBAL_INT, lat_int=int(lat), lon_int=int(lon),
                     alt=linkmodel.setpoint_alt_amsl(self.alt_ref_amsl_m, alt_m))
            return self._message("SET_POSITION_TARGET_GLOBAL_INT", f)
        t = self._tracker.snapshot()
        if not t.origin_set:
            raise AutopilotError(f"vehicle {self.vehicle_id}: local_ned setpoint needs GPS_GLOBAL_ORIGIN, none received yet")
        north, east = linkmodel.encode_setpoint_local(self.geo, self.flavour.name, xy, (t.origin_lat_e7, t.origin_lon_e7))
        down = linkmodel.setpoint_down_m(self.alt_ref_amsl_m, alt_m, t.origin_alt_mm)
        f = dict(common, coordinate_frame=FRAME_LOCAL_NED, x=float(north), y=float(east), z=float(down))
        return self._message("SET_POSITION_TARGET_LOCAL_NED", f)

    def send_setpoint(self, xy_mission, alt_m: float, time_boot_ms: int = NO_TICK_MS) -> None:
        self._require_system()
        msg = self._latest_setpoint.set(xy_mission, alt_m, time_boot_ms)
        self._call(self._direct.send_message(msg), 5.0)
        self._counters.sent += 1
        self._setpoint_sent_s = time.monotonic()

    async def _stream(self, period_s: float) -> None:
        """As the pymavlink backend's stream: a beat is skipped when the mission's own setpoint
        went out within the period."""
        while True:
            msg = self._latest_setpoint.message()  # (built again if the EKF origin moved)
            if (msg is not None and self.keepalive_due()
                    and time.monotonic() - self._setpoint_sent_s >= period_s):
                try:
                    await self._direct.send_message(msg)
                    self._counters.sent += 1
                except Exception as e:  # keep streaming
                    log.warning("vehicle %s: setpoint resend failed: %s", self.vehicle_id, e)
            await asyncio.sleep(period_s)

    def start_setpoint_stream(self, rate_hz: float) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"start_setpoint_stream: rate_hz must be > 0, got {rate_hz!r}")
        self._require_system()
        self.stop_setpoint_stream()

        async def start():
            return asyncio.ensure_future(self._stream(1.0 / rate_hz))

        self._stream_task = self._call(start(), 5.0)

    def stop_setpoint_stream(self) -> None:
        task, self._stream_task = self._stream_task, None
        if task is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(task.cancel)

    def set_spray(self, rate: float) -> None:
        if not math.isfinite(rate) or rate < 0:
            raise ValueError(f"set_spray: rate must be a finite non-negative units/s, got {rate!r}")
        value = float(linkmodel.spray_to_actuator(rate, self.pump_max_rate))
        idx = int(self.spray_cfg.actuator_index)
        self._run_action(lambda: self._action_plugin.set_actuator(idx, value), "DO_SET_ACTUATOR")

    def hold(self) -> None:
        self.set_mode(self.flavour.hold_mode)

    def land(self) -> None:
        self.set_mode(self.flavour.land_mode)

    def rtl(self) -> None:
        self.set_mode(self.flavour.rtl_mode)

    def disarm(self) -> None:
        self._run_action(lambda: self._action_plugin.disarm(), "COMPONENT_ARM_DISARM disarm")

    def send_gcs_heartbeat(self, rate_hz: float = 1.0) -> None:
        """MAVSDK already sends a GROUND_STATION HEARTBEAT at 1 Hz from ``gcs_sysid``; nothing to start."""
        if rate_hz != 1.0:
            log.info("vehicle %s: MAVSDK sends GCS heartbeats at its own 1 Hz rate", self.vehicle_id)

    def telemetry(self) -> Telemetry:
        return self._tracker.snapshot()

    def wait_telemetry_after(self, time_boot_ms: int, timeout_s: float) -> Telemetry:
        def resend():
            msg = self._latest_setpoint.message()
            if msg is not None:
                self._call(self._direct.send_message(msg), 5.0)
                self._counters.sent += 1
        return wait_position_resending(self, time_boot_ms, timeout_s, resend)

    @property
    def counters(self) -> LinkCounters:
        return self._counters

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.stop_setpoint_stream()

        async def shutdown():
            for task in self._tasks:
                task.cancel()
            await asyncio.gather(*self._tasks, return_exceptions=True)
            m = getattr(self, "_mavsdk", None)
            if m is not None:
                m.destroy()

        try:
            if self._thread.is_alive():
                try:
                    self._call(shutdown(), 5.0)
                except Exception as e:
                    log.warning("vehicle %s: MAVSDK shutdown: %s", self.vehicle_id, e)
                self._loop.call_soon_threadsafe(self._loop.stop)
                self._thread.join(timeout=5.0)
            if not self._loop.is_running():
                self._loop.close()
        finally:
            if self._tap is not None:  # its port is free again whatever MAVSDK did
                self._tap.close()
