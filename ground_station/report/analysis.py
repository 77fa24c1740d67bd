"""The report's analyses, pure functions on arrays: the mission window and wall-to-mission
time of the Zenoh traffic, per-UAV link quality, and the alerts derived from the time
series (definitions in :mod:`ground_station.report`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .readers import ZenohTraffic

__all__ = ["MissionLimits", "mission_window", "wall_to_mission_time", "zenoh_link_quality", "derive_alerts",
           "GAP_FACTOR", "TANK_RTOL", "GEOFENCE_BAND_FRACTION"]

GAP_FACTOR = 2.0  # a link gap is longer than GAP_FACTOR × control period
TANK_RTOL = 1e-3
GEOFENCE_BAND_FRACTION = 0.02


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
