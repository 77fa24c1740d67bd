"""A run directory that is valid at every moment of a ``run``, so a ground station killed at any
time (SIGKILL: no clean-up code runs) leaves what was flown readable by ``report``.

Every ``every_ticks`` ticks (and at the end) :class:`LiveOutputs` appends the new rows of
``timeseries.csv`` and ``mass.csv`` with one ``write`` each (whole lines: a kill cannot leave
half a row) and replaces ``summary.json`` atomically with the summary of what has been flown so
far, marked ``"partial": true``. The finished run's :func:`outputs.write_run` then rewrites them
all, figures included.
"""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path

import numpy as np

from . import scenario
from .outputs import MASS_SERIES, SUMMARY, TIMESERIES, summary_json, timeseries_header, timeseries_row

__all__ = ["LiveOutputs"]


def _append(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, text.encode())
    finally:
        os.close(fd)


class LiveOutputs:
    def __init__(self, out: Path, mission, tracker, every_ticks: int = 10, extra=None):
        self.out, self.m, self.tracker, self.every = Path(out), mission, tracker, max(1, int(every_ticks))
        self.extra = extra or (lambda: {})
        self.track = scenario.SourceTrack(tuple(tracker.sources))
        self.rows = 0
        self.mass_rows = 0
        ids = mission.vehicle_ids
        buf = io.StringIO()
        csv.writer(buf).writerow(timeseries_header(ids))
        (self.out / TIMESERIES).write_text(buf.getvalue())
        (self.out / MASS_SERIES).write_text("t_s,P_total\n")

    def tick(self, ticks: list, pos, sprayed) -> None:
        if len(ticks) % self.every == 0:
            self.flush(ticks, pos, sprayed)

    def flush(self, ticks: list, pos, sprayed) -> None:
        buf = io.StringIO()
        w = csv.writer(buf)
        for r in ticks[self.rows:]:
            w.writerow(timeseries_row(r.t_s, r.mass_start, r.pos[:, 0], r.pos[:, 1], r.spray_rate, r.sprayed,
                                      r.in_area, self.track.nearest_distance(r.t_s, r.pos)))
        self.rows = len(ticks)
        mt, mv = self.tracker.mass_t, self.tracker.mass
        mass = "".join(f"{t!r},{v!r}\n" for t, v in zip(mt[self.mass_rows:], mv[self.mass_rows:]))
        self.mass_rows = len(mt)
        _append(self.out / TIMESERIES, buf.getvalue())
        _append(self.out / MASS_SERIES, mass)
        if not ticks:
            return
        s = self.tracker.result(ticks, np.asarray(pos), np.asarray(sprayed)).summary()
        s.update(self.extra())
        s.update(partial=True, domain=[self.m.domain.width_m, self.m.domain.height_m],
                 mode=f"run/{self.m.run.clock}")
        tmp = self.out / (SUMMARY + ".tmp")
        tmp.write_text(summary_json(s))
        os.replace(tmp, self.out / SUMMARY)
