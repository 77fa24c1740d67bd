"""Shared helpers of ``python -m benchmarks``: machine description, statistics, tables.

Every benchmark part returns ``list[dict]`` rows; a row may carry ``target`` (text) and
``met`` (True / False / None). Nothing here asserts: targets are reported, not enforced.
"""

from __future__ import annotations

import datetime as _dt
import logging
import math
import os
import platform
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from sprayswarm.process import proc_cpu_s, usable_cores

__all__ = [
    "REPO",
    "machine_info",
    "load_avg",
    "speed_probe",
    "median",
    "percentile",
    "met_text",
    "format_table",
    "format_header",
    "failed_row",
    "split_tables",
    "proc_cpu_s",
    "usable_cores",
]

log = logging.getLogger(__name__)

REPO = Path(__file__).resolve().parent.parent


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def load_avg() -> str:
    """``os.getloadavg()`` as ``"1.2 3.4 5.6"`` (1, 5, 15 min), or ``"n/a"``."""
    try:
        return " ".join(f"{x:.1f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


PROBE_PERIODS = 15
"""Plume periods the speed probe times (after two to warm up)."""


def speed_probe(periods: int = PROBE_PERIODS) -> float:
    """The machine's speed now: ms of thread CPU per period of a fixed plume problem (a paper
    case's grid, 100², ten sub-steps, four sprayers and a source; one BLAS thread), the median
    of ``periods``. The same code gives the same number on a steady machine; this one's moved by
    up to 1.8× within minutes with nothing else running and its load average near zero (docs/
    benchmark-log.md, 2026-12-24 late night), so each part's title gives the probe before and after
    it, and rows from parts whose probes differ compare only as ratios. It times this
    repository's own plume code, so it also moves when that code does: compare probes of one
    commit."""
    from ground_station.plume import ExpSource, Grid
    from ground_station.plume.model import Plume

    plume = Plume(Grid(1.0, 1.0, 100, 100), 0.01, 0.01, sources=[ExpSource(xy=(0.8, 0.2), amplitude=20.0, decay_per_s=1.0)],
                  footprint_radius_m=0.05)
    xy = np.array([[0.3, 0.3], [0.7, 0.3], [0.75, 0.25], [0.5, 0.6]])
    rate = np.array([1.0, 2.0, 3.0, 0.5])
    times = []
    for k in range(int(periods) + 2):
        t0 = time.thread_time()
        plume.advance(0.1, xy, rate, 10)
        if k >= 2:
            times.append(time.thread_time() - t0)
    return median(times) * 1e3


def machine_info() -> dict:
    """Date (UTC), CPU model, usable cores, Python and numpy versions, load average."""
    return {
        "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC"),
        "cpu": _cpu_model(),
        "nproc": usable_cores(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "load_avg_1_5_15": load_avg(),
        "speed_probe_ms": speed_probe(),
    }


def median(xs: Sequence[float]) -> float:
    return float(np.median(np.asarray(xs, float))) if len(xs) else math.nan


def percentile(xs: Sequence[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs, float), q)) if len(xs) else math.nan


def met_text(met) -> str:
    return {True: "yes", False: "NO", None: "-"}.get(met, str(met))


def failed_row(what: str, err: BaseException | str, **extra) -> dict:
    """A row for a measurement that could not be made: the reason on one line."""
    reason = err if isinstance(err, str) else f"{type(err).__name__}: {err}"
    reason = " ".join(str(reason).split())
    if len(reason) > 200:
        reason = reason[:197] + "..."
    return {"benchmark": what, **extra, "met": False, "status": f"FAILED: {reason}"}


def split_tables(rows: list[dict]) -> list[tuple[str | None, list[dict]]]:
    """Group rows by their optional ``table`` key (first-seen order); the key is dropped."""
    groups: dict[str | None, list[dict]] = {}
    for r in rows:
        r = dict(r)
        groups.setdefault(r.pop("table", None), []).append(r)
    return list(groups.items())


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return met_text(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        a = abs(v)
        if a == 0:
            return "0"
        if a >= 1e5 or a < 1e-3:
            return f"{v:.3g}"
        if a >= 100:
            return f"{v:.0f}"
        if a >= 10:
            return f"{v:.1f}"
        return f"{v:.3g}" if a < 1 else f"{v:.2f}"
    return str(v)


def _columns(rows: list[dict]) -> list[str]:
    cols: list[str] = []
    for r in rows:
        for k in r:
            if k not in cols:
                cols.append(k)
    # target / met / status last, in that order, so every table ends the same way
    tail = [c for c in ("target", "met", "status", "note") if c in cols]
    return [c for c in cols if c not in tail] + tail


def format_table(title: str, rows: list[dict], markdown: bool = False) -> str:
    """Rows as an aligned text table (or a GitHub markdown table) under ``title``."""
    if not rows:
        return f"{title}\n  (no rows)\n"
    cols = _columns(rows)
    cells = [[_fmt(r.get(c)) for c in cols] for r in rows]
    if markdown:
        out = [f"### {title}", "", "| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
        out += ["| " + " | ".join(c.replace("|", "\\|") for c in row) + " |" for row in cells]
        return "\n".join(out) + "\n"
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(cols)]
    line = "  ".join("-" * w for w in widths)
    out = [title, line, "  ".join(c.ljust(w) for c, w in zip(cols, widths)), line]
    out += ["  ".join(v.ljust(w) for v, w in zip(row, widths)) for row in cells]
    out.append(line)
    return "\n".join(out) + "\n"


def format_header(info: dict, markdown: bool = False) -> str:
    """The machine header printed once above the tables."""
    text = (f"sprayswarm benchmarks — {info['date']}\n"
            f"machine: {info['cpu']}; nproc = {info['nproc']}; Python {info['python']}; numpy {info['numpy']}\n"
            f"load average (1/5/15 min) at start: {info['load_avg_1_5_15']} "
            f"(the machine may be shared: judge the numbers against it)\n"
            f"speed probe at start: {info['speed_probe_ms']:.2f} ms a plume period "
            f"(benchmarks.common.speed_probe: the same work each time; a part whose probe moved "
            f"ran on a machine whose speed moved)")
    if markdown:
        return "\n".join(f"{ln}  " for ln in text.splitlines()) + "\n"
    return text + "\n"
