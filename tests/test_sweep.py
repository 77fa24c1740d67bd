"""Sweeps: the design, the one task, the table and the command, on a local pool."""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ground_station.cli import main
from ground_station.sweep import SweepError, design, flatten_summary, parse_param, read_table, run_sweep

from .helpers import child, interrupt, wait_until
from .sweep_helpers import REPO, same_rows, tiny_config


def test_param_forms():
    a = parse_param("control.k_p=0.5:4:8")
    assert np.allclose(a.grid(), np.linspace(0.5, 4, 8)) and not a.log
    b = parse_param("spray.k_pr=log:0.01:1:3")
    assert np.allclose(b.grid(), [0.01, 0.1, 1.0]) and b.log
    c = parse_param("control.r_s=0.3,0.2,0.25")
    assert c.grid().tolist() == [0.3, 0.2, 0.25]
    d = parse_param("control.k_p=0.5:4", need_count=False)
    assert d.n is None and d.from_unit(1.0) == 4.0


@pytest.mark.parametrize("bad", ["k_p=1:2:3", "control.k_p", "control.k_p=2:1:3", "control.k_p=1:2",
                                 "spray.k_pr=log:0:1:3", "control.k_p=a:b:3", "control.k_p=1:2:0"])
def test_bad_param_specs_are_one_line_errors(bad):
    with pytest.raises(SweepError) as e:
        parse_param(bad)
    assert "\n" not in str(e.value) and bad.split("=")[0] in str(e.value)


def test_grid_is_the_product_first_parameter_slowest():
    specs = [parse_param("a.x=0:1:2"), parse_param("b.y=1,2,3")]
    pts = design(specs, "grid")
    assert [(p["a.x"], p["b.y"]) for p in pts] == [(0, 1), (0, 2), (0, 3), (1, 1), (1, 2), (1, 3)]


@settings(max_examples=30, deadline=None)
@given(n=st.integers(1, 40), seed=st.integers(0, 2**31), d=st.integers(1, 4))
def test_latin_hypercube_fills_every_stratum_once(n, seed, d):
    specs = [parse_param(f"s.p{i}=0:1", need_count=False) for i in range(d)]
    pts = design(specs, "lhs", n, seed)
    for i in range(d):
        strata = sorted(int(math.floor(p[f"s.p{i}"] * n)) for p in pts)
        assert strata == list(range(n))
    assert design(specs, "lhs", n, seed) == pts  # seeded: repeatable


def test_log_sample_stays_in_bounds_and_is_log_uniform():
    s = parse_param("spray.k_pr=log:0.01:1", need_count=False)
    v = np.array([p["spray.k_pr"] for p in design([s], "random", 4000, 1)])
    assert v.min() >= 0.01 and v.max() <= 1.0
    assert abs(np.mean(v < 0.1) - 0.5) < 0.03  # half the points below the geometric middle


def test_flatten_summary():
    row = flatten_summary({"P_max": 1, "spray_total": [1.0, 2.0], "spray_wasted": [0.5, 0.25],
                           "arrival_time_s": {"1": 0.3, "2": None}, "mission": "m", "vehicle_ids": [1, 2]})
    assert row["S1"] == 1.0 and row["S2"] == 2.0 and row["W2"] == 0.25 and row["wasted_total"] == 0.75
    assert row["arrival_1"] == 0.3 and math.isnan(row["arrival_2"]) and row["mission"] == "m"
    assert "vehicle_ids" not in row


def test_sweep_table_obeys_the_mass_ledger_and_the_pool_equals_one_process(tmp_path):
    cfg = tiny_config(tmp_path)
    specs = [parse_param("control.k_p=0.5:3:2"), parse_param("spray.k_pr=log:0.03:0.3:3")]
    one = run_sweep(cfg, specs, [0, 1], tmp_path / "one", workers=1, quiet=True, figures=False)
    pool = run_sweep(cfg, specs, [0, 1], tmp_path / "pool", workers=2, quiet=True)
    assert len(one) == 12 and same_rows(one, pool)
    for r in one:
        # P(T) = injected − neutralized, and 20 − ΣS − P(T) = 20·e^{−T} − W (the ledger the paper's
        # final time is read from)
        n_sum = sum(r[f"N{i}"] for i in range(1, 5))
        assert r["P_final"] == pytest.approx(r["injected"] - n_sum, rel=1e-10, abs=1e-10)
        assert 20 - r["spray_sum"] - r["P_final"] == pytest.approx(20 * math.exp(-r["t_final"]) - r["wasted_total"], abs=1e-9)
    # more spray gain, less pollutant left (at each k_p and seed)
    for kp in (0.5, 3.0):
        pf = [r["P_final"] for r in one if r["control.k_p"] == kp and r["seed"] == 0]
        assert pf == sorted(pf, reverse=True)
    assert same_rows(read_table(tmp_path / "pool" / "sweep.csv"), pool)
    pa = pytest.importorskip("pyarrow.parquet")
    t = pa.read_table(tmp_path / "pool" / "sweep.parquet").to_pylist()
    assert same_rows([{k: v for k, v in r.items()} for r in t], pool)
    assert sorted(p.name for p in (tmp_path / "pool" / "plots").iterdir()) == ["vs_control_k_p.png", "vs_spray_k_pr.png"]


@pytest.mark.timeout(900)  # seconds of CPU, but minutes of wall time on a loaded 2-core machine
def test_sweep_command(tmp_path):
    cfg = tiny_config(tmp_path, duration_s=1.0)
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "ground_station", "sweep", str(cfg), "--param", "control.k_p=0.5:4:2",
                        "--param", "spray.k_pr=log:0.01:1:2", "--seeds", "2", "--sample", "grid", "--workers", "1",
                        "--out", str(out)], cwd=REPO, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr
    rows = read_table(out / "sweep.csv")
    assert len(rows) == 8 and {r["seed"] for r in rows} == {0.0, 1.0}
    assert "8 missions" in r.stdout
    assert main(["sweep", str(cfg), "--param", "control.k_p=0.5:4", "--sample", "lhs", "--n", "3", "--workers", "1",
                 "--no-plots", "--quiet", "--out", str(out / "lhs")]) == 0
    assert len(read_table(out / "lhs" / "sweep.csv")) == 3


@pytest.mark.parametrize("args,msg", [
    (["--param", "control.k_p=-1:1:3"], "control.k_p"),  # fails the config schema, before any run
    (["--param", "control.k_p=1:2"], "lo:hi:N"),
    (["--param", "control.k_p=1:2:2", "--scheduler", "tcp://127.0.0.1:9", "--connect-timeout-s", "1"],
     "cannot connect"),
    (["--param", "control.k_p=1:2:2", "--scheduler", "tcp://127.0.0.1:9", "--connect-timeout-s", "0"],
     "--connect-timeout-s"),
    # a second --param of one field silently replaced the first
    (["--param", "control.k_p=1:2:2", "--param", "control.k_p=1:3:2"], "--param control.k_p: given 2 times"),
    (["--param", "control.k_p=1:2:2", "--workers", "-1"], "--workers: expected a pool size >= 1, got -1"),
    # a swept field's error names --param, not --set
    (["--param", "vehicles.0.start_east_m=0.1:0.2:2"], "--param vehicles.0.start_east_m=0.1: vehicles is an array"),
])
def test_sweep_bad_input_is_one_line(tmp_path, capsys, args, msg):
    cfg = tiny_config(tmp_path, duration_s=0.5)
    assert main(["sweep", str(cfg), *args, "--quiet", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert msg in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "o" / "sweep.csv").exists()


def test_a_killed_local_worker_loses_no_row(tmp_path):
    """A pool process killed mid-sweep breaks the pool; it is started again and only the
    unfinished missions run again, so the table equals the one-process table."""
    cfg = tiny_config(tmp_path)
    specs = [parse_param("control.k_p=0.5:3:3"), parse_param("spray.k_pr=log:0.03:0.3:3")]
    one = run_sweep(cfg, specs, [0], tmp_path / "one", workers=1, quiet=True, figures=False)
    killed = []

    def kill_one(row):
        if not killed:
            kids = mp.active_children()
            assert kids
            os.kill(kids[0].pid, signal.SIGKILL)
            killed.append(kids[0].pid)

    pool = run_sweep(cfg, specs, [0], tmp_path / "pool", workers=2, quiet=True, figures=False, on_row=kill_one)
    assert killed and same_rows(pool, one)
    meta = json.loads((tmp_path / "pool" / "sweep.json").read_text())
    assert meta["retried"] >= 1 and meta["failed"] == 0


def test_an_interrupted_sweep_keeps_the_missions_it_finished(tmp_path, monkeypatch):
    """Ctrl-C during a pool sweep (here raised in the main thread when the second row comes in,
    as the signal handler would): the rows done are written, sweep.json says it was
    interrupted, and the pool's workers are stopped, not left running."""
    cfg = tiny_config(tmp_path, duration_s=1.0)
    specs = [parse_param("control.k_p=0.5:4:8")]
    from ground_station.executors import LocalExecutor

    pools = []  # the sweep's own pool (an xdist worker may have other children of its own)
    new_pool = LocalExecutor._new_pool
    monkeypatch.setattr(LocalExecutor, "_new_pool", lambda self: pools.append(new_pool(self)) or pools[-1])
    seen = []
    ours = []

    def interrupt(row):
        seen.append(row)
        if len(seen) == 2:
            ours.extend(pools[-1]._processes.values())
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sweep(cfg, specs, [0], tmp_path / "o", workers=2, quiet=True, figures=False, on_row=interrupt)
    rows = read_table(tmp_path / "o" / "sweep.csv")
    assert sorted(r["run"] for r in rows) == sorted(r["run"] for r in seen)
    meta = json.loads((tmp_path / "o" / "sweep.json").read_text())
    assert meta["interrupted"] is True and meta["completed"] == 2 and meta["n"] == 8
    assert len(ours) == 2, ours
    # (by pid, not Process.is_alive: the pool's manager thread reaps the killed workers, and a
    # Process whose pid another thread reaped reads as alive for ever)
    deadline = time.monotonic() + 10
    while [p for p in ours if _alive(p.pid)] and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not [p for p in ours if _alive(p.pid)]


def _children(pid: int) -> list[int]:
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                stat = open(f"/proc/{d}/stat").read()
            except OSError:
                continue
            if int(stat[stat.rindex(")") + 2:].split()[1]) == pid:
                out.append(int(d))
    return out


def _alive(pid: int) -> bool:
    """The process exists and is not a zombie (dead, waiting to be reaped)."""
    try:
        stat = open(f"/proc/{pid}/stat").read()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2] != "Z"


@pytest.mark.parametrize("command", ["sweep", "calibrate"])
def test_an_interrupted_pool_run_ends_with_interrupted_and_nothing_of_its_pool(tmp_path, command):
    """Ctrl-C while the pool works: `calibrate` printed the resource tracker's "There appear to
    be 5 leaked semaphore objects" warning after `interrupted` (the killed pool's queues were
    never closed before the exit, os._exit)."""
    cfg = tiny_config(tmp_path, duration_s=40.0)
    args = {"sweep": ["sweep", str(cfg), "--param", "control.k_p=0.5:4:8"],
            "calibrate": ["calibrate", str(REPO / "config/paper/cvt.toml"), "--target", "paper", "--fit", "P_final"]}
    with child([sys.executable, "-m", "ground_station", *args[command], "--workers", "2", "--quiet",
                "--out", str(tmp_path / "o")], cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
               text=True) as proc:
        assert wait_until(lambda: len(_children(proc.pid)) >= 3, timeout_s=60), "the pool never started"
        time.sleep(0.5)
        err = interrupt(proc)
    assert proc.returncode == 130, err
    assert err.strip().splitlines()[-1] == "interrupted" and "leaked" not in err and "Traceback" not in err, err


@pytest.mark.parametrize("how", ["two Ctrl-C", "SIGKILL"])
def test_a_sweep_killed_outright_leaves_no_pool_worker_behind(tmp_path, how):
    """Two Ctrl-C to the sweep's process group (the terminal's; the second kills the command at
    once), or SIGKILL of the command alone: its pool workers used to wait on their task pipe for
    ever (orphans of init) once it was gone. They now exit when their parent is gone."""
    cfg = tiny_config(tmp_path, duration_s=40.0)
    proc = subprocess.Popen([sys.executable, "-m", "ground_station", "sweep", str(cfg), "--param",
                             "control.k_p=0.5:4:8", "--workers", "2", "--quiet", "--out", str(tmp_path / "o")],
                            cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    try:
        workers: list[int] = []
        for _ in range(300):  # the pool's processes (the resource tracker and its two workers)
            workers = _children(proc.pid)
            if len(workers) >= 3:
                break
            time.sleep(0.1)
        assert len(workers) >= 3, "the pool never started"
        time.sleep(1.0)
        if how == "SIGKILL":
            os.kill(proc.pid, signal.SIGKILL)
        else:
            os.killpg(proc.pid, signal.SIGINT)
            time.sleep(0.05)
            os.killpg(proc.pid, signal.SIGINT)
        proc.wait(30)
        left = workers
        for _ in range(100):
            left = [w for w in workers if _alive(w)]
            if not left:
                break
            time.sleep(0.1)
        assert not left, f"pool processes {left} outlived the sweep"
    finally:
        for w in workers + [proc.pid]:
            try:
                os.kill(w, signal.SIGKILL)
            except ProcessLookupError:
                pass
        proc.wait(10)
        proc.stderr.close()
