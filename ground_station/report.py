"""``report``: one self-contained HTML page describing a finished ``sim`` or ``run``.

``python -m ground_station report DIR [--out FILE]`` reads a run directory
(see :mod:`ground_station.outputs`) and writes ``DIR/report.html``: the summary,
the figures (embedded as base64 PNG data URIs, so the page can be mailed), the
paper-style Tables 1 and 2 (:func:`ground_station.compare.comparison_markdown`),
an event timeline (reported failsafe events plus alerts derived from the time
series) and per-UAV link quality (``zenoh_traffic.csv`` and ``tlogs/*.tlog``).

The readers and analyses are pure functions on arrays/rows; only
:func:`build_report` and :func:`cmd_report` touch the file system. Bad input
raises :class:`ReportError` (one line, naming the file); the CLI prints it and
exits with code 2.

Definitions used on the page (all times in seconds):

- *mission window* (Zenoh): the wall-clock span ``[first, last]`` of the
  samples that carry a tick number (if none does: of the ``ClockTick`` samples;
  if there are none: of all samples). Rates are samples inside the window divided
  by its length; gaps are differences between consecutive samples of one UAV
  inside the window; a gap counts when it exceeds ``2 × control.period_s``.
- wall-clock instants map to mission time through the ``ClockTick`` samples
  (``t = tick × period_s``, linear in between); without tick numbers the window
  maps linearly onto ``[0, t_final]``.
- *tank empty*: ``spray_cum`` reaches the UAV's capacity ``min(tank_capacity,
  k_s if spray.budget = "per_uav")`` within a relative ``1e-3``; with
  ``spray.budget = "swarm"`` the swarm total against ``k_s``.
- *geofence proximity*: a UAV comes within ``geofence_margin_m + 2 %`` of the
  domain's smaller side of a wall (one alert per approach).
"""

from __future__ import annotations

import base64
import csv
import html
import json
import logging
import math
import os
import re
import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

__all__ = [
    "ReportError",
    "RunDir",
    "MissionLimits",
    "ZenohTraffic",
    "read_summary",
    "read_timeseries_checked",
    "read_traffic",
    "zenoh_link_quality",
    "wall_to_mission_time",
    "tlog_stats",
    "derive_alerts",
    "markdown_to_html",
    "timeline_svg",
    "load_run_dir",
    "render_html",
    "build_report",
    "add_parser",
    "cmd_report",
]

EXIT_BAD_INPUT = 2
FIGURES = (
    ("trajectories.png", "UAV trajectories over the concentration map (paper Figs 7, 10)"),
    ("pollutant.png", "Total pollutant P = ∫ρ against time (paper Figs 8, 11)"),
    ("spray_rates.png", "Spray rate of each UAV against time (paper Figs 4, 12)"),
    ("source_distance.png", "Distance of each UAV to the nearest source (paper Fig 9)"),
)
REQUIRED_SUMMARY = ("mission", "algorithm", "vehicle_ids", "P_max", "t_max", "P_final", "t_final",
                    "spray_total", "spray_wasted", "mass_balance_error")
TRAFFIC_COLUMNS = ("wall_s", "key", "bytes", "kind", "vehicle_id", "tick")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
GAP_FACTOR = 2.0  # a link gap is longer than GAP_FACTOR × control period
TANK_RTOL = 1e-3
GEOFENCE_BAND_FRACTION = 0.02
SEVERITY_COLOR = {"info": "#4a78a8", "warning": "#e08a00", "error": "#d62728", "critical": "#7b0000"}
ALERT_COLOR = {"tank_empty": "#9467bd", "geofence_proximity": "#17becf", "link_gap": "#d62728"}


class ReportError(Exception):
    """Bad input to the report: one line naming the file and what was expected."""


# --------------------------------------------------------------------------- readers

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
    """Read ``zenoh_traffic.csv`` (columns wall_s,key,bytes,kind,vehicle_id,tick)."""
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
                    if not math.isfinite(w):
                        raise ValueError
                    wall.append(w)
                    nbytes.append(int(row[2]))
                    vid.append(int(row[4]) if row[4] else -1)
                    tick.append(int(row[5]) if row[5] else -1)
                except ValueError:
                    raise ReportError(f"{path}: line {i}: expected wall_s float, bytes int, vehicle_id/tick int "
                                      f"or empty, got {','.join(row)[:80]!r}") from None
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


# --------------------------------------------------------------------------- analyses (pure)

def mission_window(tr: ZenohTraffic) -> tuple[float, float]:
    """The wall-clock span of the mission: of the samples that carry a tick; when none does, of the
    ``ClockTick`` samples; when there are none either, of all samples."""
    sel = tr.tick >= 0
    if not sel.any():
        sel = tr.kind == "ClockTick"
    w = tr.wall_s[sel] if sel.any() else tr.wall_s
    if w.size == 0:
        return (0.0, 0.0)
    return (float(w.min()), float(w.max()))


def wall_to_mission_time(tr: ZenohTraffic, wall_s, period_s: float, t_final_s: float | None = None) -> np.ndarray:
    """Map wall-clock instants to mission time, s: through the ``ClockTick`` samples that carry a tick
    (t = tick·period, linear in between); without them, the mission window maps linearly onto
    ``[0, t_final_s]`` (or wall − window start when ``t_final_s`` is unknown)."""
    wall_s = np.asarray(wall_s, float)
    sel = (tr.kind == "ClockTick") & (tr.tick >= 0)
    if sel.sum() >= 2:
        xw = tr.wall_s[sel]
        order = np.argsort(xw, kind="stable")
        xw, tk = xw[order], np.maximum.accumulate(tr.tick[sel][order] * period_s)
        inside = np.interp(wall_s, xw, tk)
        # extrapolate past the last tick at one period per period (wall ≈ mission there)
        return np.where(wall_s > xw[-1], tk[-1] + (wall_s - xw[-1]), np.maximum(inside, 0.0))
    t0, t1 = mission_window(tr)
    if t_final_s is not None and t1 > t0:
        return np.clip((wall_s - t0) / (t1 - t0), 0.0, None) * t_final_s
    return np.maximum(wall_s - t0, 0.0)


def zenoh_link_quality(tr: ZenohTraffic, vehicle_ids: list[int], period_s: float) -> dict:
    """Per-UAV Zenoh link quality (see the module docstring for the definitions).

    Returns ``{"window_s": (w0, w1), "kinds": [...], "uavs": {vid: {...}}, "ground": {kind: {...}}}``;
    each UAV has ``count`` (all samples), ``by_kind`` {kind: {"count", "window_count", "rate_hz"}},
    ``rate_hz``, ``bytes_per_s``, ``max_gap_s``, ``max_gap_at_wall_s``, ``n_gaps``, ``gaps``
    [(wall start, wall end)], ``last_wall_s``.
    """
    w0, w1 = mission_window(tr)
    dur = w1 - w0
    inwin = (tr.wall_s >= w0) & (tr.wall_s <= w1)
    thr = GAP_FACTOR * period_s
    kinds = sorted({str(k) for k, v in zip(tr.kind, tr.vehicle_id) if v >= 0})
    uavs = {}
    for vid in vehicle_ids:
        mine = tr.vehicle_id == vid
        by_kind = {}
        for k in kinds:
            sel = mine & (tr.kind == k)
            wc = int((sel & inwin).sum())
            by_kind[k] = {"count": int(sel.sum()), "window_count": wc,
                          "rate_hz": wc / dur if dur > 0 else math.nan}
        w = np.sort(tr.wall_s[mine & inwin])
        d = np.diff(w) if w.size > 1 else np.zeros(0)
        big = np.nonzero(d > thr)[0]
        nwin = int((mine & inwin).sum())
        uavs[vid] = {
            "count": int(mine.sum()),
            "window_count": nwin,
            "by_kind": by_kind,
            "rate_hz": nwin / dur if dur > 0 else math.nan,
            "bytes_per_s": float(tr.bytes[mine & inwin].sum() / dur) if dur > 0 else math.nan,
            "max_gap_s": float(d.max()) if d.size else math.nan,
            "max_gap_at_wall_s": float(w[int(np.argmax(d))]) if d.size else math.nan,
            "n_gaps": int(big.size),
            "gaps": [(float(w[i]), float(w[i + 1])) for i in big],
            "last_wall_s": float(tr.wall_s[mine].max()) if mine.any() else math.nan,
        }
    ground = {}
    for k in sorted({str(k) for k, v in zip(tr.kind, tr.vehicle_id) if v < 0}):
        sel = (tr.vehicle_id < 0) & (tr.kind == k)
        wc = int((sel & inwin).sum())
        ground[k] = {"count": int(sel.sum()), "window_count": wc, "rate_hz": wc / dur if dur > 0 else math.nan}
    basis = ("samples that carry a tick" if (tr.tick >= 0).any() else
             "ClockTick samples" if (tr.kind == "ClockTick").any() else "all samples")
    return {"window_s": (w0, w1), "window_basis": basis, "kinds": kinds, "uavs": uavs, "ground": ground,
            "gap_threshold_s": thr}


@dataclass(frozen=True)
class MissionLimits:
    """What the alerts need from the mission config (``None``/inf when unknown)."""

    period_s: float
    domain_m: tuple[float, float]
    tank_capacity: dict  # vid -> capacity units (inf = unlimited)
    swarm_budget: float = math.inf
    geofence_margin_m: float | None = None
    source: str = ""


def derive_alerts(cols: dict[str, np.ndarray], vehicle_ids: list[int], limits: MissionLimits,
                  link: dict | None = None, traffic: ZenohTraffic | None = None,
                  t_final_s: float | None = None) -> list[dict]:
    """Alerts derived from the time series (and the Zenoh traffic), as event dicts.

    Kinds: ``tank_empty`` (first tick where spray_cum reaches the capacity), ``geofence_proximity``
    (each entry into the band near a wall), ``link_gap`` (each Zenoh gap > 2 × period; has ``t_end_s``).
    """
    t = cols["t_s"]
    out: list[dict] = []
    for vid in vehicle_ids:
        cum = cols[f"uav{vid}_spray_cum"]
        cap = limits.tank_capacity.get(vid, math.inf)
        if math.isfinite(cap):
            hit = np.nonzero(cum >= cap * (1 - TANK_RTOL))[0]
            if hit.size:
                k = int(hit[0])
                out.append(dict(t_s=float(t[k]), source="derived", severity="warning", kind="tank_empty",
                                vehicle_id=vid, text=f"UAV {vid}: sprayed {cum[k]:.3f} of its {cap:g}-unit "
                                                     f"capacity (tank empty)"))
    if math.isfinite(limits.swarm_budget):
        tot = sum(cols[f"uav{v}_spray_cum"] for v in vehicle_ids)
        hit = np.nonzero(tot >= limits.swarm_budget * (1 - TANK_RTOL))[0]
        if hit.size:
            k = int(hit[0])
            out.append(dict(t_s=float(t[k]), source="derived", severity="warning", kind="tank_empty",
                            vehicle_id=None, text=f"swarm sprayed {tot[k]:.3f} of its {limits.swarm_budget:g}-unit "
                                                  f"budget k_s (budget exhausted)"))
    if limits.geofence_margin_m is not None:
        w, h = limits.domain_m
        band = limits.geofence_margin_m + GEOFENCE_BAND_FRACTION * min(w, h)
        for vid in vehicle_ids:
            x, y = cols[f"uav{vid}_east_m"], cols[f"uav{vid}_north_m"]
            dist = np.minimum.reduce([x, w - x, y, h - y])
            near = dist <= band
            starts = np.nonzero(near & ~np.concatenate([[False], near[:-1]]))[0]
            for k in starts:
                out.append(dict(t_s=float(t[k]), source="derived", severity="warning", kind="geofence_proximity",
                                vehicle_id=vid, text=f"UAV {vid} {dist[k]:.3f} m from the domain edge "
                                                     f"(band {band:.3f} m = margin + {GEOFENCE_BAND_FRACTION:.0%})"))
    if link is not None and traffic is not None:
        for vid, q in link["uavs"].items():
            for a, b in q["gaps"]:
                ta, tb = wall_to_mission_time(traffic, [a, b], limits.period_s, t_final_s)
                out.append(dict(t_s=float(ta), t_end_s=float(max(tb, ta)), source="derived", severity="warning",
                                kind="link_gap", vehicle_id=vid,
                                text=f"UAV {vid}: no Zenoh sample for {b - a:.3f} s wall clock "
                                     f"(> {link['gap_threshold_s']:.3f} s = 2 × control period)"))
    out.sort(key=lambda e: (e["t_s"], e["kind"]))
    return out


# --------------------------------------------------------------------------- rendering (pure)

def _e(x) -> str:
    return html.escape(str(x), quote=True)


def _inline_md(text: str) -> str:
    """Escape, then render `code` spans."""
    parts = text.split("`")
    return "".join(f"<code>{_e(p)}</code>" if i % 2 else _e(p) for i, p in enumerate(parts))


def _split_row(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def markdown_to_html(md: str, heading_offset: int = 2, skip_first_heading: bool = True) -> str:
    """Render the small markdown subset compare.py writes: headings, pipe tables, paragraphs, images dropped."""
    out: list[str] = []
    lines = md.splitlines()
    i = 0
    para: list[str] = []
    skipped = not skip_first_heading

    def flush():
        if para:
            out.append(f"<p>{_inline_md(' '.join(para))}</p>")
            para.clear()

    while i < len(lines):
        line = lines[i]
        m = re.match(r"^(#{1,6})\s+(.*)$", line)
        if m:
            flush()
            if not skipped:
                skipped = True
            else:
                lvl = min(6, len(m.group(1)) + heading_offset - 1)
                out.append(f"<h{lvl}>{_inline_md(m.group(2))}</h{lvl}>")
            i += 1
        elif line.lstrip().startswith("|"):
            flush()
            block = []
            while i < len(lines) and lines[i].lstrip().startswith("|"):
                block.append(lines[i])
                i += 1
            head = _split_row(block[0])
            body = block[1:]
            if body and re.fullmatch(r"[\s|:\-]+", body[0]):
                body = body[1:]
            rows = "".join("<tr>" + "".join(f"<td>{_inline_md(c)}</td>" for c in _split_row(r)) + "</tr>"
                           for r in body)
            out.append("<table class='paper'><thead><tr>" + "".join(f"<th>{_inline_md(c)}</th>" for c in head)
                       + f"</tr></thead><tbody>{rows}</tbody></table>")
        elif not line.strip() or line.startswith("!["):
            flush()
            i += 1
        else:
            para.append(line.strip())
            i += 1
    flush()
    return "\n".join(out)


def _fmt(x, spec=".4f", none="–") -> str:
    if x is None:
        return none
    x = float(x)
    if math.isnan(x):
        return "nan"
    if math.isinf(x):
        return "∞" if x > 0 else "−∞"
    return format(x, spec)


def _lane_of(ev: dict, vehicle_ids: list[int]) -> int:
    v = ev.get("vehicle_id")
    return vehicle_ids.index(v) + 1 if v in vehicle_ids else 0


def timeline_svg(events: list[dict], vehicle_ids: list[int], t_end_s: float) -> str:
    """An inline SVG timeline: one lane for the swarm/ground plus one per UAV; reported events are
    circles coloured by severity, derived alerts are diamonds (bars for link gaps)."""
    lanes = ["swarm / ground"] + [f"UAV {v}" for v in vehicle_ids]
    t_hi = max([t_end_s] + [float(e.get("t_end_s", e["t_s"])) for e in events] + [1e-9])
    W, left, right, top, lane_h = 920, 110, 20, 30, 34
    H = top + lane_h * len(lanes) + 70
    pw = W - left - right

    def X(t):
        return left + pw * (float(t) / t_hi)

    s = [f"<svg xmlns='http://www.w3.org/2000/svg' width='{W}' height='{H}' viewBox='0 0 {W} {H}' "
         f"role='img' aria-label='event timeline' class='timeline' font-family='sans-serif' font-size='11'>",
         f"<text x='{left}' y='16' font-size='12' font-weight='bold'>Events and alerts against mission time</text>"]
    for j, name in enumerate(lanes):
        y = top + lane_h * j + lane_h / 2
        fill = "#f4f6f9" if j % 2 == 0 else "#ffffff"
        s.append(f"<rect x='{left}' y='{top + lane_h * j}' width='{pw}' height='{lane_h}' fill='{fill}'/>")
        s.append(f"<text x='{left - 8}' y='{y + 4:.1f}' text-anchor='end'>{_e(name)}</text>")
    y_axis = top + lane_h * len(lanes)
    s.append(f"<line x1='{left}' y1='{y_axis}' x2='{left + pw}' y2='{y_axis}' stroke='#333'/>")
    step = _nice_step(t_hi)
    t = 0.0
    while t <= t_hi * (1 + 1e-9):
        x = X(t)
        s.append(f"<line x1='{x:.1f}' y1='{top}' x2='{x:.1f}' y2='{y_axis + 4}' stroke='#ccc' stroke-width='0.6'/>")
        s.append(f"<text x='{x:.1f}' y='{y_axis + 16}' text-anchor='middle'>{t:g}</text>")
        t = round(t + step, 10)
    s.append(f"<text x='{left + pw / 2}' y='{y_axis + 32}' text-anchor='middle'>mission time t (s)</text>")
    last_label_x: dict[int, float] = {}
    for n, ev in enumerate(sorted(events, key=lambda e: e["t_s"]), start=1):
        j = _lane_of(ev, vehicle_ids)
        y = top + lane_h * j + lane_h / 2
        x = X(ev["t_s"])
        tip = _e(f"t={float(ev['t_s']):.3f} s · {ev.get('source', '')} · {ev.get('severity', '')} · "
                 f"{ev['kind']}: {ev.get('text', '')}")
        derived = ev.get("source") == "derived"
        kind = ev["kind"]
        if derived and kind == "link_gap":
            x2 = max(X(ev.get("t_end_s", ev["t_s"])), x + 3)
            s.append(f"<rect class='ev' data-kind='link_gap' x='{x:.1f}' y='{y - 6:.1f}' width='{x2 - x:.1f}' "
                     f"height='12' fill='{ALERT_COLOR['link_gap']}' opacity='0.55'><title>{tip}</title></rect>")
        elif derived:
            c = ALERT_COLOR.get(kind, "#555")
            s.append(f"<path class='ev' data-kind='{_e(kind)}' d='M{x:.1f},{y - 7:.1f} l7,7 l-7,7 l-7,-7 z' "
                     f"fill='{c}' stroke='#222' stroke-width='0.6'><title>{tip}</title></path>")
        else:
            c = SEVERITY_COLOR.get(ev.get("severity"), "#555")
            s.append(f"<circle class='ev' data-kind='{_e(kind)}' cx='{x:.1f}' cy='{y:.1f}' r='5.5' fill='{c}' "
                     f"stroke='#222' stroke-width='0.6'><title>{tip}</title></circle>")
        label = f"{n} {kind}"
        if x - last_label_x.get(j, -1e9) > 7 * len(label):
            s.append(f"<text x='{x + 8:.1f}' y='{y - 6:.1f}' font-size='10' fill='#333'>{_e(label)}</text>")
            last_label_x[j] = x
    # legend
    ly = H - 14
    items = [(f"<circle cx='0' cy='0' r='5' fill='{c}'/>", f"reported {k}") for k, c in SEVERITY_COLOR.items()]
    items += [(f"<path d='M0,-6 l6,6 l-6,6 l-6,-6 z' fill='{ALERT_COLOR['tank_empty']}'/>", "tank empty"),
              (f"<path d='M0,-6 l6,6 l-6,6 l-6,-6 z' fill='{ALERT_COLOR['geofence_proximity']}'/>", "near geofence"),
              (f"<rect x='-8' y='-5' width='16' height='10' fill='{ALERT_COLOR['link_gap']}' opacity='0.55'/>",
               "link gap")]
    lx = left
    for shape, text in items:
        s.append(f"<g transform='translate({lx + 8},{ly - 4})'>{shape}</g>"
                 f"<text x='{lx + 20}' y='{ly}'>{_e(text)}</text>")
        lx += 26 + 6.2 * len(text)
    s.append("</svg>")
    return "\n".join(s)


def _nice_step(span: float) -> float:
    raw = span / 10
    p = 10 ** math.floor(math.log10(raw))
    for m in (1, 2, 5, 10):
        if raw <= m * p:
            return m * p
    return 10 * p


# --------------------------------------------------------------------------- loading a directory

@dataclass
class RunDir:
    """Everything the page shows, read from one run directory."""

    path: Path
    summary: dict
    cols: dict
    mode: str
    limits: MissionLimits
    figures: dict = field(default_factory=dict)  # name -> PNG bytes (missing ones absent)
    traffic: ZenohTraffic | None = None
    link: dict | None = None
    tlogs: dict = field(default_factory=dict)  # vid -> tlog_stats
    alerts: list = field(default_factory=list)
    notes: list = field(default_factory=list)


def _find_mission(d: Path, summary: dict):
    """The mission config: ``DIR/mission.toml`` (run) or the summary's ``config`` path (sim)."""
    from sprayswarm.config import ConfigError, load_mission

    cands = [d / "mission.toml", d / "mission.json"]
    cfg = summary.get("config")
    if cfg:
        p = Path(cfg)
        cands += [p] if p.is_absolute() else [Path.cwd() / p, Path(__file__).resolve().parent.parent / p]
    for p in cands:
        if p.is_file():
            try:
                return load_mission(p), p
            except ConfigError as e:
                log.warning("report: cannot use %s: %s", p, e)
    return None, None


def _limits(summary: dict, cols: dict, d: Path, notes: list) -> MissionLimits:
    t = cols["t_s"]
    period = float(np.median(np.diff(t))) if t.size > 1 else 0.1
    dom = tuple(float(x) for x in summary.get("domain", (1.0, 1.0)))
    mission, src = _find_mission(d, summary)
    if mission is None:
        notes.append("mission config not found (no mission.toml, summary 'config' does not resolve): "
                     "tank-empty and geofence alerts are not derived; the control period is taken from the "
                     "time series.")
        return MissionLimits(period_s=period, domain_m=dom, tank_capacity={}, source="")
    caps = {}
    for v in mission.vehicles:
        c = v.tank_capacity
        if mission.spray.budget == "per_uav":
            c = min(c, mission.spray.k_s)
        caps[v.id] = c
    if src.parent != d:
        notes.append(f"mission parameters for the alerts come from {src} (the config named in summary.json; "
                     "command-line --set overrides of the sim are not recorded).")
    return MissionLimits(period_s=mission.control.period_s,
                         domain_m=(mission.domain.width_m, mission.domain.height_m), tank_capacity=caps,
                         swarm_budget=mission.spray.k_s if mission.spray.budget == "swarm" else math.inf,
                         geofence_margin_m=mission.control.geofence_margin_m, source=str(src))


def load_run_dir(d: Path) -> RunDir:
    """Read and analyse a run directory; raises :class:`ReportError` on bad input."""
    d = Path(d)
    if not d.is_dir():
        raise ReportError(f"{d}: not a directory (expected a sim/run output directory)")
    summary = read_summary(d / "summary.json")
    ids = summary["vehicle_ids"]
    cols = read_timeseries_checked(d / "timeseries.csv", ids)
    notes: list[str] = []
    limits = _limits(summary, cols, d, notes)
    figures = {}
    for name, _ in FIGURES:
        p = d / name
        if p.is_file():
            b = p.read_bytes()
            if not b.startswith(PNG_MAGIC):
                raise ReportError(f"{p}: not a PNG file")
            figures[name] = b
    traffic = link = None
    tp = d / "zenoh_traffic.csv"
    if tp.is_file():
        traffic = read_traffic(tp)
        link = zenoh_link_quality(traffic, ids, limits.period_s)
    tlogs = {}
    td = d / "tlogs"
    if td.is_dir():
        for p in sorted(td.glob("*.tlog")):
            m = re.fullmatch(r"uav(\d+)\.tlog", p.name)
            key = int(m.group(1)) if m else p.stem
            tlogs[key] = tlog_stats(p)
    mode = str(summary.get("mode") or ("run" if (traffic is not None or tlogs) else "sim"))
    alerts = derive_alerts(cols, ids, limits, link, traffic, summary["t_final"])
    return RunDir(d, summary, cols, mode, limits, figures, traffic, link, tlogs, alerts, notes)


# --------------------------------------------------------------------------- the page

CSS = """
body{font-family:-apple-system,'Segoe UI',Helvetica,Arial,sans-serif;margin:0 auto;max-width:1000px;
padding:0 18px 40px;color:#222;line-height:1.4}
h1{margin:18px 0 2px;font-size:24px} h2{border-bottom:2px solid #4a78a8;padding-bottom:3px;margin-top:32px}
h3{margin:18px 0 6px} .sub{color:#666;margin:0 0 10px}
nav a{margin-right:14px;color:#4a78a8;text-decoration:none}
table{border-collapse:collapse;margin:6px 0 12px;font-size:13px}
th,td{border:1px solid #ccd3dc;padding:3px 8px;text-align:right;vertical-align:top}
th{background:#e9eef4} td:first-child,th:first-child{text-align:left}
table.kv td:first-child{font-weight:600;background:#f4f6f9}
td.text,table.kv td{text-align:left} td:first-child{white-space:nowrap}
.sev-warning{color:#b06a00;font-weight:600}.sev-error,.sev-critical{color:#c00;font-weight:700}
.figs{display:flex;flex-wrap:wrap;gap:10px} figure{margin:0;flex:1 1 440px}
figure img{width:100%;border:1px solid #ddd} figcaption{font-size:12px;color:#555}
.note{background:#fff8e1;border-left:4px solid #e0a800;padding:6px 10px;font-size:13px;margin:8px 0}
code{background:#f0f0f0;padding:0 3px}
"""


def _kv_row(label: str, key: str, value, text: str) -> str:
    dv = "" if value is None else f" data-value='{_e(repr(value))}'"
    return f"<tr><td>{_e(label)}</td><td data-key='{_e(key)}'{dv}>{_e(text)}</td></tr>"


def _summary_html(r: RunDir) -> str:
    s = r.summary
    rows = [
        _kv_row("mission", "mission", None, s["mission"]),
        _kv_row("algorithm", "algorithm", None, s["algorithm"]),
        _kv_row("mode", "mode", None, r.mode),
        _kv_row("vehicles", "vehicle_ids", None, ", ".join(str(v) for v in s["vehicle_ids"])),
        _kv_row("P_max (peak of ∫ρ)", "P_max", s["P_max"], _fmt(s["P_max"])),
        _kv_row("t_max (s)", "t_max", s["t_max"], _fmt(s["t_max"])),
        _kv_row("P_final", "P_final", s["P_final"], _fmt(s["P_final"])),
        _kv_row("t_final (s)", "t_final", s["t_final"], _fmt(s["t_final"])),
        _kv_row("ΣS (total spray)", "spray_sum", s["spray_sum"], _fmt(s["spray_sum"])),
        _kv_row("wasted spray (total)", "spray_wasted_total", float(sum(s["spray_wasted"])),
                _fmt(sum(s["spray_wasted"]))),
        _kv_row("spray balance CV", "spray_balance_cv", s["spray_balance_cv"], _fmt(s["spray_balance_cv"], ".3f")),
        _kv_row("mass balance error (max relative)", "mass_balance_error", s["mass_balance_error"],
                _fmt(s["mass_balance_error"], ".2e")),
    ]
    if "injected" in s:
        rows.append(_kv_row("injected by sources", "injected", float(s["injected"]), _fmt(s["injected"])))
    if "dropped_messages" in s:
        dm = s["dropped_messages"] or {}
        txt = ", ".join(f"{k}: {v}" for k, v in dm.items()) if isinstance(dm, dict) and dm else "none"
        rows.append(_kv_row("dropped Zenoh messages", "dropped_messages", None, txt))
    if s.get("config"):
        rows.append(_kv_row("config", "config", None, s["config"]))
    head = "<table class='kv' id='summary-table'><tbody>" + "".join(rows) + "</tbody></table>"
    # one row per UAV
    tank = {e["vehicle_id"]: e["t_s"] for e in r.alerts if e["kind"] == "tank_empty" and e["vehicle_id"] is not None}
    body = []
    for j, vid in enumerate(s["vehicle_ids"]):
        sp, wa = s["spray_total"][j], s["spray_wasted"][j]
        ne = s["neutralized"][j] if "neutralized" in s else sp - wa
        arr = s["arrival_time_s"].get(str(vid))
        cap = r.limits.tank_capacity.get(vid)
        body.append(
            f"<tr data-uav='{vid}'><td>UAV {vid}</td>"
            f"<td data-key='spray_total' data-value='{sp!r}'>{_fmt(sp)}</td>"
            f"<td data-key='neutralized' data-value='{ne!r}'>{_fmt(ne)}</td>"
            f"<td data-key='spray_wasted' data-value='{wa!r}'>{_fmt(wa)}</td>"
            f"<td data-key='arrival_time_s' data-value='{'' if arr is None else repr(arr)}'>"
            f"{'never' if arr is None else _fmt(arr, '.2f')}</td>"
            f"<td>{'unknown' if cap is None else _fmt(cap, 'g')}</td>"
            f"<td>{_fmt(tank.get(vid), '.2f', none='–')}</td></tr>")
    per = ("<table id='per-uav'><thead><tr><th>UAV</th><th>spray S_i</th><th>neutralized</th><th>wasted</th>"
           "<th>arrival in area (s)</th><th>capacity</th><th>tank empty at (s)</th></tr></thead><tbody>"
           + "".join(body) + "</tbody></table>")
    return head + "<h3>Per UAV</h3>" + per


def _figures_html(r: RunDir) -> str:
    parts = []
    for name, caption in FIGURES:
        b = r.figures.get(name)
        if b is None:
            parts.append(f"<p class='note'>{_e(name)} not found in the run directory.</p>")
            continue
        uri = "data:image/png;base64," + base64.b64encode(b).decode("ascii")
        parts.append(f"<figure><img data-figure='{_e(name)}' alt='{_e(caption)}' src='{uri}'>"
                     f"<figcaption>{_e(name)}: {_e(caption)}</figcaption></figure>")
    return "<div class='figs'>" + "".join(parts) + "</div>"


def _tables_html(r: RunDir) -> str:
    from .compare import PAPER_TABLE1, comparison_markdown

    s = r.summary
    md = comparison_markdown([s])
    intro = ("<p>The shapes of the paper's Tables 1 and 2 for this run"
             + (f"; the <em>paper</em> columns are the reference numbers of Section 5 for <code>{_e(s['mission'])}"
                f"</code> (this run ended at t_final = {_fmt(s['t_final'], 'g')} s; the paper cases run for "
                "the missions' default duration)." if s["mission"] in PAPER_TABLE1 else
                f"; <code>{_e(s['mission'])}</code> is not one of the four paper cases, so there are no "
                "reference numbers.") + "</p>")
    return intro + markdown_to_html(md, heading_offset=3)


def _events_html(r: RunDir) -> str:
    reported = [dict(e) for e in r.summary.get("events", [])]
    allev = sorted(reported + r.alerts, key=lambda e: (float(e["t_s"]), e["kind"]))
    t_end = max(float(r.summary["t_final"]), float(r.cols["t_s"][-1]) if r.cols["t_s"].size else 0.0)
    parts = [f"<p>{len(reported)} reported event(s) (summary.json <code>events</code>) and {len(r.alerts)} alert(s) "
             "derived by this report: tank empty, geofence proximity"
             + (", link gaps" if r.link is not None else " (link gaps need zenoh_traffic.csv)") + ".</p>"]
    if "events" not in r.summary:
        parts.append("<p class='note'>No reported events: in-process simulations publish none.</p>")
    parts.append(timeline_svg(allev, r.summary["vehicle_ids"], t_end))
    rows = []
    for n, e in enumerate(allev, start=1):
        sev = str(e.get("severity", ""))
        v = e.get("vehicle_id")
        rows.append(f"<tr data-origin='{'derived' if e.get('source') == 'derived' else 'reported'}' "
                    f"data-kind='{_e(e['kind'])}'><td>{n}</td><td>{_fmt(e['t_s'], '.3f')}</td>"
                    f"<td class='text'>{_e(e.get('source', ''))}</td><td class='text sev-{_e(sev)}'>{_e(sev)}</td>"
                    f"<td class='text'>{_e(e['kind'])}</td><td>{'–' if v is None else _e(v)}</td>"
                    f"<td class='text'>{_e(e.get('text', ''))}</td></tr>")
    if rows:
        parts.append("<table id='events-table'><thead><tr><th>#</th><th>t (s)</th><th>source</th><th>severity</th>"
                     "<th>kind</th><th>UAV</th><th>text</th></tr></thead><tbody>" + "".join(rows)
                     + "</tbody></table>")
    else:
        parts.append("<p id='events-table'>No events or alerts.</p>")
    return "".join(parts)


def _link_html(r: RunDir) -> str:
    if r.link is None and not r.tlogs:
        if r.mode.startswith("sim"):
            return "<p id='no-link-data'>no link data (in-process simulation)</p>"
        return "<p id='no-link-data'>no link data (no zenoh_traffic.csv and no tlogs/ in the run directory)</p>"
    ids = r.summary["vehicle_ids"]
    parts = []
    if r.link is None:
        parts.append("<p class='note'>no zenoh_traffic.csv in the run directory.</p>")
    else:
        q = r.link
        w0, w1 = q["window_s"]
        parts.append(
            f"<h3>Zenoh (ground station's view)</h3><p>Mission window: {w1 - w0:.3f} s of wall clock (span of the "
            f"{_e(q['window_basis'])}). Rates are samples inside the window per second; a gap is counted "
            f"when two consecutive "
            f"samples of one UAV are more than {q['gap_threshold_s']:.3f} s apart (2 × control period). Cells read "
            f"<em>rate (samples in all)</em>."
            + (" In lockstep mode the wall clock also runs while the plume and the mocks compute, so wall-clock "
               "gaps are upper bounds on link silence." if "lockstep" in r.mode else "") + "</p>")
        head = "".join(f"<th>{_e(k)} /s</th>" for k in q["kinds"])
        rows = []
        for vid in ids:
            u = q["uavs"][vid]
            cells = "".join(f"<td data-kind='{_e(k)}' data-count='{u['by_kind'][k]['count']}' "
                            f"data-window-count='{u['by_kind'][k]['window_count']}' "
                            f"data-rate='{u['by_kind'][k]['rate_hz']!r}'>{_fmt(u['by_kind'][k]['rate_hz'], '.2f')}"
                            f" <small>({u['by_kind'][k]['count']})</small></td>" for k in q["kinds"])
            last = (wall_to_mission_time(r.traffic, [u["last_wall_s"]], r.limits.period_s, r.summary["t_final"])[0]
                    if math.isfinite(u["last_wall_s"]) else None)
            rows.append(f"<tr data-uav='{vid}'><td>UAV {vid}</td>{cells}"
                        f"<td data-key='count' data-value='{u['count']}'>{u['count']}</td>"
                        f"<td data-key='rate_hz' data-value='{u['rate_hz']!r}'>{_fmt(u['rate_hz'], '.2f')}</td>"
                        f"<td>{_fmt(u['bytes_per_s'], '.0f')}</td>"
                        f"<td data-key='max_gap_s' data-value='{u['max_gap_s']!r}'>"
                        f"{_fmt(u['max_gap_s'] * 1e3, '.1f')}</td>"
                        f"<td data-key='n_gaps' data-value='{u['n_gaps']}'>{u['n_gaps']}</td>"
                        f"<td>{_fmt(last, '.2f', none='never')}</td></tr>")
        parts.append(f"<table id='link-zenoh'><thead><tr><th>UAV</th>{head}<th>samples (all)</th><th>total /s</th>"
                     "<th>bytes/s</th><th>largest gap (ms)</th><th>gaps &gt; 2T</th><th>last heard (mission s)</th>"
                     "</tr></thead><tbody>" + "".join(rows) + "</tbody></table>")
        if q["ground"]:
            g = ", ".join(f"{_e(k)} {v['count']} ({_fmt(v['rate_hz'], '.1f')}/s)" for k, v in q["ground"].items())
            parts.append(f"<p>Traffic not about one UAV: {g}.</p>")
    parts.append("<h3>MAVLink telemetry logs (tlogs/)</h3>")
    if not r.tlogs:
        parts.append("<p class='note'>no tlogs/ in the run directory.</p>")
    else:
        types = sorted({t for st in r.tlogs.values() for t in st["by_type"]})
        keys = [v for v in ids if v in r.tlogs] + [k for k in r.tlogs if k not in ids]
        th = "".join(f"<th data-uav='{_e(v)}'>UAV {_e(v)}</th>" for v in keys)
        rows = []
        for t in types:
            rows.append(f"<tr data-type='{_e(t)}'><td>{_e(t)}</td>" + "".join(
                f"<td data-uav='{_e(v)}' data-type='{_e(t)}' data-count='{r.tlogs[v]['by_type'].get(t, 0)}'>"
                f"{r.tlogs[v]['by_type'].get(t, 0)}</td>" for v in keys) + "</tr>")
        for key, label, scale, spec in (("count", "total messages", 1, "d"), ("rate_hz", "messages/s", 1, ".1f"),
                                        ("max_gap_s", "largest gap (ms)", 1e3, ".1f")):
            cells = "".join(
                f"<td data-uav='{_e(v)}' data-key='{key}' data-value='{r.tlogs[v][key]!r}'>"
                f"{r.tlogs[v][key] if spec == 'd' else _fmt(r.tlogs[v][key] * scale, spec)}</td>" for v in keys)
            rows.append(f"<tr class='total' data-key='{key}'><td><strong>{label}</strong></td>{cells}</tr>")
        missing = [v for v in ids if v not in r.tlogs]
        parts.append("<p>Message counts by type (both directions, as logged), overall rate over the log's span "
                     "and the largest gap between consecutive timestamps (the tlog's own wall clock).</p>"
                     "<table id='link-tlog'><thead><tr><th>message type</th>" + th
                     + "</tr></thead><tbody>" + "".join(rows) + "</tbody></table>")
        if missing:
            parts.append(f"<p class='note'>no tlog for UAV {', '.join(str(v) for v in missing)}.</p>")
    return "".join(parts)


def render_html(r: RunDir) -> str:
    """The whole page as one string (no external resources)."""
    s = r.summary
    title = f"sprayswarm report: {s['mission']} ({s['algorithm']}, {r.mode})"
    notes = "".join(f"<p class='note'>{_e(n)}</p>" for n in r.notes)
    sections = [("summary", "Summary", _summary_html(r)), ("figures", "Figures", _figures_html(r)),
                ("tables", "Paper-style tables", _tables_html(r)), ("events", "Events and alerts", _events_html(r)),
                ("link-quality", "Link quality per UAV", _link_html(r))]
    nav = "".join(f"<a href='#{sid}'>{_e(h)}</a>" for sid, h, _ in sections)
    body = "".join(f"<section id='{sid}'><h2>{_e(h)}</h2>{content}</section>" for sid, h, content in sections)
    return (f"<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'><title>{_e(title)}</title>"
            f"<meta name='viewport' content='width=device-width, initial-scale=1'><style>{CSS}</style></head>"
            f"<body><h1>{_e(title)}</h1><p class='sub'>run directory <code>{_e(r.path)}</code></p>"
            f"<nav>{nav}</nav>{notes}{body}</body></html>\n")


def build_report(run_dir: Path, out: Path | None = None) -> Path:
    """Read ``run_dir`` and write the HTML page to ``out`` (default ``run_dir/report.html``)."""
    r = load_run_dir(Path(run_dir))
    out = Path(out) if out is not None else Path(run_dir) / "report.html"
    page = render_html(r)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(page, encoding="utf-8")
    except OSError as e:
        raise ReportError(f"{out}: cannot write: {e.strerror or e}") from None
    return out


# --------------------------------------------------------------------------- CLI

def cmd_report(args) -> int:
    """``python -m ground_station report DIR [--out FILE]``: 0 on success, 2 on bad input."""
    try:
        out = build_report(args.dir, args.out)
    except ReportError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(f"wrote {out}")
    return 0


def add_parser(subparsers) -> None:
    """Register the ``report`` subcommand on the CLI's subparsers."""
    p = subparsers.add_parser("report", help="one self-contained HTML page for a sim or run output directory")
    p.add_argument("dir", type=Path, metavar="DIR", help="output directory of sim or run")
    p.add_argument("--out", type=Path, default=None, metavar="FILE", help="HTML file (default DIR/report.html)")
    p.set_defaults(func=cmd_report)
