"""The report's readers: ``summary.json``, ``timeseries.csv``, ``zenoh_traffic.csv`` and MAVLink
tlogs, each checked as it is read. Bad input raises :class:`ReportError`, one line naming
the file and what was expected."""

from __future__ import annotations

import csv
import json
import math
import os
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["ReportError", "ZenohTraffic", "read_summary", "read_timeseries_checked", "read_traffic", "tlog_stats",
           "REQUIRED_SUMMARY", "TRAFFIC_COLUMNS"]

REQUIRED_SUMMARY = ("mission", "algorithm", "vehicle_ids", "P_max", "t_max", "P_final", "t_final",
                    "spray_total", "spray_wasted", "mass_balance_error")
TRAFFIC_COLUMNS = ("wall_s", "key", "bytes", "kind", "vehicle_id", "tick")


class ReportError(Exception):
    """Bad input to the report: one line naming the file and what was expected."""


def _num(x, name: str, src: str) -> float:
    """A summary number; JSON cannot hold nan/inf, outputs.py writes them as strings."""
    if isinstance(x, bool) or not isinstance(x, (int, float, str)):
        raise ReportError(f"{src}: field '{name}': expected a number, got {x!r}")
    try:
        return float(x)
    except ValueError:
        raise ReportError(f"{src}: field '{name}': expected a number, got {x!r}") from None


def read_summary(path: Path) -> dict:
    """Read and normalise ``summary.json`` (numbers as floats, nan/inf strings decoded)."""
    path = Path(path)
    if not path.is_file():
        raise ReportError(f"{path}: not found (expected a sim/run output directory with summary.json)")
    try:
        s = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ReportError(f"{path}: invalid JSON: {e}") from None
    if not isinstance(s, dict):
        raise ReportError(f"{path}: expected a JSON object")
    for k in REQUIRED_SUMMARY:
        if k not in s:
            raise ReportError(f"{path}: missing field '{k}'")
    try:
        ids = [int(v) for v in s["vehicle_ids"]]
    except (TypeError, ValueError):
        raise ReportError(f"{path}: field 'vehicle_ids': expected a list of integers") from None
    if not ids:
        raise ReportError(f"{path}: field 'vehicle_ids': expected at least one vehicle")
    s["vehicle_ids"] = ids
    for k in ("P_max", "t_max", "P_final", "t_final", "mass_balance_error"):
        s[k] = _num(s[k], k, str(path))
    for k in ("spray_total", "spray_wasted", "neutralized"):
        if k not in s:
            continue
        v = s[k]
        if not isinstance(v, list) or len(v) != len(ids):
            raise ReportError(f"{path}: field '{k}': expected a list of {len(ids)} numbers (one per UAV)")
        s[k] = [_num(x, k, str(path)) for x in v]
    s.setdefault("spray_sum", float(sum(s["spray_total"])))
    s["spray_sum"] = _num(s["spray_sum"], "spray_sum", str(path))
    if "spray_balance_cv" in s:
        s["spray_balance_cv"] = _num(s["spray_balance_cv"], "spray_balance_cv", str(path))
    else:
        sp = np.asarray(s["spray_total"])
        s["spray_balance_cv"] = float(sp.std() / sp.mean()) if sp.mean() > 0 else math.nan
    arr = s.get("arrival_time_s") or {}
    if not isinstance(arr, dict):
        raise ReportError(f"{path}: field 'arrival_time_s': expected an object keyed by vehicle id")
    s["arrival_time_s"] = {str(v): (None if arr.get(str(v)) is None else _num(arr[str(v)], "arrival_time_s", str(path)))
                           for v in ids}
    if "config" in s and not isinstance(s["config"], (str, type(None))):
        raise ReportError(f"{path}: field 'config': expected the config's path, a string, got {s['config']!r}")
    if "domain" in s:
        dom = s["domain"]
        if not (isinstance(dom, list) and len(dom) == 2):
            raise ReportError(f"{path}: field 'domain': expected [width_m, height_m], got {dom!r}")
        s["domain"] = [_num(x, "domain", str(path)) for x in dom]
    ev = s.get("events", [])
    if not isinstance(ev, list) or not all(isinstance(e, dict) and "t_s" in e and "kind" in e for e in ev):
        raise ReportError(f"{path}: field 'events': expected a list of "
                          "{t_s, source, severity, kind, text, vehicle_id}")
    return s


def read_timeseries_checked(path: Path, vehicle_ids: list[int]) -> dict[str, np.ndarray]:
    """Read ``timeseries.csv`` into columns, checking the header and every row."""
    path = Path(path)
    if not path.is_file():
        raise ReportError(f"{path}: not found")
    try:
        with path.open(newline="") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise ReportError(f"{path}: unreadable CSV: {e}") from None
    if not rows:
        raise ReportError(f"{path}: empty file (expected a header t_s,P_total,uav<id>_...)")
    head = rows[0]
    need = ["t_s", "P_total"] + [f"uav{v}_{c}" for v in vehicle_ids
                                 for c in ("east_m", "north_m", "spray_rate", "spray_cum", "in_area")]
    missing = [c for c in need if c not in head]
    if missing:
        raise ReportError(f"{path}: header lacks column '{missing[0]}'")
    data = []
    for i, row in enumerate(rows[1:], start=2):
        if len(row) != len(head):
            raise ReportError(f"{path}: line {i}: expected {len(head)} fields, got {len(row)}")
        try:
            data.append([float(x) for x in row])
        except ValueError:
            raise ReportError(f"{path}: line {i}: expected numbers, got {','.join(row)[:60]!r}") from None
    if not data:
        raise ReportError(f"{path}: no data rows")
    arr = np.array(data)
    bad = np.argwhere(~np.isfinite(arr))  # (outputs.py writes none; a replay of one froze its dashboard)
    if bad.size:
        i, j = bad[0]
        raise ReportError(f"{path}: line {i + 2}, column {head[j]}: expected a finite number, got {rows[i + 1][j]!r}")
    return {h: arr[:, j] for j, h in enumerate(head)}


@dataclass
class ZenohTraffic:
    """``zenoh_traffic.csv`` as arrays, one entry per sample seen by the ground station."""

    wall_s: np.ndarray  # (N,) float
    kind: np.ndarray  # (N,) str
    bytes: np.ndarray  # (N,) int
    vehicle_id: np.ndarray  # (N,) int, -1 when the sample is not about one UAV
    tick: np.ndarray  # (N,) int, -1 when the sample carries no tick


def read_traffic(path: Path) -> ZenohTraffic:
    """Read ``zenoh_traffic.csv`` (columns wall_s,key,bytes,kind,vehicle_id,tick). The rows
    may be out of time order (each is stamped before the log's lock is taken, so two threads'
    rows can swap by microseconds): the analyses sort what they need."""
    path = Path(path)
    try:
        with path.open(newline="") as f:
            r = csv.reader(f)
            head = next(r, None)
            if head is None or [h.strip() for h in head] != list(TRAFFIC_COLUMNS):
                raise ReportError(f"{path}: expected the header {','.join(TRAFFIC_COLUMNS)}, got "
                                  f"{','.join(head or [])[:80]!r}")
            wall, kind, nbytes, vid, tick = [], [], [], [], []
            for i, row in enumerate(r, start=2):
                if not row:
                    continue
                if len(row) != len(TRAFFIC_COLUMNS):
                    raise ReportError(f"{path}: line {i}: expected {len(TRAFFIC_COLUMNS)} fields, got {len(row)}")
                try:
                    w = float(row[0])
                    n = int(row[2])
                    v = int(row[4]) if row[4] else -1
                    k = int(row[5]) if row[5] else -1
                    # (-1 stands for empty; a negative size, time, id or tick is no count of anything:
                    # the report summed negative sizes into bytes_per_s without a word)
                    if not (math.isfinite(w) and w >= 0 and n >= 0 and (v >= 0 or not row[4])
                            and (k >= 0 or not row[5])):
                        raise ValueError
                except ValueError:
                    raise ReportError(f"{path}: line {i}: expected wall_s a float >= 0, bytes an int >= 0, "
                                      f"vehicle_id/tick an int >= 0 or empty, got {','.join(row)[:80]!r}") from None
                wall.append(w)
                nbytes.append(n)
                vid.append(v)
                tick.append(k)
                kind.append(row[3])
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise ReportError(f"{path}: unreadable CSV: {e}") from None
    return ZenohTraffic(np.array(wall, float), np.array(kind, dtype=object), np.array(nbytes, int),
                        np.array(vid, int), np.array(tick, int))


def tlog_stats(path: Path) -> dict:
    """Message counts by type, rate and largest timestamp gap of one MAVLink telemetry log.

    Returns ``{"count": int, "by_type": {type: count}, "span_s", "rate_hz", "by_type_rate_hz",
    "max_gap_s"}`` (times from the tlog's own wall-clock timestamps).
    """
    path = Path(path)
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    counts: Counter = Counter()
    ts = []
    try:
        conn = mavutil.mavlink_connection(str(path))
        try:
            while True:
                msg = conn.recv_match()
                if msg is None:
                    break
                counts[msg.get_type()] += 1
                ts.append(float(getattr(msg, "_timestamp", math.nan)))
        finally:
            conn.close()
    except Exception as e:  # pymavlink raises many types on garbage input
        raise ReportError(f"{path}: unreadable MAVLink tlog: {type(e).__name__}: {e}") from None
    t = np.asarray(ts, float)
    t = t[np.isfinite(t)]
    span = float(t.max() - t.min()) if t.size > 1 else 0.0
    gaps = np.diff(t) if t.size > 1 else np.zeros(0)
    return {
        "count": int(sum(counts.values())),
        "by_type": dict(counts.most_common()),
        "span_s": span,
        "rate_hz": (sum(counts.values()) / span) if span > 0 else math.nan,
        "by_type_rate_hz": {k: (c / span if span > 0 else math.nan) for k, c in counts.items()},
        "max_gap_s": float(gaps.max()) if gaps.size else math.nan,
    }
