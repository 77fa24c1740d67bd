"""The neighbour exchange of one agent: where it publishes its state and cell, and which
of the other UAVs' it subscribes to.

With a communication range that spans the domain (the paper's set-up) every agent hears
every state and cell (``…/uav/*/state/**``). With a shorter range the domain is cut into
zones (:func:`sprayswarm.layout.zone_grid`): the agent publishes on the key of the
zone it is in and subscribes only to the zones within its range plus a look-ahead, so the
router forwards it nothing from farther away and its traffic grows with its neighbours,
not with the swarm.

Lockstep stays exact: a subscription is declared at least two ticks before it can be
needed (a declaration reaches the router asynchronously), and a tick waits for the state
of every UAV that could be within range by then (:meth:`NeighbourLinks.candidates`).
"""

from __future__ import annotations

import logging
import math

import numpy as np

from sprayswarm import keys, layout, wire
from sprayswarm.config import Mission

log = logging.getLogger(__name__)

__all__ = ["NeighbourLinks"]

_CLS = {"state": wire.UavState, "cell": wire.UavCell}


class NeighbourLinks:
    """Publishers and subscriptions for ``UavState`` / ``UavCell`` of vehicle ``vid``, on
    ``scope``, the agent's :class:`onboard.bus.AgentBus` (handlers get decoded messages)."""

    def __init__(self, mission: Mission, vid: int, scope, on_state, on_cell, lockstep: bool):
        self.m, self.vid, self.scope = mission, vid, scope
        self.lockstep = lockstep
        self._on = {"state": on_state, "cell": on_cell}
        self.grid = layout.zone_grid(mission)
        self.range_m = float(mission.control.comm_range_m)
        step = min(mission.vehicle_model.max_speed_mps, mission.control.max_speed_mps) * mission.control.period_s
        self.step_m = step
        """The farthest a UAV moves in one control period (m)."""
        # lockstep: the zones declared at the end of tick k carry the states of tick k + 2
        # (published after the step of k + 1). The UAVs waited for then were within range +
        # 2 steps of this one at k + 1, so they publish within range + 4 steps of its
        # position at k + 1, range + 5 of the one now; one step more for slack
        self.ensure_m = self.range_m + (6 if lockstep else 3) * step
        self.want_m = self.ensure_m + 2 * step
        self._pubs: dict[tuple[str, str | None], object] = {}
        self._subs: dict[str, tuple[object, object]] = {}  # zone -> (state sub, cell sub)
        self.declared_tick: dict[str, int] = {}
        self._centre: np.ndarray | None = None
        if self.grid is None:
            for kind in ("state", "cell"):
                scope.subscriber(keys.uav_all(mission.name, kind), _CLS[kind], self._on[kind])

    @property
    def zoned(self) -> bool:
        return self.grid is not None

    def zones(self) -> set[str]:
        return set(self._subs)

    # ------------------------------------------------------------------ publish
    def _key(self, kind: str, xy) -> tuple[str, str | None]:
        chunk = self.grid.chunk(xy) if self.grid is not None else None
        return kind, chunk

    def encode_for(self, kind: str, xy, msg) -> tuple[object, bytes]:
        """The publisher for ``kind`` at position ``xy`` and the encoded ``msg``."""
        k = self._key(kind, xy)
        pub = self._pubs.get(k)
        if pub is None:
            key = (keys.uav_state if kind == "state" else keys.uav_cell)(self.m.name, self.vid, k[1])
            pub = self._pubs[k] = self.scope.publisher(key, lossless=self.lockstep)
        return pub, wire.encode(msg)

    def put(self, kind: str, xy, msg) -> None:
        pub, payload = self.encode_for(kind, xy, msg)
        pub.put(payload)

    # ------------------------------------------------------------------ subscribe
    def update(self, xy, tick: int) -> None:
        """Keep the zones within ``want_m`` subscribed (all within ``ensure_m`` now, in this
        call); release the ones beyond ``want_m``. Cheap when nothing changed."""
        if self.grid is None:
            return
        xy = np.asarray(xy, float)
        if self._centre is not None and np.hypot(*(xy - self._centre)) < self.step_m / 2:
            return
        self._centre = xy.copy()
        want = self.grid.within(xy, self.want_m)
        for z in sorted(want - set(self._subs)):
            subs = tuple(self.scope.subscriber(keys.uav_zone(self.m.name, kind, z), _CLS[kind], self._on[kind])
                         for kind in ("state", "cell"))
            self._subs[z] = subs
            self.declared_tick[z] = tick
        for z in sorted(set(self._subs) - want):
            for sub in self._subs.pop(z):
                self.scope.release(sub)
            self.declared_tick.pop(z, None)

    def candidates(self, own_xy, states: dict[int, wire.UavState], tick: int, start_xy: dict[int, np.ndarray]) -> set[int]:
        """Lockstep: the UAVs whose tick-``tick`` state this one must wait for, i.e. every
        one that can be within range at ``tick``: within range + 2 steps of ``own_xy`` at
        the previous tick (their start position at tick 0).

        A UAV not heard at the previous tick is not waited for, whether it was heard before or
        never: had it been within the zones this one subscribes to (range + 6 steps, declared
        two ticks ahead), its state would have come. Waiting for a never-heard UAV by its start
        position, as before, stalled a 256-UAV run at 20 s a tick once an agent flew near where
        another had started and left."""
        others = set(start_xy) - {self.vid}
        if self.grid is None:
            return others
        reach = self.range_m + 2 * self.step_m + 1e-9
        own = np.asarray(own_xy, float)
        out = set()
        for v in others:
            s = states.get(v)
            if s is not None and s.tick == tick - 1:
                p = (s.east_m, s.north_m)
            elif tick == 0:
                p = start_xy[v]
            else:
                continue  # silent last tick (or never heard): not waited for again
            if math.hypot(p[0] - own[0], p[1] - own[1]) <= reach:
                out.add(v)
        return out

    def expected(self, own_xy, states: dict[int, wire.UavState]) -> set[int]:
        """The UAVs last heard within range: losing all of them is a lost link (failsafe);
        a UAV that is simply far from the others has no one to lose."""
        if self.grid is None:
            return set(states) - {self.vid}
        own = np.asarray(own_xy, float)
        return {v for v, s in states.items()
                if v != self.vid and math.hypot(s.east_m - own[0], s.north_m - own[1]) <= self.range_m}
