"""Everything the report shows, read and analysed from one run directory (:func:`load_run_dir`)."""

from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .analysis import MissionLimits, derive_alerts, zenoh_link_quality
from .readers import ReportError, ZenohTraffic, read_summary, read_timeseries_checked, read_traffic, tlog_stats

log = logging.getLogger(__name__)

__all__ = ["RunDir", "load_run_dir", "FIGURES", "PNG_MAGIC"]

FIGURES = (
    ("trajectories.png", "UAV trajectories over the concentration map (paper Figs 7, 10)"),
    ("pollutant.png", "Total pollutant P = ∫ρ against time (paper Figs 8, 11)"),
    ("spray_rates.png", "Spray rate of each UAV against time (paper Figs 4, 12)"),
    ("source_distance.png", "Distance of each UAV to the nearest source (paper Fig 9)"),
)
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
REPO = Path(__file__).resolve().parents[2]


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
        cands += [p] if p.is_absolute() else [Path.cwd() / p, REPO / p]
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
