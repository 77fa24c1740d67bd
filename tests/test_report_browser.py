"""The HTML report of a real distributed run, in a real browser (Debian chromium driven by
Playwright): every section is there, in order, and drawn; the figures load from the page
itself; nothing is fetched from outside it. A full-page screenshot goes to tmp_path."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SECTIONS = [("summary", "Summary"), ("figures", "Figures"), ("tables", "Paper-style tables"),
            ("events", "Events and alerts"), ("link-quality", "Link quality per UAV")]


@pytest.fixture(scope="module")
def run_report(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("run") / "out"
    env = dict(os.environ, MAVLINK20="1")
    r = subprocess.run([sys.executable, "-m", "ground_station", "run", "config/paper/consensus.toml", "--out", str(d),
                        "--auto-ports", "--quiet", "--set", "run.duration_s=1.0"], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([sys.executable, "-m", "ground_station", "report", str(d)], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return d


def test_report_in_chromium_shows_every_section_and_fetches_nothing(page, run_report, tmp_path):
    summary = json.loads((run_report / "summary.json").read_text())
    ids = summary["vehicle_ids"]
    requests = []
    page.on("request", lambda req: requests.append(req.url))
    page.set_viewport_size({"width": 1100, "height": 900})
    page.goto((run_report / "report.html").as_uri())
    page.wait_for_load_state("load")

    # the page itself and its data: URIs, nothing else
    assert [u for u in requests if not u.startswith(("file://", "data:"))] == []
    assert not page.js_errors
    assert page.title() == f"sprayswarm report: {summary['mission']} ({summary['algorithm']}, {summary['mode']})"

    # the sections, in the order of the navigation bar, each drawn and below the previous one
    nav = page.eval_on_selector_all("nav a", "as => as.map(a => [a.getAttribute('href'), a.textContent])")
    assert nav == [[f"#{sid}", heading] for sid, heading in SECTIONS]
    tops = []
    for sid, heading in SECTIONS:
        sec = page.locator(f"section#{sid}")
        assert sec.locator("h2").inner_text() == heading
        box = sec.bounding_box()
        assert box is not None and box["height"] > 40 and box["width"] > 500, (sid, box)
        tops.append(box["y"])
    assert tops == sorted(tops)

    # summary: the numbers of summary.json, one row per UAV
    assert page.locator("#summary td[data-key=P_max]").get_attribute("data-value") == repr(summary["P_max"])
    assert page.locator("#per-uav tbody tr").count() == len(ids)

    # figures: four PNGs decoded by the browser and laid out at a readable size
    figs = page.eval_on_selector_all("#figures img", "is => is.map(i => [i.dataset.figure, i.complete, "
                                     "i.naturalWidth, i.getBoundingClientRect().width])")
    assert sorted(f[0] for f in figs) == ["pollutant.png", "source_distance.png", "spray_rates.png",
                                          "trajectories.png"]
    assert all(done and natural > 200 and shown > 300 for _, done, natural, shown in figs), figs

    # the paper-style tables, rendered from Markdown: Table 1 names this mission
    tables = page.locator("#tables table.paper")
    assert tables.count() >= 5
    assert tables.first.locator("tbody td").first.inner_text() == summary["mission"]
    headings = page.eval_on_selector_all("#tables h4", "hs => hs.map(h => h.textContent)")
    assert headings[:2] == ["Table 1: total pollutant P = ∫ρ", "Table 2: total neutralizer sprayed per UAV"]

    # events: the timeline is drawn, with one mark per row of the table below it
    svg = page.locator("#events svg.timeline").bounding_box()
    assert svg is not None and svg["width"] > 800 and svg["height"] > 150
    rows = page.locator("#events-table tbody tr").count()
    assert rows > 0 and page.locator("#events svg .ev").count() == rows

    # link quality: the Zenoh and tlog tables, a row and a column per UAV
    assert page.locator("#link-zenoh tbody tr").count() == len(ids)
    assert page.locator("#link-tlog thead th[data-uav]").count() == len(ids)

    # the navigation scrolls to a section
    page.click("nav a[href='#link-quality']")
    page.wait_for_function("Math.abs(document.querySelector('#link-quality').getBoundingClientRect().top) < 2")

    shot = tmp_path / "report.png"
    page.screenshot(path=str(shot), full_page=True)
    assert shot.stat().st_size > 100_000  # a drawn page, figures and all
