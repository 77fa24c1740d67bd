"""The onboard agent's autopilot links.

``BACKENDS[vehicle.backend]`` is a link class implementing
:class:`~onboard.autopilot.base.AutopilotLink`; :func:`open_autopilot` builds one
from the mission config. Backends import lazily (``mavsdk`` loads a native library).
"""

from __future__ import annotations

import importlib
import time
from collections.abc import Callable
from typing import Any

from .base import (
    AutopilotError,
    AutopilotLink,
    AutopilotTimeout,
    CommandFailed,
    CommandTimeout,
    LinkCounters,
    PreflightFailed,
    Telemetry,
    UnsupportedAutopilot,
)
from .flavours import AUTOPILOTS, Flavour, get_flavour

__all__ = [
    "BACKENDS",
    "AUTOPILOTS",
    "open_autopilot",
    "default_url",
    "AutopilotLink",
    "AutopilotError",
    "AutopilotTimeout",
    "CommandFailed",
    "CommandTimeout",
    "PreflightFailed",
    "UnsupportedAutopilot",
    "Telemetry",
    "LinkCounters",
    "Flavour",
]


class _Lazy:
    """Registry entry resolving ``module:Class`` on first use."""

    def __init__(self, module: str, name: str):
        self.module, self.name = module, name

    def resolve(self) -> type[AutopilotLink]:
        return getattr(importlib.import_module(self.module, __name__), self.name)

    def __call__(self, *args: Any, **kwargs: Any) -> AutopilotLink:
        return self.resolve()(*args, **kwargs)

    def __repr__(self) -> str:
        return f"<backend {self.module}:{self.name}>"


BACKENDS: dict[str, _Lazy] = {
    "pymavlink": _Lazy(".pymavlink_backend", "PymavlinkLink"),
    "mavsdk": _Lazy(".mavsdk_backend", "MavsdkLink"),
}


def default_url(vehicle_cfg) -> str:
    """``connection = "mock"`` -> ``udpin:127.0.0.1:<port>`` (the mock sends to 14540+id)."""
    if vehicle_cfg.connection == "mock":
        return f"udpin:127.0.0.1:{vehicle_cfg.port}"
    return vehicle_cfg.connection


def open_autopilot(
    vehicle_cfg,
    mission,
    url: str | None = None,
    clock: Callable[[], float] = time.monotonic,
    **kwargs: Any,
) -> AutopilotLink:
    """Open the link of ``vehicle_cfg`` (a ``mission.vehicles[i]``) with its configured backend.

    ``url`` overrides the vehicle's connection; ``clock`` is the monotonic seconds source used
    for every timeout; extra ``kwargs`` go to the backend (``gcs_sysid``, by default the
    vehicle's ``agent_system_id``, ``tlog_path``,
    ``command_timeout_s``, ``command_retries``, ``on_status_text``). The signing key file, if
    set, is loaded with :func:`sprayswarm.signing.load_signing_key`.
    """
    from sprayswarm.geo import GeoFrame

    try:
        backend = BACKENDS[vehicle_cfg.backend]
    except KeyError:
        raise ValueError(
            f"vehicles.backend: expected one of {sorted(BACKENDS)}, got {vehicle_cfg.backend!r}"
        ) from None
    kwargs.setdefault("gcs_sysid", vehicle_cfg.agent_system_id)  # (the GCS identity the failsafe counts)
    key = None
    if vehicle_cfg.signing_key_file:
        from sprayswarm.signing import load_signing_key

        key = load_signing_key(vehicle_cfg.signing_key_file)
    return backend(
        url=url or default_url(vehicle_cfg),
        sysid=vehicle_cfg.sysid,
        compid=vehicle_cfg.component_id,
        vehicle_id=vehicle_cfg.id,
        flavour=get_flavour(vehicle_cfg.flavour),
        geo=GeoFrame.from_mission(mission.geo),
        spray_cfg=mission.spray,
        pump_max_rate=mission.vehicle_model.pump_max_rate,
        setpoint_frame=mission.run.setpoint_frame,
        signing_key=key,
        clock=clock,
        **kwargs,
    )
