"""A ``run``'s records, streamed to its run directory as it flies: the directory is valid at every
moment (a ground station killed by SIGKILL, with no clean-up, leaves what was flown readable by
``report``), and the ground station's memory does not grow with the mission's length.

Every ``every_ticks`` ticks (and at the end) :class:`LiveOutputs` appends the new rows of
``timeseries.csv``, ``mass.csv`` and ``ticks.bin`` (:mod:`.records`) with one ``write`` each
(whole rows: a kill cannot leave half a row) and replaces ``summary.json`` atomically with the
summary of what has been flown so far, marked ``"partial": true``. Between flushes it holds at
most ``every_ticks`` records; what the summary needs (the ∫ρ peak, each UAV's first tick in its
area, the totals) it keeps as running values. :meth:`LiveOutputs.result` builds the finished
run's result from the files, so :func:`outputs.write_run` then rewrites them (figures included)
from exactly what was recorded.
"""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path

import numpy as np

from . import scenario
from .outputs import MASS_SERIES, SUMMARY, TIMESERIES, summary_json, timeseries_header, timeseries_row
from .records import TICKS_FILE, TickStore
from .simulate import SimResult, TickRecord, summary_of

__all__ = ["LiveOutputs", "read_mass", "mission_time_reached"]


def _append(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, text.encode())
    finally:
        os.close(fd)


def read_mass(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(times, ∫ρ) of a ``mass.csv``; the values are ``repr`` of float64, so read back exactly."""
    data = np.loadtxt(path, delimiter=",", skiprows=1, dtype=float, ndmin=2).reshape(-1, 2)
    return data[:, 0], data[:, 1]


def mission_time_reached(run_dir: Path) -> float | None:
    """The mission time of the last row of a (running) run's ``timeseries.csv``, written every
    second of mission; None before the first row (for tools watching a live run)."""
    try:
        with (Path(run_dir) / TIMESERIES).open("rb") as f:
            f.seek(max(0, f.seek(0, 2) - 65536))
            lines = f.read().decode(errors="replace").splitlines()
    except OSError:
        return None
    for line in reversed(lines[1:]):
        try:
            return float(line.split(",", 1)[0])
        except ValueError:
            continue
    return None


class LiveOutputs:
    def __init__(self, out: Path, mission, tracker, every_ticks: int = 10, extra=None):
        self.out, self.m, self.tracker, self.every = Path(out), mission, tracker, max(1, int(every_ticks))
        self.extra = extra or (lambda: {})
        self.track = scenario.SourceTrack(tuple(tracker.sources))
        n = len(mission.vehicles)
        self.ticks = TickStore(self.out / TICKS_FILE, n)
        self._pending: list[TickRecord] = []  # records not yet in timeseries.csv
        self._arrival: list[float | None] = [None] * n  # each UAV's first tick in its area
        buf = io.StringIO()
        csv.writer(buf).writerow(timeseries_header(mission.vehicle_ids))
        (self.out / TIMESERIES).write_text(buf.getvalue())
        (self.out / MASS_SERIES).write_text("t_s,P_total\n")

    def tick(self, rec: TickRecord, pos, sprayed) -> None:
        """Record one tick (``pos``, ``sprayed``: positions and cumulative spray at its end)."""
        self.ticks.append(rec)
        self._pending.append(rec)
        for j in np.flatnonzero(rec.in_area):
            if self._arrival[j] is None:
                self._arrival[j] = float(rec.t_s)
        if len(self.ticks) % self.every == 0:
            self.flush(pos, sprayed)

    def flush(self, pos, sprayed) -> None:
        buf = io.StringIO()
        w = csv.writer(buf)
        for r in self._pending:
            w.writerow(timeseries_row(r.t_s, r.mass_start, r.pos[:, 0], r.pos[:, 1], r.spray_rate, r.sprayed,
                                      r.in_area, self.track.nearest_distance(r.t_s, r.pos)))
        self._pending = []
        mt, mv = self.tracker.take_mass()
        mass = "".join(f"{float(t)!r},{float(v)!r}\n" for t, v in zip(mt, mv))
        self.ticks.flush()
        _append(self.out / TIMESERIES, buf.getvalue())
        _append(self.out / MASS_SERIES, mass)
        if not len(self.ticks):
            return
        s = self.summary(pos, sprayed)
        s.update(self.extra())
        s.update(partial=True, domain=[self.m.domain.width_m, self.m.domain.height_m],
                 mode=f"run/{self.m.run.clock}")
        tmp = self.out / (SUMMARY + ".tmp")
        tmp.write_text(summary_json(s))
        os.replace(tmp, self.out / SUMMARY)

    def summary(self, pos, sprayed) -> dict:
        """The summary of what was flown so far, from running values (nothing re-read)."""
        tr = self.tracker
        return summary_of(self.m, P_max=tr.P_max, t_max=tr.t_max, P_final=tr.P_last,
                          t_final=len(self.ticks) * self.m.control.period_s, spray=np.asarray(sprayed),
                          wasted=tr.wasted, neutralized=tr.removed, injected=tr.plume.ledger.injected,
                          max_balance_error=tr.max_err, arrival=list(self._arrival), extra={})

    def result(self, pos, sprayed) -> SimResult:
        """Everything flown, for the end-of-run outputs: the records and ∫ρ as written."""
        self.flush(pos, sprayed)
        return self.tracker.result(self.ticks, np.asarray(pos), np.asarray(sprayed),
                                   mass=read_mass(self.out / MASS_SERIES))
