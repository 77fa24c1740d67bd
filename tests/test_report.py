"""``python -m ground_station report DIR``: the self-contained HTML page, on real sim and run outputs.

Every expected number is recomputed here from the run directory's own files
(summary.json, timeseries.csv, zenoh_traffic.csv, tlogs) with the stdlib/pymavlink,
and the page is parsed with :mod:`html.parser`.
"""

from __future__ import annotations

import base64
import csv
import json
import math
import os
import shutil
import subprocess
import sys
from collections import Counter
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from ground_station.compare import PAPER_TABLE1, PAPER_TABLE2
from ground_station.report import (
    MissionLimits,
    ZenohTraffic,
    derive_alerts,
    markdown_to_html,
    wall_to_mission_time,
    zenoh_link_quality,
)

REPO = Path(__file__).resolve().parent.parent
PY = sys.executable
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
FIGS = ("trajectories.png", "pollutant.png", "spray_rates.png", "source_distance.png")


# --------------------------------------------------------------------------- helpers

class Node:
    def __init__(self, tag, attrs, parent=None):
        self.tag, self.attrs, self.parent, self.children, self.text = tag, dict(attrs), parent, [], ""

    def iter(self):
        yield self
        for c in self.children:
            yield from c.iter()

    def find_all(self, tag=None, **attrs):
        return [n for n in self.iter() if (tag is None or n.tag == tag)
                and all(n.attrs.get(k.replace("_", "-")) == v for k, v in attrs.items())]

    def find(self, tag=None, **attrs):
        found = self.find_all(tag, **attrs)
        assert found, f"no <{tag} {attrs}> in the page"
        return found[0]

    def all_text(self):
        return self.text + "".join(c.all_text() for c in self.children)


class Tree(HTMLParser):
    VOID = {"img", "meta", "br", "hr", "input", "link"}

    def __init__(self, text):
        super().__init__(convert_charrefs=True)
        self.root = Node("#root", [])
        self.cur = self.root
        self.feed(text)
        self.close()

    def handle_starttag(self, tag, attrs):
        n = Node(tag, attrs, self.cur)
        self.cur.children.append(n)
        if tag not in self.VOID:
            self.cur = n

    def handle_startendtag(self, tag, attrs):
        self.cur.children.append(Node(tag, attrs, self.cur))

    def handle_endtag(self, tag):
        n = self.cur
        while n is not self.root and n.tag != tag:
            n = n.parent
        assert n is not self.root, f"unbalanced </{tag}>"
        self.cur = n.parent

    def handle_data(self, data):
        self.cur.children.append(Node("#text", [], self.cur))
        self.cur.children[-1].text = data


def gs(*args, cwd=REPO, timeout=120):
    env = dict(os.environ, MAVLINK20="1")
    return subprocess.run([PY, "-m", "ground_station", *map(str, args)], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


def report(d: Path, *extra) -> Node:
    r = gs("report", d, *extra)
    assert r.returncode == 0, r.stderr
    out = Path(extra[extra.index("--out") + 1]) if "--out" in extra else d / "report.html"
    return Tree(out.read_text(encoding="utf-8")).root


def section(page: Node, sid: str) -> Node:
    return page.find("section", id=sid)


def read_cols(d: Path) -> dict[str, np.ndarray]:
    with (d / "timeseries.csv").open() as f:
        rows = list(csv.reader(f))
    arr = np.array([[float(x) for x in r] for r in rows[1:]])
    return {h: arr[:, i] for i, h in enumerate(rows[0])}


# --------------------------------------------------------------------------- fixtures (real runs)

@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("sim") / "out"
    r = gs("sim", "config/paper/consensus.toml", "--out", d, "--quiet", "--set", "run.duration_s=2.0")
    assert r.returncode == 0, r.stderr
    return d


@pytest.fixture(scope="module")
def limits_dir(tmp_path_factory):
    """A non-paper mission with a small per-UAV budget and a UAV starting next to the west wall."""
    base = tmp_path_factory.mktemp("limits")
    cfg = base / "limits.toml"
    cfg.write_text(
        f'extends = "{REPO / "config/paper/consensus_spray_limit.toml"}"\n'
        'name = "report-limits"\n[spray]\nk_s = 0.4\n[run]\nduration_s = 2.0\n'
        + "".join(f"[[vehicles]]\nid = {i}\nstart_east_m = {x}\nstart_north_m = {y}\n"
                  for i, (x, y) in enumerate([(0.01, 0.5), (0.33, 0.66), (0.66, 0.33), (0.66, 0.66)], start=1)))
    d = base / "out"
    r = gs("sim", cfg, "--out", d, "--quiet")
    assert r.returncode == 0, r.stderr
    return d


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    # the distributed run (router, plume, 4 mock autopilots, 4 agents): ~15 s, part of the normal suite
    d = tmp_path_factory.mktemp("run") / "out"
    r = gs("run", "config/paper/consensus.toml", "--out", d, "--auto-ports", "--quiet",
           "--set", "run.duration_s=1.0", timeout=240)
    assert r.returncode == 0, r.stderr
    return d


# --------------------------------------------------------------------------- sim output

def test_sim_summary_numbers_equal_summary_json(sim_dir):
    s = json.loads((sim_dir / "summary.json").read_text())
    page = report(sim_dir)
    summ = section(page, "summary")
    for key in ("P_max", "t_max", "P_final", "t_final", "spray_sum", "mass_balance_error"):
        cell = summ.find("td", data_key=key)
        assert float(cell.attrs["data-value"]) == s[key], key
        shown = float(cell.all_text())
        assert shown == pytest.approx(s[key], rel=1e-3, abs=5e-5), key  # the visible text, at its precision
    assert float(summ.find("td", data_key="spray_wasted_total").attrs["data-value"]) == pytest.approx(
        sum(s["spray_wasted"]), rel=1e-12)
    assert summ.find("td", data_key="mission").all_text() == s["mission"]
    assert summ.find("td", data_key="algorithm").all_text() == s["algorithm"]
    assert summ.find("td", data_key="mode").all_text() == "sim"
    # per-UAV table: one row per UAV, in vehicle order, with the summary's numbers
    rows = summ.find("table", id="per-uav").find_all("tr", )[1:]
    assert [int(r.attrs["data-uav"]) for r in rows] == s["vehicle_ids"]
    for j, row in enumerate(rows):
        vals = {c.attrs["data-key"]: c.attrs["data-value"] for c in row.find_all("td") if "data-key" in c.attrs}
        assert float(vals["spray_total"]) == s["spray_total"][j]
        assert float(vals["spray_wasted"]) == s["spray_wasted"][j]
        arr = s["arrival_time_s"][str(s["vehicle_ids"][j])]
        assert (vals["arrival_time_s"] == "") if arr is None else float(vals["arrival_time_s"]) == arr


def test_sim_figures_embedded_as_png_data_uris_and_page_self_contained(sim_dir, tmp_path):
    out = tmp_path / "elsewhere" / "r.html"
    page = report(sim_dir, "--out", out)
    imgs = {i.attrs["data-figure"]: i.attrs["src"] for i in section(page, "figures").find_all("img")}
    assert set(imgs) == set(FIGS)
    for name, src in imgs.items():
        assert src.startswith("data:image/png;base64,")
        raw = base64.b64decode(src.split(",", 1)[1], validate=True)
        assert raw.startswith(PNG_MAGIC) and raw[12:16] == b"IHDR"
        assert raw == (sim_dir / name).read_bytes()
    # nothing is fetched from outside the file
    for n in page.iter():
        for a in ("src", "href"):
            v = n.attrs.get(a)
            if v is not None:
                assert v.startswith(("data:", "#")), (n.tag, a, v[:40])
    assert not page.find_all("script") and not page.find_all("link")


def test_sim_paper_tables_have_this_run_and_paper_reference(sim_dir):
    s = json.loads((sim_dir / "summary.json").read_text())
    page = report(sim_dir)
    tables = section(page, "tables").find_all("table")
    t1, t2 = tables[0], tables[1]
    head1 = [c.all_text() for c in t1.find_all("th")]
    row1 = [c.all_text() for c in t1.find_all("td")]
    assert row1[0] == s["mission"]
    assert float(row1[head1.index("P_max")]) == pytest.approx(s["P_max"], abs=5e-5)
    assert float(row1[head1.index("P_final")]) == pytest.approx(s["P_final"], abs=5e-5)
    ref = PAPER_TABLE1[s["mission"]]
    assert [float(row1[head1.index(h)]) for h in ("paper P_max", "paper t_max", "paper P_final")] == \
        pytest.approx(ref, abs=5e-5)
    head2 = [c.all_text() for c in t2.find_all("th")]
    n = len(s["vehicle_ids"])
    assert [h for h in head2 if h.startswith("S") and h[1:].isdigit()] == [f"S{i + 1}" for i in range(n)]
    row2 = [c.all_text() for c in t2.find_all("td")]
    assert [float(row2[head2.index(f"S{i + 1}")]) for i in range(n)] == pytest.approx(s["spray_total"], abs=5e-3)
    assert row2[head2.index("paper")] == " / ".join(f"{x:.2f}" for x in PAPER_TABLE2[s["mission"]])


def test_sim_link_quality_says_no_link_data_and_events_timeline_present(sim_dir):
    page = report(sim_dir)
    link = section(page, "link-quality")
    assert "no link data (in-process simulation)" in link.all_text()
    assert not link.find_all("table")
    ev = section(page, "events")
    assert ev.find_all("svg"), "the timeline is an inline SVG"
    assert "mission time" in ev.all_text()


def test_derived_alerts_tank_empty_and_geofence(limits_dir):
    s = json.loads((limits_dir / "summary.json").read_text())
    cols = read_cols(limits_dir)
    page = report(limits_dir)
    rows = section(page, "events").find("table", id="events-table").find_all("tr")[1:]
    got = {}
    for r in rows:
        cells = [c.all_text() for c in r.find_all("td")]
        got.setdefault(r.attrs["data-kind"], []).append((float(cells[1]), cells[5]))
    k_s = 0.4
    expect_tank = []
    for vid in s["vehicle_ids"]:
        cum = cols[f"uav{vid}_spray_cum"]
        hit = np.nonzero(cum >= k_s * (1 - 1e-3))[0]
        if hit.size:
            expect_tank.append((round(float(cols["t_s"][hit[0]]), 3), str(vid)))
    assert expect_tank, "the small budget must empty at least one tank"
    assert sorted(got.get("tank_empty", [])) == sorted(expect_tank)
    # UAV 1 starts 0.01 m from the west wall: inside the 2 % band (geofence_margin_m = 0)
    geo = got.get("geofence_proximity", [])
    assert (0.0, "1") in geo
    for t, v in geo:
        k = int(np.argmin(np.abs(cols["t_s"] - t)))
        x, y = cols[f"uav{v}_east_m"][k], cols[f"uav{v}_north_m"][k]
        assert min(x, 1 - x, y, 1 - y) <= 0.02 + 1e-12
    # per-UAV table shows the capacity and when the tank ran dry
    per = section(page, "summary").find("table", id="per-uav")
    for t, v in expect_tank:
        row = per.find("tr", data_uav=v)
        cells = [c.all_text() for c in row.find_all("td")]
        assert float(cells[5]) == k_s and float(cells[6]) == pytest.approx(t, abs=5e-3)
    # a non-paper mission: no reference numbers, and says so
    t1 = section(page, "tables").find_all("table")[0]
    assert [c.all_text() for c in t1.find_all("td")][-3:] == ["–"] * 3
    assert "not one of the four paper cases" in section(page, "tables").all_text()


# --------------------------------------------------------------------------- run output

def test_run_link_quality_matches_traffic_csv_and_tlogs(run_dir):
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    s = json.loads((run_dir / "summary.json").read_text())
    ids = s["vehicle_ids"]
    with (run_dir / "zenoh_traffic.csv").open() as f:
        rows = list(csv.DictReader(f))
    # the mission window: samples with a tick number, else the ClockTicks (as documented in ground_station/report)
    ticked = [float(r["wall_s"]) for r in rows if r["tick"] != ""] or \
        [float(r["wall_s"]) for r in rows if r["kind"] == "ClockTick"]
    w0, w1 = min(ticked), max(ticked)
    period = 0.1
    page = report(run_dir)
    summ = section(page, "summary")
    assert summ.find("td", data_key="mode").all_text() == s["mode"]
    link = section(page, "link-quality")
    zt = link.find("table", id="link-zenoh")
    assert sorted(int(r.attrs["data-uav"]) for r in zt.find_all("tr") if "data-uav" in r.attrs) == sorted(ids)
    for vid in ids:
        mine = [r for r in rows if r["vehicle_id"] == str(vid)]
        assert mine, f"UAV {vid} sent nothing"
        row = zt.find("tr", data_uav=str(vid))
        cells = {c.attrs["data-kind"]: c for c in row.find_all("td") if "data-kind" in c.attrs}
        kinds = Counter(r["kind"] for r in mine)
        assert set(kinds) <= set(cells)
        for kind, cell in cells.items():
            assert int(cell.attrs["data-count"]) == kinds.get(kind, 0)
            inwin = sum(1 for r in mine if r["kind"] == kind and w0 <= float(r["wall_s"]) <= w1)
            assert float(cell.attrs["data-rate"]) == pytest.approx(inwin / (w1 - w0), rel=1e-9)
        keyed = {c.attrs["data-key"]: c.attrs["data-value"] for c in row.find_all("td") if "data-key" in c.attrs}
        assert int(keyed["count"]) == len(mine)
        t = sorted(float(r["wall_s"]) for r in mine if w0 <= float(r["wall_s"]) <= w1)
        gaps = [b - a for a, b in zip(t, t[1:])]
        assert float(keyed["max_gap_s"]) == pytest.approx(max(gaps), rel=1e-9)
        assert int(keyed["n_gaps"]) == sum(g > 2 * period for g in gaps)
    # every UAV's state stream is there at about one sample per tick
    assert all(int(zt.find("tr", data_uav=str(v)).find("td", data_kind="UavState").attrs["data-count"]) >= 9
               for v in ids)
    # tlogs: counts by message type, recomputed with pymavlink
    tt = link.find("table", id="link-tlog")
    for vid in ids:
        conn = mavutil.mavlink_connection(str(run_dir / "tlogs" / f"uav{vid}.tlog"))
        counts, stamps = Counter(), []
        while (m := conn.recv_match()) is not None:
            counts[m.get_type()] += 1
            stamps.append(m._timestamp)
        conn.close()
        assert counts["HEARTBEAT"] > 0
        for typ, n in counts.items():
            assert int(tt.find("td", data_uav=str(vid), data_type=typ).attrs["data-count"]) == n
        assert int(tt.find("td", data_uav=str(vid), data_key="count").attrs["data-value"]) == sum(counts.values())
        assert float(tt.find("td", data_uav=str(vid), data_key="max_gap_s").attrs["data-value"]) == \
            pytest.approx(float(np.max(np.diff(stamps))), rel=1e-9)
    # reported events all appear in the events table
    evrows = section(page, "events").find("table", id="events-table").find_all("tr", data_origin="reported")
    assert len(evrows) == len(s["events"])
    assert sorted(r.attrs["data-kind"] for r in evrows) == sorted(e["kind"] for e in s["events"])


# --------------------------------------------------------------------------- bad input

def _one_line_error(r, name):
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert name in lines[0], lines[0]


def test_bad_input_exit_2_one_line(sim_dir, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    _one_line_error(gs("report", empty), "summary.json")
    _one_line_error(gs("report", tmp_path / "nope"), "nope")

    def copy(name):
        d = tmp_path / name
        shutil.copytree(sim_dir, d)
        (d / "report.html").unlink(missing_ok=True)
        return d

    d = copy("badcsv")
    lines = (d / "timeseries.csv").read_text().splitlines()
    lines[3] = lines[3].replace(",", ",x", 1)
    (d / "timeseries.csv").write_text("\n".join(lines) + "\n")
    _one_line_error(gs("report", d), "timeseries.csv")
    assert not (d / "report.html").exists()

    d = copy("nan")  # a non-finite number: the report took it without a word
    lines = (sim_dir / "timeseries.csv").read_text().splitlines()
    row = lines[3].split(",")
    row[1] = "nan"
    lines[3] = ",".join(row)
    (d / "timeseries.csv").write_text("\n".join(lines) + "\n")
    _one_line_error(gs("report", d), "timeseries.csv: line 4, column P_total: expected a finite number, got 'nan'")

    d = copy("shortrow")
    (d / "timeseries.csv").write_text((sim_dir / "timeseries.csv").read_text() + "1.0,2.0\n")
    _one_line_error(gs("report", d), "timeseries.csv")

    d = copy("badjson")
    (d / "summary.json").write_text("{not json")
    _one_line_error(gs("report", d), "summary.json")

    d = copy("nofield")
    s = json.loads((sim_dir / "summary.json").read_text())
    del s["P_max"]
    (d / "summary.json").write_text(json.dumps(s))
    _one_line_error(gs("report", d), "P_max")

    d = copy("badtraffic")
    (d / "zenoh_traffic.csv").write_text("wall_s,key,bytes,kind,vehicle_id,tick\n1.0,k,zz,UavState,1,0\n")
    _one_line_error(gs("report", d), "zenoh_traffic.csv")

    d = copy("negtraffic")  # a negative size went into bytes_per_s without a word
    (d / "zenoh_traffic.csv").write_text("wall_s,key,bytes,kind,vehicle_id,tick\n1.0,k,-5,UavState,1,0\n")
    _one_line_error(gs("report", d), "zenoh_traffic.csv: line 2: expected wall_s a float >= 0, bytes an int >= 0")

    d = copy("badpng")
    (d / "pollutant.png").write_bytes(b"not a png")
    _one_line_error(gs("report", d), "pollutant.png")

    blocker = tmp_path / "a-file"
    blocker.write_text("")
    _one_line_error(gs("report", sim_dir, "--out", blocker / "r.html"), f"cannot write: {blocker} is not a directory")

    # fields the report reads beyond the required ones: tracebacks before (TypeError, ValueError)
    for name, field, value in (("badconfig", "config", 5), ("baddomain", "domain", "abc"),
                               ("shortdomain", "domain", [1.0])):
        d = copy(name)
        s = json.loads((sim_dir / "summary.json").read_text())
        s[field] = value
        (d / "summary.json").write_text(json.dumps(s))
        _one_line_error(gs("report", d), f"field '{field}'")


def test_replay_of_a_bad_summary_names_it(sim_dir, tmp_path):
    """`replay` read summary.json for its config path on its own: a list there was an
    AttributeError, a truncated file "no mission.toml; pass --config". It now reads it as the
    report does, first."""
    from ground_station.dashboard.replay import ReplayError, ReplaySource

    for name, text, want in (("list", "[]", "expected a JSON object"), ("cut", None, "invalid JSON"),
                             ("config", None, "field 'config'"), ("inf", None, "expected a finite number")):
        d = tmp_path / name
        shutil.copytree(sim_dir, d)
        (d / "mission.toml").unlink(missing_ok=True)
        if name == "cut":
            text = (sim_dir / "summary.json").read_text()[:100]
        if name == "config":
            text = json.dumps({**json.loads((sim_dir / "summary.json").read_text()), "config": 5})
        if name == "inf":  # the playback thread died on it, and the page froze at tick 0, still "healthy"
            lines = (sim_dir / "timeseries.csv").read_text().splitlines()
            row = lines[2].split(",")
            row[2] = "inf"
            (d / "timeseries.csv").write_text("\n".join(lines[:2] + [",".join(row)] + lines[3:]) + "\n")
            text = (sim_dir / "summary.json").read_text()
        (d / "summary.json").write_text(text)
        with pytest.raises(ReplayError) as e:
            ReplaySource(d)
        where = "timeseries.csv: line 3, column uav1_east_m" if name == "inf" else "summary.json"
        assert str(e.value).startswith(f"replay {d}: {d / where}") and want in str(e.value), str(e.value)


def test_text_from_the_run_directory_is_escaped(sim_dir, tmp_path):
    """A mission name with markup shows as text wherever it appears (title, summary, tables)."""
    d = tmp_path / "markup"
    shutil.copytree(sim_dir, d)
    s = json.loads((d / "summary.json").read_text())
    s["mission"] = "<script>alert('x')</script> & <b>bold</b>"
    (d / "summary.json").write_text(json.dumps(s))
    page = report(d)
    assert not page.find_all("script") and not page.find_all("b")
    assert page.find("title").all_text().startswith(f"sprayswarm report: {s['mission']}")
    assert section(page, "summary").find("td", data_key="mission").all_text() == s["mission"]
    t1 = section(page, "tables").find_all("table")[0]
    assert t1.find_all("td")[0].all_text() == s["mission"]


# --------------------------------------------------------------------------- pure functions

def _traffic(samples):
    """samples: (wall_s, kind, vehicle_id or -1, tick or -1)."""
    w, k, v, t = zip(*samples)
    return ZenohTraffic(np.array(w, float), np.array(k, dtype=object), np.full(len(w), 50),
                        np.array(v, int), np.array(t, int))


def test_link_quality_gaps_and_rates_on_a_known_stream():
    np.seterr(all="raise")
    T = 0.1
    clock = [(0.05 + k * T, "ClockTick", -1, k) for k in range(21)]  # window 0.05 .. 2.05 s
    uav1 = [(0.06 + k * T, "UavState", 1, k) for k in range(21)]
    uav2 = [(0.07 + k * T, "UavState", 2, k) for k in range(21) if not 5 <= k <= 9]  # 6 periods silent
    q = zenoh_link_quality(_traffic(clock + uav1 + uav2), [1, 2, 3], T)
    assert q["window_s"] == pytest.approx((0.05, 2.07))  # every ticked sample, UAV 2's last at 2.07
    assert q["uavs"][1]["n_gaps"] == 0 and q["uavs"][1]["max_gap_s"] == pytest.approx(T)
    assert q["uavs"][1]["by_kind"]["UavState"]["rate_hz"] == pytest.approx(21 / 2.02)
    assert q["uavs"][2]["n_gaps"] == 1 and q["uavs"][2]["max_gap_s"] == pytest.approx(6 * T)
    assert q["uavs"][2]["gaps"][0] == pytest.approx((0.07 + 4 * T, 0.07 + 10 * T))
    assert q["uavs"][3]["count"] == 0 and math.isnan(q["uavs"][3]["max_gap_s"])
    assert q["ground"]["ClockTick"]["count"] == 21
    # without tick numbers the ClockTicks bound the window and it maps linearly onto [0, t_final]
    untick = _traffic([(w, k, v, -1) for w, k, v, _ in clock + uav1 + uav2])
    q2 = zenoh_link_quality(untick, [1, 2], T)
    assert q2["window_s"] == pytest.approx((0.05, 2.05)) and q2["uavs"][2]["n_gaps"] == 1
    assert wall_to_mission_time(untick, [0.05, 1.05, 2.05], T, 2.0) == pytest.approx([0.0, 1.0, 2.0])
    # wall clock maps to mission time through the ClockTicks
    assert wall_to_mission_time(_traffic(clock), [0.05, 0.55, 1.0], T) == pytest.approx([0.0, 0.5, 0.95])
    # the gap becomes a link_gap alert at the mission time it started
    cols = {"t_s": np.arange(21) * T}
    for v in (1, 2, 3):
        cols |= {f"uav{v}_{c}": np.full(21, 0.5) for c in ("east_m", "north_m", "spray_cum")}
    lim = MissionLimits(period_s=T, domain_m=(1.0, 1.0), tank_capacity={1: math.inf, 2: 1.0, 3: 0.5},
                        geofence_margin_m=0.0)
    al = derive_alerts(cols, [1, 2, 3], lim, q, _traffic(clock + uav1 + uav2))
    gaps = [a for a in al if a["kind"] == "link_gap"]
    assert len(gaps) == 1 and gaps[0]["vehicle_id"] == 2
    assert gaps[0]["t_s"] == pytest.approx(0.02 + 4 * T) and gaps[0]["t_end_s"] == pytest.approx(0.02 + 10 * T)
    # spray_cum 0.5 reaches UAV 3's 0.5 capacity at t = 0 only; UAV 2 (1.0) never; nobody is near a wall
    tank = [(a["vehicle_id"], a["t_s"]) for a in al if a["kind"] == "tank_empty"]
    assert tank == [(3, 0.0)]
    assert not [a for a in al if a["kind"] == "geofence_proximity"]


def test_markdown_tables_render_as_html_tables():
    md = ("# Top\n\n## Table A\n\n| a | b `c` |\n|---|---|\n| 1 | <x> |\n| 2 | 3 |\n\nsome `code` text\n\n"
          "![overlay](pollutant_overlay.png)\n")
    root = Tree(markdown_to_html(md, heading_offset=3)).root
    assert not root.find_all("img") and len(root.find_all("p")) == 1  # the image and its paragraph are gone
    assert not root.find_all("h1") and not root.find_all("h2")
    assert root.find("h4").all_text() == "Table A"
    tab = root.find("table")
    assert [c.all_text() for c in tab.find_all("th")] == ["a", "b c"]
    assert [[c.all_text() for c in r.find_all("td")] for r in tab.find_all("tr")[1:]] == [["1", "<x>"], ["2", "3"]]
    assert root.find("p").find("code").all_text() == "code"


@pytest.mark.parametrize("row", ["-1.0,k,5,UavState,1,0", "1.0,k,-5,UavState,1,0", "1.0,k,5,UavState,-3,0",
                                 "1.0,k,5,UavState,1,-2", "inf,k,5,UavState,1,0"])
def test_traffic_rows_that_count_nothing_are_refused_naming_the_line(tmp_path, row):
    from ground_station.report import ReportError, read_traffic

    p = tmp_path / "zenoh_traffic.csv"
    p.write_text(f"wall_s,key,bytes,kind,vehicle_id,tick\n0.5,k,5,UavState,1,\n{row}\n")
    with pytest.raises(ReportError, match="line 3: expected wall_s a float >= 0"):
        read_traffic(p)


def test_traffic_rows_out_of_time_order_give_the_same_link_quality():
    """Rows are stamped before the log's lock: two threads' rows can swap. The analyses sort."""
    from ground_station.report import ZenohTraffic
    from ground_station.report.analysis import zenoh_link_quality

    rng = np.random.default_rng(5)
    n = 400
    wall = np.sort(rng.uniform(0, 10, n))
    tick = np.arange(n) // 4
    vid = rng.integers(1, 4, n)
    kind = np.array(["UavState"] * n, dtype=object)
    kind[::4] = "ClockTick"
    vid[::4] = -1
    tr = ZenohTraffic(wall, kind, rng.integers(10, 90, n), vid, tick)
    perm = rng.permutation(n)
    shuffled = ZenohTraffic(wall[perm], kind[perm], tr.bytes[perm], vid[perm], tick[perm])
    assert zenoh_link_quality(shuffled, [1, 2, 3], 0.1) == zenoh_link_quality(tr, [1, 2, 3], 0.1)
