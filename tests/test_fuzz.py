"""A short run of ``make fuzz`` (``python -m fuzz``): structured MAVLink 2 frames of every dialect
type to every mock and agent, and wire messages with random fields and wrong types on every
Zenoh key, during a live real-time mission. Every process keeps running and counts its drops."""

import re

import pytest

from fuzz.__main__ import fuzz


@pytest.mark.timeout(600)  # a real-time mission and 6,000 inputs: slow on a loaded machine
def test_every_process_survives_structured_fuzzing_and_counts_its_drops(tmp_path):
    report = fuzz(2000, seed=3, out=tmp_path)
    detail = {k: report.get(k) for k in report["failed_checks"] + ["run_error"]}
    assert report["ok"], f"failed checks {report['failed_checks']}: {detail}; report {report}"
    assert sum(report["ground_station_dropped"].values()) > 100
    for v in (1, 2, 3, 4):
        counted = report[f"agent{v}_counted"]
        zenoh = int(re.search(r"'MalformedMessage': (\d+)", counted).group(1))
        unknown = int(re.search(r"'unknown': (\d+)", counted).group(1))
        assert zenoh > 100 and unknown > 100, counted
    assert "unknown_type" in report["sim_bridge_counted"]


def test_a_bad_out_is_one_line_before_any_mission(tmp_path):
    """`--out ""` flew a mission in the current directory (fuzz.toml and run/ left there);
    `--out` at a file was a FileExistsError traceback."""
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parent.parent
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    for out, want in (("", "argument --out: expected a path, got an empty string"),
                      (str(blocker), f"error: --out {blocker}: {blocker}: File exists")):
        r = subprocess.run([sys.executable, "-m", "fuzz", "--out", out, "--inputs", "1"], capture_output=True,
                           text=True, cwd=tmp_path, timeout=60, env={**__import__("os").environ, "PYTHONPATH": str(repo)})
        assert r.returncode == 2 and want in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file"]
