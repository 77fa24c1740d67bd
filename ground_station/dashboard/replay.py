"""Replay a finished run directory (``sim`` or ``run`` output) into a :class:`DashboardState`.

The time series (``timeseries.csv``) gives, per tick, each UAV's position, spray rate,
cumulative spray and in-area flag, and ``P_total``; ``field.npy`` (if present) is shown
as a static concentration map. The mission comes from ``RUN_DIR/mission.toml`` (``run``),
else ``--config``, else the ``config`` path recorded in ``summary.json`` (``sim``).

Playback maps wall time to mission time: ``t = t_0 + speed·(wall − wall_0)``; at the end
it loops (``loop=True``) or holds the last frame.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from pathlib import Path
from typing import Callable

from sprayswarm import wire
from sprayswarm.config import ConfigError, Mission, load_mission

from .state import P_LABEL_RUN, DashboardState

__all__ = ["ReplayError", "ReplaySource", "find_mission"]

log = logging.getLogger(__name__)


class ReplayError(ValueError):
    """The run directory cannot be replayed; the message is one line."""


def find_mission(run_dir: Path, config: Path | None = None) -> Mission:
    """The mission of ``run_dir``: ``mission.toml`` in it, else ``config``, else summary's ``config``."""
    import json

    run_dir = Path(run_dir)
    candidates: list[Path] = []
    if (run_dir / "mission.toml").is_file():
        candidates.append(run_dir / "mission.toml")
    if config is not None:
        candidates.append(Path(config))
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError):
        summary = None
    recorded = summary.get("config") if isinstance(summary, dict) else None
    if isinstance(recorded, str) and recorded:
        candidates.append(Path(recorded))
    for path in candidates:
        if path.is_file():
            try:
                return load_mission(path)
            except ConfigError as err:
                raise ReplayError(f"replay {run_dir}: {err}") from None
    raise ReplayError(f"replay {run_dir}: no mission.toml in the run directory; pass --config MISSION.toml")


class ReplaySource:
    """Feeds a run directory's time series into a dashboard state over time.

    ``speed`` is the playback factor (> 0); ``loop`` restarts at the end, otherwise the
    last frame is held. :meth:`attach` binds the state and its lock, :meth:`start` runs
    the playback thread, :meth:`advance_to` is the deterministic step used by it.
    """

    def __init__(self, run_dir: Path, speed: float = 1.0, *, config: Path | None = None, loop: bool = True,
                 wall_clock: Callable[[], float] = time.monotonic) -> None:
        from ground_station.outputs import load_run

        if not (isinstance(speed, (int, float)) and math.isfinite(speed) and speed > 0):
            raise ReplayError(f"speed: expected a finite number > 0, got {speed!r}")
        run_dir = Path(run_dir)
        if not (run_dir / "timeseries.csv").is_file() or not (run_dir / "summary.json").is_file():
            raise ReplayError(f"replay {run_dir}: expected a run directory with summary.json and timeseries.csv")
        self.run_dir = run_dir
        from ground_station.report.readers import ReportError, read_summary, read_timeseries_checked

        try:  # checked first, as the report checks them: a bad summary is named as such (not as a missing
            # mission), and a non-finite reading as its line (it stopped the playback thread, the page frozen)
            summary = read_summary(run_dir / "summary.json")
            read_timeseries_checked(run_dir / "timeseries.csv", summary["vehicle_ids"])
        except ReportError as err:
            raise ReplayError(f"replay {run_dir}: {err}") from None
        self.mission = find_mission(run_dir, config)
        try:
            self.data = load_run(run_dir)
        except (OSError, ValueError, KeyError) as err:
            raise ReplayError(f"replay {run_dir}: cannot read the run: {err}") from None
        if len(self.data.t) == 0:
            raise ReplayError(f"replay {run_dir}: timeseries.csv holds no rows")
        self.speed = float(speed)
        self.loop = bool(loop)
        self._wall = wall_clock
        self._t_play = float(self.data.t[0])
        self._next = 0  # next row to emit
        self._wall0 = wall_clock()
        self.state: DashboardState | None = None
        self._lock: threading.Lock | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.finished = False
        caps = {v.id: v.tank_capacity for v in self.mission.vehicles}
        self._caps = [caps.get(vid, math.inf) for vid in self.data.vehicle_ids]

    # ------------------------------------------------------------------ wiring
    def new_state(self) -> DashboardState:
        """A fresh :class:`DashboardState` for this mission, marked as replay."""
        st = DashboardState(self.mission, source="replay")
        if self.data.concentration_map is not None:
            t_max = self.data.summary.get("t_max")
            when = f" (t = {float(t_max):.2f} s)" if isinstance(t_max, (int, float)) else ""
            st.set_static_field(self.data.concentration_map, f"ρ at the peak of ∫ρ{when}, static, from field.npy")
        return st

    def attach(self, state: DashboardState, lock: threading.Lock | None = None) -> None:
        self.state = state
        self._lock = lock or threading.Lock()

    def clock(self) -> float:
        """Current playback mission time, seconds (the state's ``now_s``)."""
        return self._t_play

    # ------------------------------------------------------------------ playback
    def _emit(self, k: int) -> None:
        d, st = self.data, self.state
        assert st is not None
        t = float(d.t[k])
        dt = float(d.t[k] - d.t[k - 1]) if k > 0 else 0.0
        alt = self.mission.geo.flight_alt_m
        for j, vid in enumerate(d.vehicle_ids):
            x, y = float(d.east_m[k, j]), float(d.north_m[k, j])
            vx = (x - float(d.east_m[k - 1, j])) / dt if dt > 0 else 0.0
            vy = (y - float(d.north_m[k - 1, j])) / dt if dt > 0 else 0.0
            st.apply_message(wire.UavState(vehicle_id=vid, tick=k, t_s=t, east_m=x, north_m=y, alt_m=alt,
                                           vel_east_mps=vx, vel_north_mps=vy), t)
            u = st.uavs[vid]
            u.spray_rate = float(d.spray_rate[k, j])
            u.sprayed_total = float(d.spray_cum[k, j])
            u.in_area = bool(d.in_area[k, j])
            u.tank_left = max(0.0, self._caps[j] - u.sprayed_total) if math.isfinite(self._caps[j]) else math.inf
        st.tick = k
        st.add_p_sample(t, float(d.P[k]), P_LABEL_RUN)

    def _restart(self) -> None:
        st = self.state
        assert st is not None
        for u in st.uavs.values():
            u.trail.clear()
        st.p_t.clear()
        st.p_v.clear()
        st.t_s = 0.0
        self._next = 0

    def advance_to(self, t_s: float) -> int:
        """Emit every row with ``t <= t_s`` not yet emitted; returns how many were emitted."""
        if self.state is None:
            raise RuntimeError("ReplaySource.attach(state) first")
        n = 0
        assert self._lock is not None
        with self._lock:
            self._t_play = float(t_s)
            while self._next < len(self.data.t) and self.data.t[self._next] <= t_s + 1e-9:
                self._emit(self._next)
                self._next += 1
                n += 1
        return n

    @property
    def done(self) -> bool:
        return self._next >= len(self.data.t)

    def _run(self) -> None:
        t0 = float(self.data.t[0])
        t_end = float(self.data.t[-1])
        self._wall0 = self._wall()
        while not self._stop.is_set():
            t = t0 + self.speed * (self._wall() - self._wall0)
            self.advance_to(min(t, t_end))
            if self.done:
                if not self.loop:
                    self.finished = True
                    log.info("replay of %s finished at t = %.2f s", self.run_dir, t_end)
                    return
                if self._stop.wait(1.0):  # hold the last frame for a moment, then loop
                    return
                with self._lock:
                    self._restart()
                self._wall0 = self._wall()
            self._stop.wait(0.02)

    def start(self) -> "ReplaySource":
        if self.state is None:
            self.attach(self.new_state())
        self._thread = threading.Thread(target=self._run, name="dashboard-replay", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    def __enter__(self) -> "ReplaySource":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
