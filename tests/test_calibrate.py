"""Calibration: identifiability on numbers made by `sim` itself, the reports, the configs, and
what the paper's tables pin down."""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ground_station import paper_targets as pt
from ground_station.cli import main
from ground_station.outputs import from_sim_result
from ground_station.simulate import simulate
from sprayswarm.config import load_mission

from .sweep_helpers import tiny_config

REPO_CONFIG = Path(__file__).resolve().parent.parent / "config" / "paper"
TRUE = {"control.k_p": 1.7, "spray.k_pr": 0.12}


@pytest.mark.timeout(900)  # seconds of CPU, but minutes of wall time on a loaded 2-core machine
def test_calibrate_recovers_known_parameters_from_sim_numbers(tmp_path, capsys):
    """Identifiability: numbers made by sim with known parameters are fitted back to them."""
    cfgs = [tiny_config(tmp_path, "cvt", duration_s=2.0), tiny_config(tmp_path, "cvt_spray_limit", duration_s=2.0)]
    held = tiny_config(tmp_path, "consensus", duration_s=2.0, algorithm="consensus")
    targets = {}
    for c in cfgs + [held]:
        made = [f"{k}={v}" for k, v in TRUE.items()] + [f"control.k_c={TRUE['control.k_p']}"]
        s = from_sim_result(simulate(load_mission(c, made))).summary
        targets[s["mission"]] = {"P_max": s["P_max"], "t_max": s["t_max"], "P_final": s["P_final"], "S": s["spray_total"]}
    tfile = tmp_path / "targets.json"
    tfile.write_text(json.dumps(targets))
    out = tmp_path / "cal"
    rc = main(["calibrate", *map(str, cfgs), "--predict", str(held), "--target", str(tfile),
               "--fit", "P_final,P_max,t_max,S", "--param", "control.k_p=0.5:3", "--param", "spray.k_pr=log:0.03:0.5",
               "--tie", "control.k_c=control.k_p", "--coarse", "plume.substeps=2", "--popsize", "6", "--maxiter", "12", "--local-maxfev", "40",
               "--workers", "1", "--quiet", "--out", str(out)])
    assert rc == 0
    meta = json.loads((out / "calibration.json").read_text())
    for k, v in TRUE.items():
        assert meta["point"][k] == pytest.approx(v, rel=0.03), meta["point"]
    assert meta["refine"]["cost_full"] < 1e-3
    assert meta["rms_held_out"] < 0.03  # the held-out row, made with the same parameters, is predicted
    # the reports: every number of every row, and each parameter ×0.8 / ×1.2 on every row
    resid = list(csv.DictReader((out / "residuals.csv").open()))
    assert len(resid) == 3 * 7 and {r["role"] for r in resid} == {"fit", "held-out"}
    sens = list(csv.DictReader((out / "sensitivity.csv").open()))
    assert len(sens) == 2 * 2 * 3 * 7
    kpr_up = [float(r["rel_change"]) for r in sens if r["param"] == "spray.k_pr" and r["factor"] == "1.2"
              and r["field"] == "P_final"]
    assert all(v < 0 for v in kpr_up)  # more spray gain leaves less pollutant
    # the calibrated configs load, extend their originals, and reproduce the fitted numbers
    for c in cfgs + [held]:
        p = out / "configs" / c.name
        m = load_mission(p)
        assert m.name.endswith("-calibrated") and m.control.k_c == m.control.k_p
        assert m.spray.k_pr == meta["point"]["spray.k_pr"]
    s = from_sim_result(simulate(load_mission(out / "configs" / cfgs[0].name))).summary
    assert s["P_final"] == pytest.approx(meta["summaries"]["paper-cvt"]["P_final"], rel=1e-12)
    assert "Residuals" in (out / "calibration.md").read_text()
    # every point evaluated, with its stage, grid and cost: the refinement's best is the fit's
    ev = list(csv.DictReader((out / "evaluations.csv").open()))
    assert {r["stage"] for r in ev} == {"search", "refine"}
    assert all(r["grid"] == ("coarse" if r["stage"] == "search" else "full") for r in ev)
    assert min(float(r["cost"]) for r in ev if r["stage"] == "refine") == pytest.approx(meta["refine"]["cost_full"])
    assert sum(r["stage"] == "search" for r in ev) == meta["search"]["evaluations"]


def test_calibrate_rejects_a_config_without_a_paper_row(tmp_path, capsys):
    cfg = tmp_path / "other.toml"
    cfg.write_text(f'extends = "{tiny_config(tmp_path)}"\nname = "not-in-the-paper"\n')
    assert main(["calibrate", str(cfg), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "not-in-the-paper" in err and "no row" in err and len(err.strip().splitlines()) == 1


QUICK = ["--target", "paper", "--fit", "P_max", "--param", "control.k_p=0.5:2", "--tie", "none", "--popsize", "1",
         "--maxiter", "1", "--local-maxfev", "1", "--no-sensitivity", "--quiet"]


def test_calibrate_refuses_to_write_a_calibrated_config_over_one_it_reads(tmp_path, capsys):
    """`--configs-out` at the configs' own folder replaced cvt.toml by a file that extends
    itself, and the original was lost; two configs of one file name from two folders wrote one
    file. Both are refused before anything runs, and the inputs are untouched."""
    import shutil

    for d in ("a", "b"):
        shutil.copytree(REPO_CONFIG, tmp_path / d)
    before = (tmp_path / "a" / "cvt.toml").read_bytes()
    assert main(["calibrate", str(tmp_path / "a" / "cvt.toml"), *QUICK, "--configs-out", str(tmp_path / "a"),
                 "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{tmp_path / 'a' / 'cvt.toml'} would overwrite" in err[0] and "own file" in err[0]
    assert (tmp_path / "a" / "cvt.toml").read_bytes() == before and not (tmp_path / "o").exists()
    # nor the file a config extends (config/paper_calibrated/cvt.toml extends config/paper/cvt.toml)
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "cvt.toml").write_text('extends = "../a/cvt.toml"\n[control]\nk_a = 0.02\n')
    assert main(["calibrate", str(tmp_path / "c" / "cvt.toml"), *QUICK, "--configs-out", str(tmp_path / "a"),
                 "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "would overwrite" in err[0] and "base" in err[0]
    assert (tmp_path / "a" / "cvt.toml").read_bytes() == before
    assert main(["calibrate", str(tmp_path / "a" / "cvt.toml"), str(tmp_path / "b" / "cvt.toml"), *QUICK,
                 "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "would both be written to" in err[0] and not (tmp_path / "o").exists()


def test_configs_out_holds_the_whole_record_beside_the_configs(tmp_path):
    """`--configs-out` wrote the configs, calibration.json and calibration.md there, but the
    residual, sensitivity and history tables only to --out: the ones committed beside the
    configs were left from an older fit. Now the folder holds the same record as --out."""
    import shutil

    shutil.copytree(REPO_CONFIG, tmp_path / "paper")
    beside, out = tmp_path / "calibrated", tmp_path / "o"
    beside.mkdir()
    for name in ("residuals.csv", "sensitivity.csv", "history.csv"):
        (beside / name).write_text("stale\n")
    assert main(["calibrate", str(tmp_path / "paper" / "cvt.toml"), *QUICK, "--configs-out", str(beside),
                 "--out", str(out)]) == 0
    for name in ("calibration.json", "calibration.md", "residuals.csv", "sensitivity.csv", "history.csv"):
        assert (beside / name).read_bytes() == (out / name).read_bytes(), name
    assert "stale" not in (beside / "residuals.csv").read_text() and (beside / "cvt.toml").exists()


@pytest.mark.parametrize("args,msg", [
    (["--popsize", "0"], "--popsize: expected a count >= 1, got 0"),
    (["--maxiter", "0"], "--maxiter: expected a count >= 1, got 0"),
    (["--search-budget-s", "nan"], "--search-budget-s: expected seconds > 0, got nan"),
    (["--search-budget-s", "-1"], "--search-budget-s: expected seconds > 0, got -1"),
    (["--workers", "0"], "--workers: expected a pool size >= 1, got 0"),
    # the fit sets a fitted field in every mission: a --set of it was silently ignored
    (["--set", "control.k_p=3"], "--set control.k_p=3: control.k_p is fitted (--param)"),
])
def test_calibrate_bad_options_are_one_line(tmp_path, capsys, args, msg):
    assert main(["calibrate", str(tiny_config(tmp_path)), *QUICK, *args, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and msg in err[0], err
    assert not (tmp_path / "o").exists()


def test_calibrate_rejects_unknown_fields(tmp_path, capsys):
    assert main(["calibrate", str(tiny_config(tmp_path)), "--fit", "P_max,Q", "--out", str(tmp_path / "o")]) == 2
    assert "unknown field 'Q'" in capsys.readouterr().err


def test_final_time_from_the_ledger():
    """A row made from a known final time gives that time back, and the paper's rows agree on one."""
    T = 5.4
    row = pt.PaperRow("x", 10.0, 1.0, 2.0, (4.0, 4.0, 4.0, 20 - 2.0 - 12.0 - 20 * math.exp(-T)))
    t, lo, hi = pt.final_time_bounds(row)
    assert t == pytest.approx(T, abs=1e-12) and lo < T < hi
    assert pt.final_time_bounds(row, waste=0.01)[0] < T  # waste means an earlier end
    ft = pt.implied_final_time()
    assert 5.25 < ft["lo"] < ft["hi"] < 5.6 and ft["T_s"] == pytest.approx(5.4)
    for r in pt.paper_rows().values():  # ten seconds is ruled out by every row: it would need negative waste
        assert pt.final_time_bounds(r)[2] < 10
    cvt = pt.paper_rows()["paper-cvt"]
    assert pt.neutralized_by_peak(cvt) == pytest.approx(20 * (1 - math.exp(-1.798)) - 12.9186)
    assert pt.spray_rate_at_peak(cvt) == pytest.approx(20 * math.exp(-1.798))


def test_constant_spray_ratio_recovers_c_from_an_integrated_peak():
    """Analytic peak of dP/dt = 20e^{−t} − cP against a numerical integration, and c recovered
    from either t_max or P_max of that run; the paper's unlimited rows give c ≈ 0.23–0.29 /s."""
    from scipy.integrate import solve_ivp

    for c in (0.3, 1.0, 2.5):
        t = np.linspace(0, 8, 80001)
        sol = solve_ivp(lambda t, p: 20 * np.exp(-t) - c * p, (0, 8), [0.0], t_eval=t, rtol=1e-11, atol=1e-12)
        i = int(np.argmax(sol.y[0]))
        t_max, P_max = pt.ratio_peak(c)
        assert t_max == pytest.approx(t[i], abs=2e-4) and P_max == pytest.approx(sol.y[0, i], rel=1e-8)
        assert pt.ratio_from_t_max(t[i]) == pytest.approx(c, rel=1e-3)
        assert pt.ratio_from_P_max(sol.y[0, i]) == pytest.approx(c, rel=1e-6)
    assert math.isnan(pt.ratio_from_P_max(25.0))  # more than the source ever releases
    for k in ("paper-cvt", "paper-consensus"):
        r = pt.paper_rows()[k]
        assert 0.22 < pt.ratio_from_P_max(r.P_max) < pt.ratio_from_t_max(r.t_max) < 0.3
    with pytest.raises(ValueError, match="c > 0"):
        pt.ratio_peak(0.0)


def test_claims_verdicts():
    def s(pf, cv, approach):
        return {"P_final": pf, "spray_balance_cv": cv, "source_approach_time_s": dict(zip("1234", approach))}
    rows = {"paper-cvt": s(2.0, 1.0, [3, None, 0.5, 3]), "paper-consensus": s(1.5, 0.8, [2, 4, 0.5, 2]),
            "paper-cvt-spray-limit": s(4.7, 0.6, [3, 5, 0.5, 3]), "paper-consensus-spray-limit": s(4.0, 0.5, [2, 4, 0.5, 2])}
    v = [c["holds"] for c in pt.claims(rows)]
    assert v == [True, False, True, True]  # 15 % less is not "much less"
    rows["paper-consensus-spray-limit"]["P_final"] = 2.9
    assert pt.claims(rows)[1]["holds"] is True
    assert all(c["holds"] is None for c in pt.claims({"paper-cvt": rows["paper-cvt"]}))


def test_committed_calibrated_configs_reproduce_their_calibration():
    """config/paper_calibrated/ is what a real calibration wrote: each config loads, extends its
    config/paper original, runs to the final time the tables imply, and reproduces the numbers
    recorded in calibration.json bit for bit (the demo shows these without recalibrating), in a
    new process that takes the numpy SIMD targets and BLAS kernels the calibration ran on
    (``sprayswarm.numerics``: an AVX-512 machine must switch AVX-512 off to get an AVX2 run's
    bits); where this machine cannot take them, to 1e-9."""
    from ground_station.calibrate import CALIBRATED_CONFIGS, CALIBRATED_DIR
    from sprayswarm.numerics import mismatch, reproduce_env

    meta = json.loads((CALIBRATED_DIR / "calibration.json").read_text())
    assert sorted(meta["fit"]) == ["config/paper/cvt.toml", "config/paper/cvt_spray_limit.toml"]
    for p in CALIBRATED_CONFIGS:
        m = load_mission(p)
        assert m.run.duration_s == pytest.approx(pt.implied_final_time()["T_s"])
        assert m.control.k_c == m.control.k_p
        assert p.read_text().splitlines()[0].startswith("# Calibrated by: python -m ground_station calibrate")
    why = mismatch(meta["numerics"])  # None: this machine can take the calibration's code paths
    code = ("import json, sys\n"
            "from ground_station.outputs import from_sim_result\n"
            "from ground_station.simulate import simulate\n"
            "from sprayswarm.config import load_mission\n"
            "from sprayswarm.numerics import numeric_platform\n"
            "out = {p: from_sim_result(simulate(load_mission(p))).summary for p in sys.argv[1:]}\n"
            "print(json.dumps({'numerics': numeric_platform(), 'summaries': out}))\n")
    env = {**os.environ, **({} if why else reproduce_env(meta["numerics"]))}
    r = subprocess.run([sys.executable, "-c", code, *map(str, CALIBRATED_CONFIGS)], env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)
    for p in CALIBRATED_CONFIGS:
        s = got["summaries"][str(p)]
        ref = meta["summaries"][pt.row_key(s["mission"])]
        mine = [s["P_final"], s["P_max"], s["t_max"], *s["spray_total"]]
        theirs = [ref["P_final"], ref["P_max"], ref["t_max"], *(ref[f"S{i}"] for i in range(1, 5))]
        if why:  # other numerics: the same numbers to roundoff (the sensors' roundoff floor, README)
            assert mine == pytest.approx(theirs, rel=1e-9), (p.name, why)
        else:
            assert got["numerics"]["numpy_simd"] == meta["numerics"]["numpy_simd"]
            assert mine == theirs, p.name


def test_the_paper_constraints_table_has_every_row_and_the_final_time_range():
    """calibrate's report against the paper opens with what the tables pin down (README
    'Paper fidelity'): each row's ledger residual and the final time it implies."""
    md = pt.constraints_markdown()
    rows = pt.paper_rows()
    ft = pt.implied_final_time(rows)
    body = [ln for ln in md.splitlines() if ln.startswith("| ") and not ln.startswith("| row")]
    assert len(body) == len(rows) == 4
    for (name, r), line in zip(rows.items(), body):
        assert line.startswith(f"| {name} | {r.S_sum:.2f} | {r.residual:.4f} |")
    assert f"T = {ft['T_s']:.1f} s" in md and 5.2 < ft["T_s"] < 5.6


@pytest.mark.timeout(300)
def test_an_interrupted_calibration_keeps_what_it_evaluated_and_its_best_point(tmp_path):
    """Ctrl-C during the search: the evaluations made so far are on disk (written one by one),
    calibration.json says it was interrupted and holds the best point of the stage reached,
    and no calibrated config is written (an unfinished fit is not a calibration)."""
    import time

    from .helpers import child, interrupt

    cfgs = [tiny_config(tmp_path, "cvt", duration_s=4.0), tiny_config(tmp_path, "cvt_spray_limit", duration_s=4.0)]
    out = tmp_path / "cal"
    log = out / "evaluations.csv"
    with child([sys.executable, "-m", "ground_station", "calibrate", *map(str, cfgs), "--target", "paper",
                "--fit", "P_final,P_max", "--param", "control.k_p=0.5:3", "--param", "spray.k_pr=log:0.03:0.5",
                "--popsize", "6", "--maxiter", "50", "--workers", "2", "--quiet", "--out", str(out)],
               cwd=Path(__file__).resolve().parent.parent, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
               text=True) as proc:
        deadline = time.monotonic() + 200
        while time.monotonic() < deadline and proc.poll() is None:  # the first population is in
            if log.exists() and len(log.read_text().splitlines()) >= 1 + 12:
                break
            time.sleep(0.1)
        assert proc.poll() is None, proc.communicate()[1]
        err = interrupt(proc)
    assert proc.returncode == 130, err
    assert err.strip().splitlines()[-1] == "interrupted" and "Traceback" not in err, err
    assert "calibrate: interrupted in the search after" in err, err
    ev = list(csv.DictReader(log.open()))
    assert len(ev) >= 12 and {r["stage"] for r in ev} == {"search"}
    meta = json.loads((out / "calibration.json").read_text())
    assert meta["interrupted"] is True and meta["stage"] == "search" and meta["evaluations"] >= len(ev)
    best = min(ev, key=lambda r: float(r["cost"]))
    assert meta["best_so_far"]["cost"] == pytest.approx(float(best["cost"]))
    assert meta["best_so_far"]["point"] == {k: pytest.approx(float(best[k])) for k in ("control.k_p", "spray.k_pr")}
    assert (out / "history.csv").exists() and not (out / "configs").exists()
