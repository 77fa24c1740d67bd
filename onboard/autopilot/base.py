"""The autopilot link interface used by the onboard agent, its typed errors and
the telemetry snapshot shared by every backend.

A backend (``pymavlink_backend``, ``mavsdk_backend``) talks to ONE autopilot
(system id + component id) and exposes a synchronous API. Positions cross this
interface in the mission frame: ``(east_m, north_m)`` from the mission origin,
altitudes in metres above the mission origin (relative altitude).

The parts every backend shares live beside it, and this module re-exports them: the typed
errors (``errors.py``), the :class:`Telemetry` snapshot and :class:`TelemetryTracker`, which
folds decoded MAVLink messages into it (``telemetry.py``), and the flavours' pre-flight
sequences (``preflight_seq.py``).
"""

from __future__ import annotations

import abc
import logging
import math
import threading
import time
from collections.abc import Callable

log = logging.getLogger(__name__)

__all__ = [
    "AutopilotError",
    "AutopilotTimeout",
    "CommandFailed",
    "CommandTimeout",
    "PreflightFailed",
    "UnsupportedAutopilot",
    "Telemetry",
    "LinkCounters",
    "TelemetryTracker",
    "AutopilotLink",
    "PreflightSequences",
    "MAV_RESULT_NAMES",
    "NO_TICK_MS",
    "LANDED_STATE_NAMES",
    "request_telemetry",
    "STARTUP_POSITION_HZ",
    "set_waiting_rates",
    "LOCKSTEP_POSITION_HZ",
]


from .errors import (  # noqa: E402,F401 - the interface module re-exports them
    MAV_RESULT_NAMES, AutopilotError, AutopilotTimeout, CommandFailed, CommandTimeout, PreflightFailed,
    UnsupportedAutopilot,
)
from .telemetry import LANDED_STATE_NAMES, NO_TICK_MS, LinkCounters, Telemetry, TelemetryTracker  # noqa: E402,F401


# --------------------------------------------------------------------------- interface
class AutopilotLink(abc.ABC):
    """One agent's link to its autopilot. Synchronous; thread-safe where noted.

    Mission-frame arguments: ``xy_mission = (east_m, north_m)`` from the mission origin,
    ``alt_m`` above the mission origin. Every command waits for its COMMAND_ACK and
    raises :class:`CommandFailed` / :class:`CommandTimeout`.
    """

    gcs_sysid: int = 255
    """The MAVLink system id the agent sends as, its GCS identity (``vehicles.agent_system_id``);
    each backend sets its own."""

    _step_rtt_s: float = 0.0
    """Lockstep: the running mean of a step's round trip, setpoint to position
    (:func:`wait_position_resending` keeps it)."""

    def read_params(self, names, timeout_s: float, done=None) -> dict[str, float]:
        """Ask the autopilot for parameters ``names`` (PARAM_REQUEST_READ); what answered within
        ``timeout_s``, decoded to numbers (``done(params)``: enough, stop waiting). A name the
        autopilot does not have is missing from the result. This default reads none."""
        return {}

    _alive_until: float | None = None
    _deadman_tripped: bool = False

    def alive_for(self, seconds: float | None) -> None:
        """The dead man's switch of the traffic that tells the autopilot its companion lives: the
        keep-alive setpoint stream (PX4's proof of life) and the GCS heartbeat (ArduPilot's
        FS_GCS). Each goes on only while this is renewed within ``seconds`` (wall time); None:
        always (start-up, the end). The mission loop renews it on every pass: a loop that hangs
        while its process lives stops them, and the autopilot's own failsafe takes the vehicle
        (PX4 leaves OFFBOARD after COM_OF_LOSS_T, ArduPilot's GCS failsafe after FS_GCS_TIMEOUT),
        instead of holding its last target with the pump at its last rate."""
        self._alive_until = None if seconds is None else time.monotonic() + seconds
        if self._deadman_tripped:
            self._deadman_tripped = False
            log.warning("the mission loop is back: the keep-alive traffic to the autopilot goes on")

    def keepalive_due(self) -> bool:
        """Whether the keep-alive traffic may go now (see :meth:`alive_for`); a timer calls it."""
        until = self._alive_until
        if until is None or time.monotonic() < until:
            return True
        if not self._deadman_tripped:
            self._deadman_tripped = True
            log.error("the mission loop has not run for %.1f s: no more setpoints or heartbeats to the autopilot, "
                      "so that its own failsafe takes the vehicle", time.monotonic() - until)
        return False

    @abc.abstractmethod
    def connect(self, timeout_s: float) -> None:
        """Wait for a HEARTBEAT from the configured sysid/compid, else :class:`AutopilotTimeout`."""

    @abc.abstractmethod
    def set_rates(self, rates_hz: dict[str, float]) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL (511) per message name → rate (Hz; 0 = default, <0 = off)."""

    @abc.abstractmethod
    def wait_ready(self, timeout_s: float) -> Telemetry:
        """Wait for a 3D GPS fix, the EKF origin (GPS_GLOBAL_ORIGIN) and HOME_POSITION."""

    @abc.abstractmethod
    def preflight(
        self, takeoff_alt_m: float, hold_xy: tuple[float, float], stream_setpoint: bool = True
    ) -> Telemetry:
        """Flavour's pre-flight: ends armed, airborne at ``takeoff_alt_m`` (relative), in the
        position-control mode, holding ``hold_xy``. ``stream_setpoint`` keeps the keep-alive
        setpoint stream running afterwards (PX4 proof of life)."""

    @abc.abstractmethod
    def send_setpoint(self, xy_mission: tuple[float, float], alt_m: float, time_boot_ms: int = NO_TICK_MS) -> None:
        """Send one position target in the mission frame (frame from ``run.setpoint_frame``).

        In lockstep, ``time_boot_ms`` is the tick's mission ms (the mock steps once on it); the
        keep-alive stream re-sends the same stamp, which never matches a later tick."""

    @abc.abstractmethod
    def start_setpoint_stream(self, rate_hz: float) -> None:
        """Re-send the latest setpoint at ``rate_hz`` from a thread until stopped."""

    @abc.abstractmethod
    def stop_setpoint_stream(self) -> None:
        """Stop the keep-alive stream (idempotent)."""

    @abc.abstractmethod
    def set_spray(self, rate: float) -> None:
        """Command the pump to ``rate`` neutralizer units/s (positive; ``u_i`` of the paper)."""

    def stop_spray(self) -> None:
        """Spray rate 0."""
        self.set_spray(0.0)

    def stop_spray_nowait(self) -> None:
        """Spray rate 0, without waiting for the ACK: :meth:`spray_ack_state` tells what came of
        it, and the next :meth:`send_tick` supersedes it. The agent's spray lease uses it, so a
        lossy link never holds its mission loop for a command's retries. This default waits
        (:meth:`stop_spray`); a backend that sends ticks without waiting sends this so too."""
        self.stop_spray()

    def spray_ack_state(self) -> str:
        """What came of the last spray command sent without waiting (:meth:`send_tick`,
        :meth:`stop_spray_nowait`): ``"none"`` (nothing awaits an ACK: none was sent that way, or
        this backend waits for it), ``"pending"`` (within its timeout), ``"acked"`` (accepted),
        ``"lost"`` (no ACK within the timeout; counted as a retry). A rejection raises
        :class:`CommandFailed`. Once ``acked``, ``lost`` or raised, it is ``"none"``."""
        return "none"

    def send_tick(self, rate: float, xy_mission: tuple[float, float], alt_m: float,
                  time_boot_ms: int = NO_TICK_MS) -> None:
        """One control tick's outputs: the spray command for ``rate``, then the setpoint.

        This default waits for the spray command's ACK (:meth:`set_spray`). A backend may
        instead send both at once and check the ACK on the next call (see the pymavlink one)."""
        self.set_spray(rate)
        self.send_setpoint(xy_mission, alt_m, time_boot_ms)

    @abc.abstractmethod
    def hold(self) -> None:
        """Hold position (PX4 AUTO.LOITER, ArduPilot BRAKE)."""

    @abc.abstractmethod
    def land(self) -> None:
        """Land at the current position."""

    @abc.abstractmethod
    def rtl(self) -> None:
        """Return to launch."""

    @abc.abstractmethod
    def disarm(self) -> None:
        """Disarm (the autopilot refuses in flight)."""

    @abc.abstractmethod
    def send_gcs_heartbeat(self, rate_hz: float = 1.0) -> None:
        """Start the GCS HEARTBEAT thread (MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID)."""

    @abc.abstractmethod
    def telemetry(self) -> Telemetry:
        """The latest snapshot (thread-safe)."""

    @abc.abstractmethod
    def wait_telemetry_after(self, time_boot_ms: int, timeout_s: float) -> Telemetry:
        """Block until position and velocity stamped ``>= time_boot_ms`` arrived."""

    def telemetry_after_steps(self, time_boot_ms: int, timeout_s: float):
        """:meth:`wait_telemetry_after` as steps (:mod:`onboard.steps`). This default blocks the
        agent's own thread in it; a backend whose wait can be watched overrides it."""
        from onboard.steps import Call

        return (yield Call(lambda: self.wait_telemetry_after(time_boot_ms, timeout_s)))

    @property
    @abc.abstractmethod
    def counters(self) -> LinkCounters:
        """Link health counters."""

    @abc.abstractmethod
    def close(self) -> None:
        """Stop threads and close the connection (idempotent)."""

    def __enter__(self) -> "AutopilotLink":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def store_param(values: dict[str, float], cond: threading.Condition, flavour, param_id: str, raw: float,
                param_type: int) -> None:
    """A PARAM_VALUE as read: ``raw`` decoded the flavour's way (PX4 bytewise, ArduPilot cast)
    into ``values[param_id]``, the waiters on ``cond`` woken. A non-finite one is left out."""
    value = flavour.decode_param(float(raw), int(param_type))
    if math.isfinite(value):
        with cond:
            values[param_id.rstrip("\0")] = value
            cond.notify_all()


def read_params_with(ask: Callable[[list[str]], None], values: dict[str, float], cond: threading.Condition,
                     names, timeout_s: float, done=None, clock: Callable[[], float] = time.monotonic) -> dict[str, float]:
    """:meth:`AutopilotLink.read_params` on a backend's ``ask(names)`` (PARAM_REQUEST_READ for
    each) and the ``values`` its receiver fills (:func:`store_param`, under ``cond``): ask for
    all at once, and for the missing ones again half way; what came within ``timeout_s``."""
    names = list(dict.fromkeys(names))
    with cond:
        for n in names:
            values.pop(n, None)
    ask(names)
    deadline = clock() + timeout_s
    again_at = deadline - timeout_s / 2
    while True:
        with cond:
            got = {n: values[n] for n in names if n in values}
            left = deadline - clock()
            if len(got) == len(names) or (done is not None and done(got)) or left <= 0:
                return got
            if again_at is None or clock() < again_at:
                cond.wait(min(left, 0.05))
                continue
        again_at = None  # the missing ones once more, half way
        ask([n for n in names if n not in got])


def request_telemetry(link: "AutopilotLink", position_hz: float) -> None:
    """Ask for every stream the agent reads, each ACK checked (:class:`CommandFailed` /
    :class:`CommandTimeout` if one is refused): ArduPilot sends nothing on a new link but
    HEARTBEAT and STATUSTEXT until asked. Streams the agent does not read are switched off
    (interval -1), as a companion computer should, since parsing them costs CPU; an autopilot
    that refuses that is only logged."""
    # the landed state at 5 Hz: the take-off counts as over only once it says IN_AIR
    link.set_rates({"GPS_RAW_INT": 1, "LOCAL_POSITION_NED": position_hz, "GLOBAL_POSITION_INT": position_hz,
                    "SYS_STATUS": 2, "HOME_POSITION": 1, "EXTENDED_SYS_STATE": 5,
                    link.flavour.output_message: 2})
    for name in ("ATTITUDE", "VFR_HUD"):
        try:
            link.set_rates({name: -1})
        except AutopilotError as e:
            log.warning("%s (that stream stays on)", e)


def set_waiting_rates(link: "AutopilotLink") -> None:
    """A lockstep vehicle airborne and waiting for the mission's start: the position streams
    at :data:`LOCKSTEP_POSITION_HZ` and the landed state at 1 Hz (5 Hz was for the take-off's
    end). A refusal is only logged."""
    try:
        link.set_rates({"LOCAL_POSITION_NED": LOCKSTEP_POSITION_HZ, "GLOBAL_POSITION_INT": LOCKSTEP_POSITION_HZ,
                        "EXTENDED_SYS_STATE": 1})
    except AutopilotError as e:
        log.warning("%s (the streams stay at their rate)", e)


FLYING_ALTITUDE_HZ = 2.0
"""Real time, airborne, local NED setpoints: GLOBAL_POSITION_INT only gives the altitude, which
the mission holds, so it streams this slowly (:func:`set_flying_rates`)."""


def set_flying_rates(link: "AutopilotLink") -> None:
    """A real-time vehicle airborne: with local NED setpoints its position and velocity come
    from LOCAL_POSITION_NED, and GLOBAL_POSITION_INT (only the altitude then) goes down to
    :data:`FLYING_ALTITUDE_HZ`: each report costs the agent a parse, and in an agent host those
    parses queue behind one another. With global setpoints the position is in that message, so
    nothing changes. A refusal is only logged."""
    if link.setpoint_frame != "local_ned":
        return
    try:
        link.set_rates({"GLOBAL_POSITION_INT": FLYING_ALTITUDE_HZ})
    except AutopilotError as e:
        log.warning("%s (the stream stays at its rate)", e)


STARTUP_POSITION_HZ = 10.0
"""A lockstep agent's position streams until it is airborne: the pre-flight checks and the
climb each wait for a position report, at most 0.1 s late."""
LOCKSTEP_POSITION_HZ = 2.0
"""... and once it is airborne (:func:`set_waiting_rates`): until the start nothing waits on
them but the start itself, once; then the mock sends the position right after each step, so
the periodic stream only keeps the link alive (each report costs every agent a parse)."""

RESEND_AFTER_S = 0.25
"""``wait_telemetry_after`` sends the latest setpoint again after this long without it (s),
or after four of the link's running mean step round trips if that is longer."""


class LatestSetpoint:
    """The setpoint a backend last sent, which its stream resends: the message and what it was
    built from. A local NED setpoint is made against the EKF origin the autopilot reported;
    when that origin moves (PX4 sends GPS_GLOBAL_ORIGIN when its origin changes, or the origin
    was first derived from HOME_POSITION and the real one came after), resending the old bytes
    would fly the vehicle to another altitude and place. :meth:`message` then builds it again,
    from the same mission position and altitude, against the new origin (PX4 SIH, 2026-12-24:
    a climb streamed against an origin 0.56 m off stopped short of its altitude)."""

    def __init__(self, build: Callable, tracker: TelemetryTracker, frame: str, vehicle_id) -> None:
        self._build, self._tracker, self._frame, self._vid = build, tracker, frame, vehicle_id
        self._lock = threading.Lock()  # the agent's thread sets it, the stream's resends it
        self._args: tuple | None = None
        self._origin: tuple | None = None
        self._msg = None

    def _origin_now(self) -> tuple | None:
        if self._frame != "local_ned":
            return None
        t = self._tracker.snapshot()
        return (t.origin_lat_e7, t.origin_lon_e7, t.origin_alt_mm)

    def set(self, xy_mission, alt_m: float, time_boot_ms: int):
        """Build the setpoint (the backend's ``build(xy, alt_m, time_boot_ms)``), keep it, return it."""
        with self._lock:
            return self._set(xy_mission, alt_m, time_boot_ms)

    def _set(self, xy_mission, alt_m: float, time_boot_ms: int):
        origin = self._origin_now()
        msg = self._build(xy_mission, alt_m, time_boot_ms)
        self._args, self._origin, self._msg = (xy_mission, alt_m, time_boot_ms), origin, msg
        return msg

    def message(self):
        """The setpoint to resend: the last one, built again if the EKF origin moved since."""
        with self._lock:
            if self._msg is not None and self._origin_now() != self._origin:
                old = self._origin
                self._set(*self._args)
                log.info("vehicle %s: EKF origin moved (%s -> %s, lat/lon 1e-7 deg, alt mm): the streamed "
                         "setpoint is built again against it", self._vid, old, self._origin)
            return self._msg


def wait_position_resending(link, time_boot_ms: int, timeout_s: float, resend: Callable[[], None]) -> Telemetry:
    """The lockstep wait of both backends (:func:`position_steps`, blocking this thread)."""
    from onboard.steps import run_blocking

    return run_blocking(position_steps(link, time_boot_ms, timeout_s, resend))


def position_steps(link, time_boot_ms: int, timeout_s: float, resend: Callable[[], None]):
    """The lockstep wait of both backends, as steps (:mod:`onboard.steps`): position and
    velocity stamped ``>= time_boot_ms``; every :data:`RESEND_AFTER_S` without them,
    ``resend()`` the latest (stamped) setpoint. Over UDP either half of a step can be lost: a
    lost setpoint makes the autopilot step when the copy arrives, lost telemetry makes the mock
    send it again (a repeat of the stamp it just stepped on), so a lost datagram costs
    ``RESEND_AFTER_S``, not the whole timeout of every agent waiting on this one.
    :class:`AutopilotTimeout` after ``timeout_s``."""
    from .telemetry import PositionWait

    start = link._clock()
    deadline = start + timeout_s
    # a swarm whose steps take a second (256 UAVs) is slow, not losing datagrams: re-send only
    # after several of this link's usual round trips, never sooner than RESEND_AFTER_S
    rtt = link._step_rtt_s
    after = max(RESEND_AFTER_S, 4.0 * rtt)
    while True:
        t = yield PositionWait(link._tracker, time_boot_ms, max(0.0, min(after, deadline - link._clock())),
                               link._clock)
        if t is not None:
            waited = link._clock() - start
            if waited > 1e-3:  # a real round trip (not telemetry already in; a re-sent one counts too,
                # or a link slower than RESEND_AFTER_S would re-send every step and never learn)
                link._step_rtt_s = rtt + 0.2 * (waited - rtt)
            return t
        if link._clock() >= deadline:
            raise AutopilotTimeout(
                f"vehicle {link.vehicle_id}: no position stamped >= {time_boot_ms} ms within {timeout_s:g} s")
        link._counters.setpoint_resends += 1
        resend()


from .preflight_seq import PreflightSequences  # noqa: E402,F401
