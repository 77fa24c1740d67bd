"""``report``: one self-contained HTML page describing a finished ``sim`` or ``run``.

``python -m ground_station report DIR [--out FILE]`` reads a run directory
(see :mod:`ground_station.outputs`) and writes ``DIR/report.html``: the summary,
the figures (embedded as base64 PNG data URIs, so the page can be mailed), the
paper-style Tables 1 and 2 (:func:`ground_station.compare.comparison_markdown`),
an event timeline (reported failsafe events plus alerts derived from the time
series) and per-UAV link quality (``zenoh_traffic.csv`` and ``tlogs/*.tlog``).

Modules, one topic each: :mod:`.readers` (the files, checked as they are read),
:mod:`.analysis` (pure functions on arrays: link quality, mission time, alerts),
:mod:`.rundir` (one directory read and analysed), :mod:`.page` (the Jinja2
templates in ``templates/`` filled in, and ``compare``'s Markdown rendered with
markdown-it-py). Only :func:`build_report` and :func:`cmd_report` write. Bad input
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

import sys
from pathlib import Path

from .analysis import MissionLimits, derive_alerts, mission_window, wall_to_mission_time, zenoh_link_quality
from .page import markdown_to_html, render_html, timeline_svg
from .readers import ReportError, ZenohTraffic, read_summary, read_timeseries_checked, read_traffic, tlog_stats
from .rundir import RunDir, load_run_dir

__all__ = [
    "ReportError",
    "RunDir",
    "MissionLimits",
    "ZenohTraffic",
    "read_summary",
    "read_timeseries_checked",
    "read_traffic",
    "mission_window",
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


def build_report(run_dir: Path, out: Path | None = None) -> Path:
    """Read ``run_dir`` and write the HTML page to ``out`` (default ``run_dir/report.html``)."""
    r = load_run_dir(Path(run_dir))
    out = Path(out) if out is not None else Path(run_dir) / "report.html"
    page = render_html(r)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(page, encoding="utf-8")
    except OSError as e:
        # (mkdir's "File exists" for a file where a folder of the path should be)
        blocker = next((p for p in out.parents if p.exists()), None)
        why = f"{blocker} is not a directory" if blocker is not None and not blocker.is_dir() else e.strerror or e
        raise ReportError(f"{out}: cannot write: {why}") from None
    return out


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
    from ..argtypes import out_path

    p = subparsers.add_parser("report", help="one self-contained HTML page for a sim or run output directory")
    p.add_argument("dir", type=Path, metavar="DIR", help="output directory of sim or run")
    p.add_argument("--out", type=out_path, default=None, metavar="FILE", help="HTML file (default DIR/report.html)")
    p.set_defaults(func=cmd_report)
