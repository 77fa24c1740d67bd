"""MockAutopilot: one simulated vehicle speaking real MAVLink 2 on its own UDP socket.

Following the PX4 SITL convention the mock *sends to* ``127.0.0.1:<port>``
(vehicle ``i`` to ``14540+i``), so a ground station listening with
``udpin:127.0.0.1:<port>`` (pymavlink) or ``udpin://127.0.0.1:<port>`` (MAVSDK)
reaches it, and it answers whoever talks back to its socket.

What differs between PX4 and ArduPilot lives in :mod:`sim_bridge.flavours`, the
autopilot's own failsafes in :mod:`sim_bridge.failsafe`.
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

One module per concern (one class, :class:`MockAutopilot`, assembled from their mixins):

- :mod:`sim_bridge.mock.autopilot`: construction, lifecycle, the wall-clock tick;
- :mod:`sim_bridge.mock.endpoint`: the UDP socket, framing, signing, tlog, frame faults;
- :mod:`sim_bridge.mock.commands`: the inbound message and ``MAV_CMD_*`` handlers;
- :mod:`sim_bridge.mock.vehicle`: clocks, parameters, modes, the physics step, the truth;
- :mod:`sim_bridge.mock.telemetry`: the streams, their intervals and requested messages;
- :mod:`sim_bridge.mock.group`: :class:`MockGroup`, many mocks on two threads.

Everything that was importable from ``sim_bridge.mock`` before the split still is.
"""

from sim_bridge.mock.autopilot import MockAutopilot, SpraySettings
from sim_bridge.mock.commands import FORCE_DISARM_MAGIC, GLOBAL_FRAMES_AMSL, GLOBAL_FRAMES_REL, OFFBOARD_TAKEOFF_MIN_M
from sim_bridge.mock.group import MockGroup
from sim_bridge.mock.telemetry import DEFAULT_INTERVALS_S, SENSORS
from sim_bridge.mock.vehicle import LANDED_IN_AIR, LANDED_LANDING, LANDED_ON_GROUND, LANDED_TAKEOFF, Truth
from sprayswarm.signing import SIGNING_EPOCH_S, signing_timestamp_now

__all__ = [
    "MockAutopilot", "MockGroup", "Truth", "SpraySettings", "SIGNING_EPOCH_S", "signing_timestamp_now",
    "DEFAULT_INTERVALS_S", "SENSORS", "FORCE_DISARM_MAGIC", "OFFBOARD_TAKEOFF_MIN_M",
    "GLOBAL_FRAMES_AMSL", "GLOBAL_FRAMES_REL",
    "LANDED_ON_GROUND", "LANDED_IN_AIR", "LANDED_TAKEOFF", "LANDED_LANDING",
]
