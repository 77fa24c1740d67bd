"""Every documented command runs as a real subprocess (the others are covered in
test_config, test_run_e2e, test_field_safety, test_report, test_keys, test_dashboard_browser,
test_mock_* and test_benchmarks_smoke)."""

import json
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from ground_station.router import Router
from sprayswarm.config import json_schema, load_mission
from sprayswarm.zenoh_conf import free_tcp_port

REPO = Path(__file__).resolve().parent.parent
PY = sys.executable


def run(*args, timeout=300):
    return subprocess.run([PY, "-m", *args], capture_output=True, text=True, cwd=REPO, timeout=timeout)


def test_sim_writes_the_documented_outputs(tmp_path):
    r = run("ground_station", "sim", "config/paper/consensus.toml", "--out", str(tmp_path), "--quiet",
            "--set", "run.duration_s=2.0")
    assert r.returncode == 0, r.stderr
    s = json.loads((tmp_path / "summary.json").read_text())
    for k in ("P_max", "t_max", "P_final", "t_final", "spray_total", "spray_wasted", "mass_balance_error"):
        assert k in s
    assert len(s["spray_total"]) == 4 and s["t_final"] == 2.0 and s["mass_balance_error"] < 1e-10
    head = (tmp_path / "timeseries.csv").read_text().splitlines()[0].split(",")
    assert head[:2] == ["t_s", "P_total"] and "uav3_spray_cum" in head and "uav4_in_area" in head
    for png in ("trajectories", "pollutant", "spray_rates", "source_distance"):
        assert (tmp_path / f"{png}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_compare_writes_tables_and_overlay(tmp_path):
    r = run("ground_station", "compare", "config/paper/cvt.toml", "config/paper/consensus.toml", "--out",
            str(tmp_path), "--quiet", "--set", "run.duration_s=2.0")
    assert r.returncode == 0, r.stderr
    md = (tmp_path / "comparison.md").read_text()
    for cvt_or_consensus in ("paper-cvt", "paper-consensus"):
        s = json.loads((tmp_path / cvt_or_consensus / "summary.json").read_text())
        assert f"| {cvt_or_consensus} | {s['algorithm']} | {s['P_max']:.4f} | {s['t_max']:.4f} | {s['P_final']:.4f} |" in md
    assert "12.9186" in md and "4.25 / 0.53 / 9.01 / 4.18" in md  # the paper's numbers beside ours
    # every mission's figures (drawn by one reusable worker while the next mission flew) and
    # the overlay are the bytes drawn in-process from the outputs
    from ground_station.figures import FIGURES, overlay_pollutant, write_figures
    from ground_station.outputs import load_run

    runs = []
    for name in ("paper-cvt", "paper-consensus"):
        runs.append(load_run(tmp_path / name))
        ref = tmp_path / "inline" / name
        ref.mkdir(parents=True)
        write_figures(runs[-1], ref)
        for png in FIGURES:
            assert (tmp_path / name / png).read_bytes() == (ref / png).read_bytes(), (name, png)
    overlay_pollutant(runs, tmp_path / "inline" / "overlay.png")
    assert (tmp_path / "pollutant_overlay.png").read_bytes() == (tmp_path / "inline" / "overlay.png").read_bytes()


def test_schema_command_matches_the_shipped_schema():
    r = run("ground_station", "schema")
    assert r.returncode == 0 and json.loads(r.stdout) == json_schema()


def test_demo_runs_the_paper_comparison_and_a_distributed_run(tmp_path):
    r = run("ground_station", "demo", "--out", str(tmp_path), "--quiet", timeout=600)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "paper" / "comparison.md").exists()
    sim = json.loads((tmp_path / "paper" / "paper-consensus" / "summary.json").read_text())
    dist = json.loads((tmp_path / "distributed" / "summary.json").read_text())
    assert abs(dist["P_final"] - sim["P_final"]) <= 1e-6 * sim["P_max"]
    assert (tmp_path / "distributed" / "report.html").stat().st_size > 10_000
    assert "comparison.md" in r.stdout and "report.html" in r.stdout
    # the committed calibrated configs beside the paper and the scales-chosen ones
    fid = (tmp_path / "fidelity.md").read_text()
    assert "config/paper_calibrated" in fid and "held out" in fid and fid.count("| paper-cvt (fit) |") == 7
    cal = json.loads((tmp_path / "paper_calibrated" / "paper-cvt-calibrated" / "summary.json").read_text())
    assert cal["t_final"] == pytest.approx(5.4)
    # it says whether these runs took the calibration's numerics, and how to, if they did not
    from ground_station.calibrate import CALIBRATED_DIR
    from sprayswarm.numerics import mismatch, reproduce_env

    rec = json.loads((CALIBRATED_DIR / "calibration.json").read_text())["numerics"]
    env, why = reproduce_env(rec), mismatch(rec)
    assert "## Numerics" in fid
    if not env and not why:
        assert "took the calibration's numerics" in fid
        assert cal["P_final"] == json.loads((CALIBRATED_DIR / "calibration.json").read_text())["summaries"]["paper-cvt"]["P_final"]
    else:
        assert "did not take the calibration's numerics" in fid and all(v in fid for v in env.values())


def _monitor_mission(p: subprocess.Popen, http: int, timeout_s: float = 60.0) -> dict:
    """The `/api/mission` of the monitor ``p`` serves on port ``http``, once it serves."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return json.loads(urllib.request.urlopen(f"http://127.0.0.1:{http}/api/mission", timeout=2).read())
        except OSError:
            if p.poll() is not None or time.monotonic() > deadline:
                p.kill()  # (its stderr can be read only once it is gone)
                pytest.fail(f"monitor not serving (exit {p.wait()}): {p.communicate(timeout=10)[1][-2000:]}")
            time.sleep(0.3)


def test_monitor_serves_the_dashboard_for_a_live_router(tmp_path):
    port = free_tcp_port()
    http = free_tcp_port()
    with Router([f"tcp/127.0.0.1:{port}"]):
        p = subprocess.Popen([PY, "-m", "ground_station", "monitor", "config/paper/consensus.toml", "--router",
                              f"tcp/127.0.0.1:{port}", "--http-port", str(http)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
        try:
            info = _monitor_mission(p, http)
            assert [v["id"] for v in info["vehicles"]] == load_mission(REPO / "config/paper/consensus.toml").vehicle_ids
        finally:
            p.send_signal(signal.SIGTERM)
            rc = p.wait(timeout=20)
    assert rc == 0


def test_monitor_joins_a_secured_mission_with_the_bundle(tmp_path):
    """A `run --security` router listens on tls/ only, with mutual TLS and the ACL: `monitor`
    could not join it (no certificate, tcp/). With `--security` it dials tls/ as the bundle's
    `monitor` identity and serves; without it, it names the router it could not reach."""
    from sprayswarm.security import load_bundle

    keys = tmp_path / "keys"
    r = run("ground_station", "keys", "config/paper/consensus.toml", "--out", str(keys), timeout=60)
    assert r.returncode == 0, r.stderr
    bundle = load_bundle(keys)
    port, http = free_tcp_port(), free_tcp_port()
    with Router([f"tls/127.0.0.1:{port}"], tls=bundle.router_tls(), acl=bundle.acl("paper-consensus")):
        plain = run("ground_station", "monitor", "config/paper/consensus.toml", "--router", f"tcp/127.0.0.1:{port}",
                    "--http-port", str(http), timeout=60)
        assert plain.returncode == 1 and "cannot reach the mission router" in plain.stderr, plain.stderr
        p = subprocess.Popen([PY, "-m", "ground_station", "monitor", "config/paper/consensus.toml", "--router",
                              f"tcp/127.0.0.1:{port}", "--security", str(keys), "--http-port", str(http)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
        try:
            assert _monitor_mission(p, http)["vehicles"]
        finally:
            p.send_signal(signal.SIGTERM)
            rc = p.wait(timeout=20)
    assert rc == 0


def test_run_refuses_an_external_vehicle_the_mission_does_not_have(tmp_path):
    """`run --external 2,9` on a four-vehicle mission: exit 2 and one line naming the flag, the
    vehicle and the mission's vehicles, before anything starts (no output directory)."""
    out = tmp_path / "out"
    r = run("ground_station", "run", str(REPO / "config/paper/consensus.toml"), "--external", "2,9",
            "--out", str(out), "--quiet", timeout=60)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert "--external: vehicle 9 is not in mission 'paper-consensus' (its vehicles: 1-4)" in lines[0]
    assert not out.exists()


@pytest.mark.parametrize("command", ["sim", "run", "sweep"])
def test_an_output_directory_that_cannot_be_made_is_one_line_before_any_work(tmp_path, command):
    """`--out` under a regular file: exit 2 and one line naming --out and the path, before the
    mission runs (no traceback, and a long run is not lost at its end)."""
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    # (a sweep of 2,000 missions: it used to run them all before it tried --out, past this timeout)
    extra = {"run": ["--auto-ports"], "sweep": ["--param", "control.k_p=1:2:2000"]}.get(command, [])
    r = run("ground_station", command, str(REPO / "config/paper/consensus.toml"), *extra,
            "--out", str(blocker / "out"), "--quiet", timeout=60)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert lines[0].startswith(f"error: --out {blocker / 'out'}: {blocker}") and "Not a directory" in lines[0]
    assert "tick" not in r.stdout + r.stderr


def test_run_with_a_missing_security_bundle_is_one_line(tmp_path):
    """`run --security DIR` where DIR holds no bundle: exit 2, one line naming the manifest."""
    r = run("ground_station", "run", str(REPO / "config/paper/consensus.toml"), "--security", str(tmp_path / "none"),
            "--out", str(tmp_path / "out"), timeout=60)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert lines[0] == f"error: {tmp_path / 'none' / 'security.toml'}: no security manifest (generate one with " \
                       "`python -m ground_station keys`)"


def test_a_dashboard_port_in_use_is_one_line_naming_it(tmp_path):
    """`run --dashboard-port P` and `replay --http-port P` with P taken on 127.0.0.1: one line
    naming the dashboard's address, no traceback; run starts no child."""
    import socket

    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    port = taken.getsockname()[1]
    try:
        sim_dir = tmp_path / "sim"
        assert run("ground_station", "sim", str(REPO / "config/paper/cvt.toml"), "--set", "run.duration_s=0.3",
                   "--out", str(sim_dir), "--quiet").returncode == 0
        for argv in (["run", str(REPO / "config/paper/consensus.toml"), "--dashboard-port", str(port),
                      "--auto-ports", "--quiet", "--out", str(tmp_path / "run")],
                     ["replay", str(sim_dir), "--config", str(REPO / "config/paper/cvt.toml"), "--http-port", str(port)]):
            r = run("ground_station", *argv, timeout=60)
            lines = r.stderr.strip().splitlines()
            assert r.returncode != 0 and len(lines) == 1, r.stderr
            assert lines[0] == f"error: dashboard http://127.0.0.1:{port}: Address already in use", lines
        assert not (tmp_path / "run" / "logs").exists() or not any((tmp_path / "run" / "logs").iterdir())
    finally:
        taken.close()


def test_run_whose_router_port_is_taken_is_one_line(tmp_path):
    """Two runs on the same ports (no --auto-ports): the second's router cannot listen. One
    line naming the endpoint and the hint, exit 1, no traceback, and no child left behind."""
    import socket

    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    port = taken.getsockname()[1]
    try:
        r = run("ground_station", "run", str(REPO / "config/paper/consensus.toml"), "--quiet",
                "--set", f"run.router_listen=[\"tcp/127.0.0.1:{port}\"]", "--out", str(tmp_path / "run"), timeout=60)
    finally:
        taken.close()
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 1 and len(lines) == 1, r.stderr
    assert lines[0].startswith(f"error: run failed: cannot open the mission router on tcp/127.0.0.1:{port}: ")
    assert "Address already in use" in lines[0] and ".rs:" not in lines[0] and "--auto-ports" in lines[0]
    ps = subprocess.run(["ps", "-eo", "args"], capture_output=True, text=True).stdout
    assert str(tmp_path) not in ps


def test_verbose_run_gives_its_children_debug_logs_too(tmp_path):
    """`python -m ground_station -v run`: the agents (here one host of four) and the mock
    autopilots log at DEBUG into logs/ as well, not only the ground station; without -v they
    log at their usual levels (agents INFO, the bridge WARNING)."""
    logs = {}
    for verbose in (True, False):
        out = tmp_path / ("verbose" if verbose else "plain")
        r = run("ground_station", *(["-v"] if verbose else []), "run", "config/paper/consensus.toml", "--out", str(out),
                "--auto-ports", "--quiet", "--set", "run.duration_s=0.5", "--set", "run.clock=lockstep")
        assert r.returncode == 0, r.stderr[-2000:]
        logs[verbose] = {p.stem: p.read_text() for p in (out / "logs").glob("*.log")}
    hosts = [name for name in logs[True] if name.startswith(("host", "agent"))]
    assert hosts and all(" DEBUG onboard.agent: tick 0 phases ms" in logs[True][h] for h in hosts), hosts
    assert " INFO sim_bridge" in logs[True]["sim_bridge"]
    assert not any(" DEBUG " in text for text in logs[False].values())
    assert " INFO sim_bridge" not in logs[False]["sim_bridge"]


@pytest.mark.parametrize("config, n", [("config/paper/consensus.toml", 4), ("config/examples/sixteen_uavs.toml", 16)])
def test_run_prints_each_checklist_of_a_small_swarm_and_folds_a_large_ones_passing_ones(tmp_path, config, n):
    """`run` prints every vehicle's pre-flight checklist up to 8 vehicles; above that, the
    checklists of mock vehicles that pass are one line for all (a 64-UAV run would print 448 lines
    of them), each still in the run's events. Every line stands above the progress bar."""
    r = run("ground_station", "run", config, "--set", "run.duration_s=0.3", "--auto-ports", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr[-2000:]
    full = r.stderr.count("pre-flight checklist, vehicle ")
    folded = r.stderr.count(f"pre-flight checklists of vehicles 1-{n}: every item passed")
    assert (full, folded) == ((4, 0) if n <= 8 else (0, 1)), r.stderr[-3000:]
    # no line begins on the progress bar's own line
    assert not [ln for ln in r.stderr.split("\n") if "tick/s]pre-flight" in ln], r.stderr[-2000:]
    events = json.loads((tmp_path / "summary.json").read_text())["events"]
    texts = [e["text"] for e in events if e["kind"] == "preflight"]
    assert len(texts) == n and all(t.startswith("pre-flight checklist, vehicle ") and "[ ]" not in t for t in texts)


@pytest.mark.parametrize("config", ["config/paper/consensus.toml", "config/examples/sixteen_uavs.toml"])
def test_sims_summary_line_gives_each_spray_total_of_a_small_swarm_and_the_sum_of_a_large_one(tmp_path, config):
    """Up to 8 UAVs the line gives each one's spray total; above, the sum and the largest with
    its vehicle (256 totals made one line of 1,630 characters), as summary.json has them."""
    r = run("ground_station", "sim", config, "--out", str(tmp_path), "--quiet", "--set", "run.duration_s=1.0")
    assert r.returncode == 0, r.stderr
    s = json.loads((tmp_path / "summary.json").read_text())
    totals, line = s["spray_total"], r.stdout.splitlines()[0]
    if len(totals) <= 8:
        assert "spray=" + ", ".join(f"{x:.2f}" for x in totals) + "," in line, line
    else:
        top = max(range(len(totals)), key=totals.__getitem__)
        want = (f"spray={sum(totals):.2f} over {len(totals)} UAVs (most: vehicle {s['vehicle_ids'][top]}, "
                f"{totals[top]:.2f}; each in summary.json)")
        assert want in line and len(line) < 200, line


def test_runs_progress_bar_times_the_mission_from_its_first_tick_not_the_start_up():
    """A real tqdm bar, drawn while the vehicles start up (here 0.3 s), then three ticks: its
    elapsed time and rate are the mission's (tqdm had shown the start-up as the first tick)."""
    import io

    from tqdm import tqdm

    from ground_station.cli import mission_progress

    bar = tqdm(total=3, file=io.StringIO(), mininterval=0)
    on_tick = mission_progress(bar)
    time.sleep(0.3)  # the start-up
    for _ in range(3):
        on_tick(None)
    d = bar.format_dict
    assert d["n"] == 3 and d["total"] == 3 and d["elapsed"] < 0.2, d
    bar.close()


def test_compare_tables_line_up_missions_of_other_swarms_by_vehicle_id():
    """Missions with other vehicles side by side: a column for every vehicle id of any of them,
    each mission's numbers under its own vehicles' ids and a dash where it has no such UAV, and
    every row as many cells as its header (a 4-UAV row beside a 16-UAV one had stopped short, and
    its missing totals read "nan")."""
    from ground_station.compare import comparison_markdown

    def summary(name, ids, spray, arrival):
        return {"mission": name, "algorithm": "consensus", "P_max": 1.0, "t_max": 0.5, "P_final": 0.1,
                "vehicle_ids": ids, "spray_total": spray, "spray_sum": sum(spray), "spray_wasted": [0.0] * len(ids),
                "spray_balance_cv": 0.0, "arrival_time_s": {str(v): a for v, a in zip(ids, arrival)},
                "source_approach_time_s": {str(v): None for v in ids}, "mass_balance_error": 0.0}

    text = comparison_markdown([summary("a", [1, 2], [1.25, 2.5], [0.5, None]),
                                summary("b", [2, 5], [7.0, 3.0], [0.25, 1.5])])
    rows = [ln for ln in text.splitlines() if ln.startswith("|")]
    tables, cur = [], []
    for ln in text.splitlines():
        if ln.startswith("|"):
            cur.append(ln)
        elif cur:
            tables.append(cur)
            cur = []
    tables.append(cur) if cur else None
    for t in tables:
        assert len({ln.count("|") for ln in t}) == 1, t  # every row as wide as its header
    assert "| mission | S1 | S2 | S5 | ΣS |" in text
    assert "| a | 1.25 | 2.50 | – | 3.75 |" in text and "| b | – | 7.00 | 3.00 | 10.00 |" in text
    assert "| a | 0.5 | – | – |" in text and "| b | – | 0.2 | 1.5 |" in text  # arrival, by id
    assert "nan" not in text and rows


def test_compare_gives_a_large_swarms_spread_not_a_column_each():
    """Above 16 UAVs a column each would not be read (a 256-UAV mission made tables 256 wide):
    each row gives how many UAVs, the smallest, median and largest spray (with its vehicle), and
    how many got there, first, median and last."""
    from ground_station.compare import comparison_markdown

    ids = list(range(1, 21))
    spray = [float(v % 5) for v in ids]  # 0..4, the largest first at vehicle 4
    arrival = {str(v): (0.1 * v if v <= 6 else None) for v in ids}
    s = {"mission": "big", "algorithm": "cvt", "P_max": 1.0, "t_max": 0.5, "P_final": 0.1, "vehicle_ids": ids,
         "spray_total": spray, "spray_sum": sum(spray), "spray_wasted": [0.0] * 20, "spray_balance_cv": 0.5,
         "arrival_time_s": arrival, "source_approach_time_s": {str(v): None for v in ids}, "mass_balance_error": 0.0}
    text = comparison_markdown([s])
    assert "| mission | UAVs | S min | S median | S max (vehicle) | ΣS |" in text
    assert "| big | 20 | 0.00 | 2.00 | 4.00 (#4) | 40.00 |" in text, text
    assert "| big | 6 of 20 | 0.1 | 0.4 | 0.6 |" in text and "| big | 0 of 20 | – | – | – |" in text, text
    assert "S20" not in text and "UAV 20" not in text


def test_compare_keeps_missions_of_one_name_apart(tmp_path):
    """Two configs whose missions share a name (both extend the CVT case) and one config given
    twice: each mission gets a folder of its own and a row label of its own. They shared one
    folder, so the second overwrote the first, which the tables then showed twice."""
    for d, k_p in (("a", 0.3), ("b", 4.0)):
        (tmp_path / d).mkdir()
        (tmp_path / d / "m.toml").write_text(f'extends = "{REPO / "config/paper/cvt.toml"}"\n[control]\nk_p = {k_p}\n')
    out = tmp_path / "out"
    r = run("ground_station", "compare", str(tmp_path / "a" / "m.toml"), str(tmp_path / "b" / "m.toml"),
            "config/paper/consensus.toml", "--out", str(out), "--quiet", "--set", "run.duration_s=1.0")
    assert r.returncode == 0, r.stderr
    a, b = (json.loads((out / d / "summary.json").read_text()) for d in ("m-1", "m-2"))
    assert a["mission"] == b["mission"] == "paper-cvt" and a["P_max"] != b["P_max"]
    md = (out / "comparison.md").read_text()
    for label, s in (("m-1", a), ("m-2", b)):
        assert f"| {label} | cvt | {s['P_max']:.4f} |" in md
    assert "| paper-consensus | consensus |" in md and (out / "paper-consensus" / "summary.json").is_file()


def test_run_dirs_are_distinct_whatever_the_names():
    from ground_station.compare import run_dirs

    assert run_dirs(["x/a.toml", "y/b.toml"], ["p", "q"]) == ["p", "q"]
    assert run_dirs(["x/a.toml", "y/b.toml", "z.toml"], ["p", "p", "q"]) == ["a", "b", "q"]
    assert run_dirs(["x/a.toml", "x/a.toml"], ["p", "p"]) == ["a-1", "a-2"]
    # a numbered folder meeting another mission's name: all numbered
    got = run_dirs(["x/a.toml", "x/a.toml", "a-1.toml"], ["p", "p", "a-1"])
    assert len(set(got)) == 3


@pytest.mark.parametrize("command", [["sim", "config/paper/cvt.toml"], ["compare", "config/paper/cvt.toml"],
                                     ["run", "config/paper/cvt.toml"], ["keys", "config/paper/cvt.toml"],
                                     ["sweep", "config/paper/cvt.toml", "--param", "control.k_p=1:2:2"],
                                     ["report", "."]])
def test_an_empty_out_is_refused_not_the_current_directory(tmp_path, command):
    """`--out ""` (an unset shell variable) was the current directory: a run, or a key bundle
    with its private keys, was written wherever the command started (and `keys` made it 0700)."""
    r = subprocess.run([PY, "-m", "ground_station", *command, "--out", ""], capture_output=True, text=True,
                       cwd=tmp_path, timeout=60, env={**__import__("os").environ, "PYTHONPATH": str(REPO)})
    assert r.returncode == 2 and "argument --out: expected a path, got an empty string" in r.stderr, r.stderr
    assert list(tmp_path.iterdir()) == []


def test_sim_keeps_the_mission_it_flew_and_where_its_config_is(tmp_path):
    """`sim --set` flew a mission its summary's config did not describe (report and replay
    showed vehicles that never flew), and a relative config path did not resolve from elsewhere."""
    out = tmp_path / "out"
    r = run("ground_station", "sim", "config/paper/cvt.toml", "--out", str(out), "--quiet", "--set",
            "run.duration_s=1.0", "--set", "vehicles=[{id = 7, start_east_m = 0.2, start_north_m = 0.2}]")
    assert r.returncode == 0, r.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["config"] == str(REPO / "config/paper/cvt.toml")
    flown = load_mission(out / "mission.toml")
    assert flown.vehicle_ids == [7] == s["vehicle_ids"] and flown.run.duration_s == 1.0
    assert flown == load_mission(REPO / "config/paper/cvt.toml", ["run.duration_s=1.0",
                                 "vehicles=[{id = 7, start_east_m = 0.2, start_north_m = 0.2}]"])


def test_a_bad_config_leaves_no_output_directory(tmp_path):
    r = run("ground_station", "sim", "config/paper/cvt.toml", "--out", str(tmp_path / "out"), "--quiet",
            "--set", "plume.k=-1")
    assert r.returncode == 2 and "plume.k" in r.stderr and not (tmp_path / "out").exists()


@pytest.mark.parametrize("after_s", [0.15, 0.3, 0.6])
def test_ctrl_c_at_any_moment_of_a_sim_is_one_line(tmp_path, after_s):
    """Ctrl-C in the first few tenths of a second (the imports, before main() installs its
    handlers) printed a KeyboardInterrupt traceback."""
    proc = subprocess.Popen([PY, "-m", "ground_station", "sim", "config/paper/cvt.toml", "--out", str(tmp_path / "o"),
                             "--quiet"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(after_s)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    if proc.returncode == 0:  # (a fast machine finished first: nothing to see)
        return
    assert proc.returncode == 130 and "Traceback" not in err and err.strip().splitlines()[-1] == "interrupted", err


def test_a_router_says_when_its_upstream_is_not_reached_and_when_it_is(tmp_path):
    """`router --connect` to an upstream that is not there ran on in silence (Zenoh keeps trying):
    it now warns after 5 s, and says so once it links to the upstream router."""
    import queue
    import threading

    up_port, own_port = free_tcp_port(), free_tcp_port()
    proc = subprocess.Popen([PY, "-m", "ground_station", "router", "--listen", f"tcp/127.0.0.1:{own_port}",
                             "--connect", f"tcp/127.0.0.1:{up_port}"], cwd=REPO, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x.rstrip()) for x in proc.stdout], daemon=True).start()

    def next_matching(word: str, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        while True:
            line = lines.get(timeout=max(0.01, deadline - time.monotonic()))
            if word in line:
                return line

    try:
        warn = next_matching("not reached", 30)
        assert warn == (f"router: warning: upstream tcp/127.0.0.1:{up_port} not reached after 5 s; "
                        "Zenoh keeps trying")
        with Router([f"tcp/127.0.0.1:{up_port}"]) as upstream:
            linked = next_matching("linked to router", 30)
            assert linked == f"router: linked to router {upstream.zid} (upstream: tcp/127.0.0.1:{up_port})"
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(20)


def test_a_routers_bad_acl_file_is_named(tmp_path):
    bad = tmp_path / "acl.json"
    bad.write_text("not json")
    for path, why in ((bad, "invalid JSON: Expecting value: line 1 column 1 (char 0)"),
                      (tmp_path / "none.json", "No such file or directory")):
        r = run("ground_station", "router", "--listen", f"tcp/127.0.0.1:{free_tcp_port()}", "--acl", str(path),
                timeout=60)
        assert r.returncode == 2 and r.stderr.strip() == f"error: --acl {path}: {why}", r.stderr


@pytest.mark.parametrize("args,text", [
    (["--dashboard-port", "70000"], "argument --dashboard-port: expected a port number 0..65535, got 70000"),
    (["--external", ""], "--external: vehicle ids: expected a list like 1-16 or 1,3,5-8, got ''"),
])
def test_run_options_are_checked_before_anything_starts(tmp_path, args, text):
    """`--dashboard-port 70000` was a traceback after the whole start-up, with a partial --out;
    `--external ""` ran as if no vehicle were external."""
    out = tmp_path / "out"
    r = run("ground_station", "run", "config/paper/consensus.toml", "--auto-ports", "--quiet", *args, "--out",
            str(out), timeout=60)
    assert r.returncode == 2 and text in r.stderr.strip().splitlines()[-1] and "Traceback" not in r.stderr, r.stderr
    assert not out.exists()


def test_run_with_external_vehicles_says_what_it_waits_for_and_where(tmp_path):
    """With --auto-ports the router's port is new every run and was printed nowhere: the
    external hosts could not be pointed at it without reading mission.toml."""
    out = tmp_path / "out"
    p = subprocess.Popen([PY, "-m", "ground_station", "run", "config/paper/consensus.toml", "--auto-ports", "--quiet",
                          "--external", "3-4", "--out", str(out)], cwd=REPO, text=True, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE)
    try:
        line = p.stderr.readline().strip()
        router = load_mission(out / "mission.toml").run.router_listen
        assert line == ("waiting up to 120 s for the external vehicles 3-4 of mission 'paper-consensus': their "
                        f"agents and mock autopilots connect to the router at {', '.join(router)}")
        assert router[0].startswith("tcp/127.0.0.1:")
    finally:
        p.send_signal(signal.SIGINT)
        p.communicate(timeout=60)


@pytest.mark.parametrize("command", ["sim", "run"])
def test_an_earlier_runs_files_do_not_mix_with_a_new_ones(tmp_path, command):
    """A run into the directory of an earlier, larger one kept that one's logs and tlogs beside
    its own (`logs/host2.log`, the tlogs of vehicles it lacked), and report/replay read them; a
    `sim` there kept the earlier `run`'s traffic log and tlogs, and a stale report.html."""
    out = tmp_path / "out"
    for rel in ("logs/host2.log", "tlogs/uav9.tlog", "tlogs/mock/vehicle9.tlog", "report.html", "zenoh_traffic.csv",
                "ticks.bin"):
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        (out / rel).write_text("from an earlier run")
    extra = ["--auto-ports"] if command == "run" else []
    r = run("ground_station", command, "config/paper/consensus.toml", *extra, "--out", str(out), "--quiet",
            "--set", "run.duration_s=1.0")
    assert r.returncode == 0, r.stderr
    assert f"note: {out} held an earlier run's logs/, tlogs/, " in r.stderr
    for rel in ("logs/host2.log", "tlogs/uav9.tlog", "tlogs/mock/vehicle9.tlog", "report.html"):
        assert not (out / rel).exists(), rel
    if command == "sim":
        assert not any((out / x).exists() for x in ("logs", "tlogs", "zenoh_traffic.csv", "ticks.bin"))
    else:  # its own, new
        assert (out / "tlogs" / "uav1.tlog").stat().st_size > 0
        assert "ClockTick" in (out / "zenoh_traffic.csv").read_text()


def _refused_before_anything(bundle: Path, out: Path, want: str) -> None:
    """`run --security bundle` of the consensus case: exit 2, one line with ``want``, no ``out``."""
    r = run("ground_station", "run", "config/paper/consensus.toml", "--auto-ports", "--quiet", "--security",
            str(bundle), "--out", str(out), timeout=60)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and want in lines[0], r.stderr
    assert not out.exists()


def test_a_run_with_a_bundle_that_does_not_fit_its_mission_leaves_nothing(tmp_path):
    """A bundle made for another mission, or for fewer vehicles: one line and exit 2, as before,
    but no `--out` (it left an empty tlogs/ behind); the missing identity is found before any
    agent starts."""
    two = tmp_path / "two.toml"
    two.write_text(f'extends = "{REPO / "config/paper/consensus.toml"}"\n'
                   + "".join(f"[[vehicles]]\nid = {v}\nstart_east_m = 0.{v + 1}\nstart_north_m = 0.2\n" for v in (1, 2)))
    for cfg, bundle, want in ((REPO / "config/paper/cvt.toml", "kc", "is for 'paper-cvt', got 'paper-consensus'"),
                              (two, "k2", "identity 'uav-3': not in the bundle")):
        assert run("ground_station", "keys", str(cfg), "--out", str(tmp_path / bundle), timeout=60).returncode == 0
        _refused_before_anything(tmp_path / bundle, tmp_path / f"out-{bundle}", want)


def test_a_run_with_a_certificate_of_another_bundle_names_it(tmp_path):
    """An identity's pair copied from another bundle (another CA) failed only when the agents'
    sessions were refused ("Unable to connect"), naming no file; a key that is not the
    certificate's, the same. Both are found, and named, before anything starts."""
    import shutil

    for b in ("a", "b", "c"):
        assert run("ground_station", "keys", "config/paper/consensus.toml", "--out", str(tmp_path / b),
                   timeout=60).returncode == 0
    for name in ("uav-2.pem", "uav-2.key"):
        shutil.copy(tmp_path / "b" / name, tmp_path / "a" / name)
    shutil.copy(tmp_path / "b" / "uav-3.key", tmp_path / "c" / "uav-3.key")
    for bundle, want in (("a", f"{tmp_path / 'a' / 'uav-2.pem'}: not signed by this bundle's CA"),
                         ("c", f"{tmp_path / 'c' / 'uav-3.key'}: not the private key of")):
        _refused_before_anything(tmp_path / bundle, tmp_path / f"out-{bundle}", want)
