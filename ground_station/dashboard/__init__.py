"""The ground-station dashboard: a web page showing a mission live (over Zenoh) or in replay.

``python -m ground_station monitor CONFIG`` and ``python -m ground_station replay RUN_DIR``
serve it; :func:`start_dashboard` serves it during ``run``.
"""

from .replay import ReplayError, ReplaySource
from .server import DashboardServer, add_parsers, cmd_monitor, cmd_replay, start_dashboard
from .state import Alert, DashboardState

__all__ = [
    "Alert",
    "DashboardServer",
    "DashboardState",
    "ReplayError",
    "ReplaySource",
    "add_parsers",
    "cmd_monitor",
    "cmd_replay",
    "start_dashboard",
]
