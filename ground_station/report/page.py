"""The report page: Jinja2 templates (``templates/``, autoescaped) filled from a :class:`RunDir`,
and ``compare``'s Markdown tables rendered with markdown-it-py.

Python computes what the page says (the rows, the numbers, the timeline's geometry); the
templates only lay it out. Every number a test or a reader may want exactly is also in a
``data-value`` attribute (its Python ``repr``), beside the text shown at its precision.
"""

from __future__ import annotations

import base64
import math
from functools import lru_cache

from .analysis import wall_to_mission_time
from .rundir import FIGURES, RunDir

__all__ = ["render_html", "markdown_to_html", "timeline_svg", "timeline_layout", "fmt", "SECTIONS"]

SEVERITY_COLOR = {"info": "#4a78a8", "warning": "#e08a00", "error": "#d62728", "critical": "#7b0000"}
ALERT_COLOR = {"tank_empty": "#9467bd", "geofence_proximity": "#17becf", "link_gap": "#d62728"}
SECTIONS = (("summary", "Summary"), ("figures", "Figures"), ("tables", "Paper-style tables"),
            ("events", "Events and alerts"), ("link-quality", "Link quality per UAV"))


def fmt(x, spec=".4f", none="–") -> str:
    """A number as the page shows it: ``spec``, with ``none``, nan and ±∞ spelled out."""
    if x is None:
        return none
    x = float(x)
    if math.isnan(x):
        return "nan"
    if math.isinf(x):
        return "∞" if x > 0 else "−∞"
    return format(x, spec)


@lru_cache(maxsize=1)
def _env():
    import jinja2

    env = jinja2.Environment(loader=jinja2.PackageLoader("ground_station.report", "templates"),
                             autoescape=True, undefined=jinja2.StrictUndefined, trim_blocks=True,
                             lstrip_blocks=True, keep_trailing_newline=True)
    env.filters["fmt"] = fmt
    env.filters["pyrepr"] = repr
    env.filters["px"] = lambda x: f"{float(x):.1f}"  # SVG coordinates
    return env


# --------------------------------------------------------------------------- markdown

@lru_cache(maxsize=1)
def _markdown():
    from markdown_it import MarkdownIt

    return MarkdownIt("commonmark", {"html": False}).enable("table")  # raw HTML is shown as text


def markdown_to_html(md: str, heading_offset: int = 2, skip_first_heading: bool = True) -> str:
    """``compare``'s Markdown as HTML: heading levels shifted so ``#`` becomes
    ``h<heading_offset>``, the first heading (the document's title) dropped, images dropped (the
    page embeds its own figures), and tables with class ``paper``."""
    mdit = _markdown()
    tokens = mdit.parse(md)
    out = []
    skip_until = None
    seen_heading = not skip_first_heading
    for t in tokens:
        if skip_until is not None:
            if t.type == skip_until:
                skip_until = None
            continue
        if t.type == "heading_open":
            if not seen_heading:
                seen_heading, skip_until = True, "heading_close"
                continue
        if t.type in ("heading_open", "heading_close"):
            t.tag = f"h{min(6, int(t.tag[1]) + heading_offset - 1)}"
        elif t.type == "table_open":
            t.attrSet("class", "paper")
        elif t.type == "inline" and t.children:
            t.children = [c for c in t.children if c.type != "image"]
        out.append(t)
    # a paragraph that held only images is now empty: drop it
    kept, i = [], 0
    while i < len(out):
        if (out[i].type == "paragraph_open" and i + 2 < len(out) and out[i + 2].type == "paragraph_close"
                and not _has_content(out[i + 1])):
            i += 3
            continue
        kept.append(out[i])
        i += 1
    return mdit.renderer.render(kept, mdit.options, {}).strip()


def _has_content(inline) -> bool:
    return any(c.type not in ("softbreak", "hardbreak", "text") or c.content.strip() for c in inline.children or [])


# --------------------------------------------------------------------------- timeline

def _nice_step(span: float) -> float:
    raw = span / 10
    p = 10 ** math.floor(math.log10(raw))
    for m in (1, 2, 5, 10):
        if raw <= m * p:
            return m * p
    return 10 * p


def timeline_layout(events: list[dict], vehicle_ids: list[int], t_end_s: float) -> dict:
    """The timeline's geometry: one lane for the swarm and the ground plus one per UAV;
    reported events are circles coloured by severity, derived alerts diamonds (bars for link
    gaps); numbered labels where they do not overlap the previous one in their lane."""
    lanes = ["swarm / ground"] + [f"UAV {v}" for v in vehicle_ids]
    t_hi = max([t_end_s] + [float(e.get("t_end_s", e["t_s"])) for e in events] + [1e-9])
    W, left, right, top, lane_h = 920, 110, 20, 30, 34
    H = top + lane_h * len(lanes) + 70
    pw = W - left - right

    def X(t):
        return left + pw * (float(t) / t_hi)

    y_axis = top + lane_h * len(lanes)
    ticks, step, t = [], _nice_step(t_hi), 0.0
    while t <= t_hi * (1 + 1e-9):
        ticks.append({"x": X(t), "label": f"{t:g}"})
        t = round(t + step, 10)
    marks, last_label_x = [], {}
    for n, ev in enumerate(sorted(events, key=lambda e: e["t_s"]), start=1):
        v = ev.get("vehicle_id")
        j = vehicle_ids.index(v) + 1 if v in vehicle_ids else 0
        y, x, kind = top + lane_h * j + lane_h / 2, X(ev["t_s"]), ev["kind"]
        derived = ev.get("source") == "derived"
        mark = {"kind": kind, "x": x, "y": y,
                "tip": f"t={float(ev['t_s']):.3f} s · {ev.get('source', '')} · {ev.get('severity', '')} · "
                       f"{kind}: {ev.get('text', '')}"}
        if derived and kind == "link_gap":
            mark.update(shape="bar", width=max(X(ev.get("t_end_s", ev["t_s"])), x + 3) - x,
                        color=ALERT_COLOR["link_gap"])
        elif derived:
            mark.update(shape="diamond", color=ALERT_COLOR.get(kind, "#555"))
        else:
            mark.update(shape="circle", color=SEVERITY_COLOR.get(ev.get("severity"), "#555"))
        label = f"{n} {kind}"
        if x - last_label_x.get(j, -1e9) > 7 * len(label):
            last_label_x[j] = x
        else:
            label = None
        mark["label"] = label
        marks.append(mark)
    legend, lx = [], left
    items = [("circle", c, f"reported {k}") for k, c in SEVERITY_COLOR.items()]
    items += [("diamond", ALERT_COLOR["tank_empty"], "tank empty"),
              ("diamond", ALERT_COLOR["geofence_proximity"], "near geofence"),
              ("bar", ALERT_COLOR["link_gap"], "link gap")]
    for shape, color, text in items:
        legend.append({"shape": shape, "color": color, "text": text, "x": lx})
        lx += 26 + 6.2 * len(text)
    return {"W": W, "H": H, "left": left, "top": top, "pw": pw, "lane_h": lane_h, "y_axis": y_axis,
            "lanes": [{"name": name, "y": top + lane_h * j, "fill": "#f4f6f9" if j % 2 == 0 else "#ffffff"}
                      for j, name in enumerate(lanes)],
            "ticks": ticks, "marks": marks, "legend": legend, "legend_y": H - 14}


def timeline_svg(events: list[dict], vehicle_ids: list[int], t_end_s: float) -> str:
    """The timeline (:func:`timeline_layout`) as an inline SVG."""
    return _env().get_template("timeline.svg.j2").render(t=timeline_layout(events, vehicle_ids, t_end_s)).strip()


# --------------------------------------------------------------------------- the sections

def _summary(r: RunDir) -> dict:
    s = r.summary
    rows = [
        ("mission", "mission", None, s["mission"]),
        ("algorithm", "algorithm", None, s["algorithm"]),
        ("mode", "mode", None, r.mode),
        ("vehicles", "vehicle_ids", None, ", ".join(str(v) for v in s["vehicle_ids"])),
        ("P_max (peak of ∫ρ)", "P_max", s["P_max"], fmt(s["P_max"])),
        ("t_max (s)", "t_max", s["t_max"], fmt(s["t_max"])),
        ("P_final", "P_final", s["P_final"], fmt(s["P_final"])),
        ("t_final (s)", "t_final", s["t_final"], fmt(s["t_final"])),
        ("ΣS (total spray)", "spray_sum", s["spray_sum"], fmt(s["spray_sum"])),
        ("wasted spray (total)", "spray_wasted_total", float(sum(s["spray_wasted"])), fmt(sum(s["spray_wasted"]))),
        ("spray balance CV", "spray_balance_cv", s["spray_balance_cv"], fmt(s["spray_balance_cv"], ".3f")),
        ("mass balance error (max relative)", "mass_balance_error", s["mass_balance_error"],
         fmt(s["mass_balance_error"], ".2e")),
    ]
    if "injected" in s:
        rows.append(("injected by sources", "injected", float(s["injected"]), fmt(s["injected"])))
    if "dropped_messages" in s:
        dm = s["dropped_messages"] or {}
        txt = ", ".join(f"{k}: {v}" for k, v in dm.items()) if isinstance(dm, dict) and dm else "none"
        rows.append(("dropped Zenoh messages", "dropped_messages", None, txt))
    if s.get("config"):
        rows.append(("config", "config", None, s["config"]))
    tank = {e["vehicle_id"]: e["t_s"] for e in r.alerts if e["kind"] == "tank_empty" and e["vehicle_id"] is not None}
    uavs = []
    for j, vid in enumerate(s["vehicle_ids"]):
        sp, wa = s["spray_total"][j], s["spray_wasted"][j]
        uavs.append({"vid": vid, "spray": sp, "wasted": wa,
                     "neutralized": s["neutralized"][j] if "neutralized" in s else sp - wa,
                     "arrival": s["arrival_time_s"].get(str(vid)), "capacity": r.limits.tank_capacity.get(vid),
                     "tank_empty_s": tank.get(vid)})
    return {"rows": [dict(zip(("label", "key", "value", "text"), row)) for row in rows], "uavs": uavs}


def _figures(r: RunDir) -> list[dict]:
    return [{"name": name, "caption": caption,
             "uri": None if r.figures.get(name) is None else
             "data:image/png;base64," + base64.b64encode(r.figures[name]).decode("ascii")}
            for name, caption in FIGURES]


def _tables(r: RunDir) -> dict:
    from markupsafe import Markup

    from ..compare import PAPER_TABLE1, comparison_markdown

    s = r.summary
    return {"mission": s["mission"], "t_final": s["t_final"], "paper_case": s["mission"] in PAPER_TABLE1,
            "html": Markup(markdown_to_html(comparison_markdown([s]), heading_offset=3))}


def _events(r: RunDir) -> dict:
    from markupsafe import Markup

    reported = [dict(e) for e in r.summary.get("events", [])]
    allev = sorted(reported + r.alerts, key=lambda e: (float(e["t_s"]), e["kind"]))
    t_end = max(float(r.summary["t_final"]), float(r.cols["t_s"][-1]) if r.cols["t_s"].size else 0.0)
    return {"n_reported": len(reported), "n_alerts": len(r.alerts), "has_link": r.link is not None,
            "has_events": "events" in r.summary,
            "timeline": Markup(timeline_svg(allev, r.summary["vehicle_ids"], t_end)),
            "rows": [{"n": n, "t_s": e["t_s"], "kind": e["kind"], "source": e.get("source", ""),
                      "severity": str(e.get("severity", "")), "vehicle_id": e.get("vehicle_id"),
                      "text": e.get("text", ""),
                      "origin": "derived" if e.get("source") == "derived" else "reported"}
                     for n, e in enumerate(allev, start=1)]}


def _link(r: RunDir) -> dict:
    ids = r.summary["vehicle_ids"]
    out: dict = {"sim": r.mode.startswith("sim"), "zenoh": None, "tlog": None,
                 "has_data": r.link is not None or bool(r.tlogs)}
    if r.link is not None:
        q = r.link
        w0, w1 = q["window_s"]
        rows = []
        for vid in ids:
            u = q["uavs"][vid]
            last = (wall_to_mission_time(r.traffic, [u["last_wall_s"]], r.limits.period_s, r.summary["t_final"])[0]
                    if math.isfinite(u["last_wall_s"]) else None)
            rows.append(dict(u, vid=vid, last_mission_s=last))
        out["zenoh"] = {"window_len_s": w1 - w0, "basis": q["window_basis"], "gap_threshold_s": q["gap_threshold_s"],
                        "lockstep": "lockstep" in r.mode, "kinds": q["kinds"], "rows": rows,
                        "ground": list(q["ground"].items())}
    if r.tlogs:
        keys = [v for v in ids if v in r.tlogs] + [k for k in r.tlogs if k not in ids]
        out["tlog"] = {"vehicles": keys, "types": sorted({t for st in r.tlogs.values() for t in st["by_type"]}),
                       "stats": r.tlogs, "missing": [v for v in ids if v not in r.tlogs],
                       "totals": (("count", "total messages", 1, "d"), ("rate_hz", "messages/s", 1, ".1f"),
                                  ("max_gap_s", "largest gap (ms)", 1e3, ".1f"))}
    return out


def render_html(r: RunDir) -> str:
    """The whole page as one string (no external resources)."""
    s = r.summary
    return _env().get_template("report.html.j2").render(
        title=f"sprayswarm report: {s['mission']} ({s['algorithm']}, {r.mode})", path=str(r.path), notes=r.notes,
        sections=SECTIONS, summary=_summary(r), figures=_figures(r), tables=_tables(r), events=_events(r),
        link=_link(r))
