"""What a ``run`` records without growing: every tick's :class:`~ground_station.simulate.TickRecord`
on disk (:class:`TickStore`), and a latency stream as a histogram (:class:`LogHistogram`).

An hour of 16 UAVs is 36,000 records (about 3 kB each as Python objects): kept in a list they
grew the ground station by a hundred megabytes. :class:`TickStore` appends them to
``ticks.bin`` in the run directory instead, as fixed-size rows of little-endian float64:

    tick, t_s, mass_start, balance_error,
    pos (n x 2, east/north), setpoint (n x 2), spray_rate (n), sprayed (n),
    in_area (n, 0/1), mode (n), p_total (n), removed (n), wasted (n)

so ``4 + 11 n`` numbers a tick for ``n`` UAVs (the mission's vehicles, in its order). Rows are
written whole with one ``write`` (a SIGKILL cannot leave half a row; a reader ignores a short
tail anyway), and read back exactly (float64 in, float64 out), so what ``run`` returns and the
end-of-run outputs built from it equal what the records were in memory.

It is a read-only sequence of records once written: ``len``, indexing and iteration give
:class:`TickRecord` objects; :meth:`columns` gives every field as one array over the ticks.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .simulate import TickRecord

__all__ = ["TickStore", "TICKS_FILE", "row_width", "LogHistogram"]

TICKS_FILE = "ticks.bin"
_DTYPE = np.dtype("<f8")


def row_width(n: int) -> int:
    """Numbers in one tick's row for ``n`` UAVs."""
    return 4 + 11 * n


def _slices(n: int) -> dict[str, slice]:
    out, at = {}, 4
    for name, width in (("pos", 2 * n), ("setpoint", 2 * n), ("spray_rate", n), ("sprayed", n), ("in_area", n),
                        ("mode", n), ("p_total", n), ("removed", n), ("wasted", n)):
        out[name] = slice(at, at + width)
        at += width
    return out


def _row(rec: TickRecord, n: int) -> np.ndarray:
    return np.concatenate([
        [rec.tick, rec.t_s, rec.mass_start, rec.balance_error],
        np.asarray(rec.pos, float).reshape(2 * n), np.asarray(rec.setpoint, float).reshape(2 * n),
        rec.spray_rate, rec.sprayed, np.asarray(rec.in_area, float), np.asarray(rec.mode, float), rec.p_total,
        rec.removed, rec.wasted]).astype(_DTYPE, copy=False)


class TickStore(Sequence):
    """Append-only records of ``n`` UAVs in ``path`` (created empty). :meth:`append` buffers a
    record; :meth:`flush` writes the buffered ones (the caller's plume loop does every second of
    mission, with the other run files)."""

    def __init__(self, path: Path, n: int):
        self.path, self.n = Path(path), int(n)
        self.width = row_width(self.n)
        self._slices = _slices(self.n)
        self._pending: list[np.ndarray] = []
        self._written = 0
        self._cache: np.ndarray | None = None
        self.path.write_bytes(b"")

    def append(self, rec: TickRecord) -> None:
        self._pending.append(_row(rec, self.n))
        self._cache = None

    def flush(self) -> None:
        if not self._pending:
            return
        data = np.stack(self._pending).tobytes()
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND)
        try:
            os.write(fd, data)
        finally:
            os.close(fd)
        self._written += len(self._pending)
        self._pending = []

    def _rows(self) -> np.ndarray:
        if self._cache is None:
            self.flush()
            raw = np.fromfile(self.path, dtype=_DTYPE)
            whole = raw.size // self.width * self.width
            self._cache = raw[:whole].reshape(-1, self.width)
        return self._cache

    def release(self) -> None:
        """Drop the rows read back (they are read again when next needed)."""
        self._cache = None

    def __len__(self) -> int:
        return self._written + len(self._pending)

    def columns(self) -> dict[str, np.ndarray]:
        """Every field over the ticks: ``tick``, ``t_s``, ``mass_start``, ``balance_error``
        (T,); ``pos``, ``setpoint`` (T, n, 2); the per-UAV ones (T, n)."""
        rows, n, s = self._rows(), self.n, self._slices
        cols = {"tick": rows[:, 0].astype(int), "t_s": rows[:, 1], "mass_start": rows[:, 2],
                "balance_error": rows[:, 3]}
        for name in ("pos", "setpoint"):
            cols[name] = rows[:, s[name]].reshape(-1, n, 2)
        for name in ("spray_rate", "sprayed", "p_total", "removed", "wasted"):
            cols[name] = rows[:, s[name]]
        cols["in_area"] = rows[:, s["in_area"]] != 0.0
        cols["mode"] = rows[:, s["mode"]].astype(int)
        return cols

    def _record(self, row: np.ndarray) -> TickRecord:
        n, s = self.n, self._slices
        return TickRecord(tick=int(row[0]), t_s=float(row[1]), pos=row[s["pos"]].reshape(n, 2),
                          setpoint=row[s["setpoint"]].reshape(n, 2), spray_rate=row[s["spray_rate"]],
                          sprayed=row[s["sprayed"]], in_area=row[s["in_area"]] != 0.0,
                          mode=row[s["mode"]].astype(int), p_total=row[s["p_total"]], mass_start=float(row[2]),
                          removed=row[s["removed"]], wasted=row[s["wasted"]], balance_error=float(row[3]))

    def __getitem__(self, i):
        rows = self._rows()
        if isinstance(i, slice):
            return [self._record(r) for r in rows[i]]
        return self._record(rows[i])

    def __iter__(self):
        for row in self._rows():
            yield self._record(row)


class LogHistogram:
    """Counts of positive values (seconds, say) in log-spaced bins: a stream's quantiles in
    bounded memory. ``per_decade`` bins a decade from ``lo`` to ``hi`` (values outside go to the
    end bins); :meth:`quantile` is the geometric middle of the bin holding that rank, so within
    half a bin (0.6 % at 200 a decade) of the exact quantile of the values."""

    def __init__(self, lo: float = 1e-6, hi: float = 1e4, per_decade: int = 200):
        self.lo, self.per_decade = float(lo), int(per_decade)
        self.bins = int(round(np.log10(hi / lo) * per_decade))
        self.counts = np.zeros(self.bins, np.int64)
        self.n = 0

    def append(self, x: float) -> None:
        i = int(np.log10(x / self.lo) * self.per_decade) if x > self.lo else 0
        self.counts[min(max(i, 0), self.bins - 1)] += 1
        self.n += 1

    def quantile(self, q: float) -> float:
        """The ``q`` quantile (0..1) of the values so far (NaN with none)."""
        if not self.n:
            return float("nan")
        i = int(np.searchsorted(np.cumsum(self.counts), q * (self.n - 1), side="right"))
        return float(self.lo * 10 ** ((min(i, self.bins - 1) + 0.5) / self.per_decade))
