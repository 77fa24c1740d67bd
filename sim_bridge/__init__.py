"""Mock autopilots speaking MAVLink 2 in PX4 and ArduPilot flavours."""

from sim_bridge.faults import Faults
from sim_bridge.flavours import FLAVOURS
from sim_bridge.mock import MockAutopilot, MockGroup, Truth

__all__ = ["MockAutopilot", "MockGroup", "Truth", "Faults", "FLAVOURS"]
