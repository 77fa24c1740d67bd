"""The vehicles a mission flies on without: agents that died, and the ones that came back.

:meth:`LostVehicles.lose` is the one hook (``Supervisor(on_lost=...)``) for a dead process
that flew vehicles. It is also called when a vehicle's Zenoh liveliness token goes away,
whichever comes first. During the mission it records the loss, tells every process
(an ``Event`` of kind ``vehicle_lost`` on ``…/events``, which the dashboard shows) and lets
the mission go on: the other agents drop the vehicle from their partition (they see the same
liveliness token go), its autopilot's failsafe flies it, and in lockstep its mock steps on
the ground station's clock (``sim_bridge.failsafe``), so the plume still has its true
position. Before the mission starts a dead agent fails the start-up, as any child does.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from sprayswarm import wire

from .supervisor import ChildFailed

log = logging.getLogger(__name__)

__all__ = ["LostVehicles"]


class LostVehicles:
    """``publish(event)`` sends an Event to every process; ``record(event)`` keeps it in the
    run's own event list; ``mission_t()`` is the mission time now (s)."""

    def __init__(self, vehicle_ids, publish: Callable[[wire.Event], None], record: Callable[[wire.Event], None],
                 mission_t: Callable[[], float]):
        self.ids = set(vehicle_ids)
        self._publish, self._record, self._mission_t = publish, record, mission_t
        self._lock = threading.Lock()
        self.lost: dict[int, dict] = {}
        self.history: list[dict] = []
        self.state = "starting"  # "starting" → "flying" → "over"

    def _event(self, severity: str, kind: str, vid: int, text: str) -> None:
        ev = wire.Event(t_s=max(0.0, float(self._mission_t())), source="ground_station", severity=severity,
                        kind=kind, text=text, vehicle_id=vid)
        self._record(ev)
        try:
            self._publish(ev)
        except Exception:  # noqa: BLE001 - the record is what matters; the router may be going
            log.debug("vehicle event not published", exc_info=True)

    def lose(self, ids, reason: str, dead_since_wall: float | None = None) -> list[int]:
        """The hook: vehicles ``ids`` have no agent any more. Returns the newly lost ones.
        Raises :class:`ChildFailed` before the mission has started (a failed start-up).

        ``dead_since_wall``: the agent died after this wall time (``time.time()``; the
        supervisor's last sight of its process). A vehicle already lost since then (its
        liveliness token, which often goes first) has had this death counted, even if a
        restarted agent has rejoined since: the supervisor's late news of the old process
        does not lose it again."""
        with self._lock:
            if self.state == "starting":
                raise ChildFailed(reason)
            if self.state == "over":
                return []
            counted = set() if dead_since_wall is None else {
                r["vehicle_id"] for r in self.history if r["event"] == "lost" and r["wall_s"] >= dead_since_wall}
            new = [int(v) for v in ids if int(v) in self.ids and int(v) not in self.lost and int(v) not in counted]
            t = float(self._mission_t())
            for v in new:
                rec = {"vehicle_id": v, "t_s": t, "wall_s": time.time(), "reason": reason, "event": "lost"}
                self.lost[v] = rec
                self.history.append(rec)
        for v in new:
            log.warning("vehicle %d lost (%s): flying on without it", v, reason)
            self._event("critical", "vehicle_lost", v,
                        f"vehicle {v} lost ({reason}): the swarm flies on without it; its autopilot's failsafe "
                        "takes over")
        return new

    def back(self, vid: int, stage: str, text: str = "") -> None:
        """Vehicle ``vid``'s agent is back: ``stage`` "rejoined" (flying in the swarm again) or
        "stays_out" (it stays out, ``text`` says why)."""
        with self._lock:
            if vid not in self.lost or self.state != "flying" or (self.history and self.history[-1]["vehicle_id"] == vid
                                                                   and self.history[-1]["event"] == stage):
                return
            rec = {"vehicle_id": vid, "t_s": float(self._mission_t()), "wall_s": time.time(), "event": stage,
                   "reason": text}
            self.history.append(rec)
            if stage == "rejoined":
                del self.lost[vid]
        if stage == "rejoined":
            self._event("warning", "vehicle_rejoined", vid, f"vehicle {vid} rejoined the swarm")

    def lost_now(self) -> set[int]:
        """The vehicles lost and not back."""
        with self._lock:
            return set(self.lost)

    def ever_lost(self, ids) -> bool:
        """Whether any of ``ids`` was lost during the mission (it may have rejoined since)."""
        with self._lock:
            return any(r["event"] == "lost" and r["vehicle_id"] in set(ids) for r in self.history)

    def summary(self) -> dict:
        with self._lock:
            return {"lost_vehicles": sorted(self.lost), "vehicle_events": list(self.history)}
