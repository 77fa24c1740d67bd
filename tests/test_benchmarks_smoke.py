"""Smoke test of ``python -m benchmarks``: the quick run prints the machine header and one
table per part with a target/met column, and bad arguments give a one-line error.

No timing is asserted (speed goals live in the benchmark tables, not in tests)."""

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from benchmarks.common import format_table, split_tables
from benchmarks.distributed import grid_mission
from sprayswarm.config import load_mission

REPO = Path(__file__).resolve().parent.parent


def _bench(*args, timeout=170):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.run([sys.executable, "-m", "benchmarks", *args], capture_output=True, text=True,
                          cwd=REPO, timeout=timeout, env=env)


def _table_rows(out: str, title_prefix: str) -> list[list[str]]:
    """The data rows of the text table whose title starts with ``title_prefix``."""
    lines = out.splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith(title_prefix))
    dashes = [i for i in range(start, len(lines)) if lines[i].startswith("---")][:3]
    assert len(dashes) == 3, out
    return [ln.split() for ln in lines[dashes[1] + 1:dashes[2]]]


@pytest.mark.timeout(330)
def test_quick_run_prints_every_part():
    # part 5 (faults) has tests of its own: test_agent_loss.py and test_lossy_links.py; part 4
    # (distributed) runs in the next test, so that the two run in parallel
    r = _bench("--quick", "--only", "plume,controller,paper", timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    out = r.stdout
    assert re.search(r"nproc = \d+; Python 3\.\d+\.\d+; numpy \d", out), out[:500]
    assert re.search(r"load average \(1/5/15 min\) at start: \d", out)
    assert re.search(r"speed probe at start: \d+\.\d\d ms a plume period", out), out[:800]
    for title in ("1. plume", "2. controller", "3. one whole paper case"):
        assert title in out, f"missing part {title!r}:\n{out}"
        line = next(ln for ln in out.splitlines() if ln.startswith(title))
        probe = re.search(r"speed probe (\d+\.\d\d) -> (\d+\.\d\d) ms", line)
        assert probe and all(float(x) > 0 for x in probe.groups()), line
    # the paper case row: a positive, finite wall time and a met flag
    (paper,) = _table_rows(out, "3. one whole paper case")
    assert paper[0:3] == ["paper", "case", "consensus"], paper
    assert float(paper[6]) > 0 and paper[-1] in ("yes", "NO")
    # the plume rows: py-pde (numpy backend in the quick run) ran and its error was measured, and
    # the exact DCT step is at least as accurate as py-pde on the same grid
    rows = _table_rows(out, "1. plume")
    euler = next(row for row in rows if row[1] == "target=ours@paper-dt")  # (its note is empty)
    ours_err, ref_err = float(euler[4]), float(euler[-3])
    assert "(numpy" in euler and 0 < ours_err < 0.05 and 0 < ref_err < 0.05, euler
    for exact in (row for row in rows if row[1] == "dct-exact"):
        assert float(exact[5]) <= ref_err, (exact, euler)
    # controller rows for the quick sizes, with median ≤ p90
    ctrl = _table_rows(out, "2. controller")
    assert [row[1] for row in ctrl] == ["4", "16"]
    for row in ctrl:
        assert 0 < float(row[3]) <= float(row[4])
    assert "Traceback" not in out


@pytest.mark.timeout(330)
def test_quick_distributed_part_runs_real_processes():
    r = _bench("--quick", "--only", "distributed", timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    out = r.stdout
    assert "4. distributed" in out, out
    # the distributed part ran real processes: either a measured row or a one-line failure
    assert "lockstep speed, 4 UAVs" in out and "sensor-to-setpoint latency, realtime, 4 UAVs" in out
    floor = next(ln for ln in out.splitlines() if ln.startswith("transport floor (no work), 4 UAVs"))
    assert "FAILED" not in floor, floor
    budget = next(ln for ln in out.splitlines() if ln.startswith("CPU budget, 4 UAVs"))
    assert "FAILED" not in budget and "20x within both bounds" in budget, budget
    assert "Traceback" not in out


def test_transport_floor_runs_every_tick_over_real_processes():
    """The floor's router, bridge and agent processes complete every lockstep tick, and in
    real time every agent answers every tick."""
    from benchmarks.floor import floor_latency_row, floor_row

    r = floor_row(4, 20)
    assert "status" not in r, r
    assert r["ticks"] == 20 and r["x_real_time"] > 0 and r["tick_median_ms"] > 0
    # the floor's CPU was counted over its processes: some was used, and no more than the
    # machine's cores could give in the wall time (plus the /proc clock-tick granularity)
    wall_s = (r["ticks"] - 1) * 0.1 / r["x_real_time"]
    slack = 7 * 0.01 / wall_s  # seven processes, each read to 1/100 s at each end
    assert 0 < r["cpu_ms_per_tick"] and r["cores_used"] <= len(os.sched_getaffinity(0)) + slack, r
    r = floor_latency_row(3, 10)
    assert "status" not in r, r
    assert r["samples"] == 30 and 0 < r["latency_median_ms"] <= r["latency_p99_ms"]


@pytest.mark.parametrize("threads", [False, True])
def test_transport_floor_in_agent_hosts_runs_every_tick_on_the_host_loop_or_a_thread_an_agent(threads):
    """Two floor hosts of three agents: on each host's loop (as run's hosts) or a thread an
    agent, every lockstep tick completes, and in real time every agent answers every tick."""
    from benchmarks.floor import floor_latency_row, floor_row

    r = floor_row(6, 20, hosts=2, threads=threads)
    assert "status" not in r and r["ticks"] == 20 and r["x_real_time"] > 0, r
    assert r["benchmark"].endswith("2 agent hosts" + (", a thread an agent" if threads else ""))
    r = floor_latency_row(6, 10, hosts=2, threads=threads)
    assert "status" not in r, r
    assert r["samples"] == 60 and 0 < r["latency_median_ms"] <= r["latency_p99_ms"]


def test_budget_plume_replay_is_the_runs_own_plume():
    """The budget times the plume step by replaying a run's sinks; the replay is that run's
    computation: it ends on the same field, bit for bit."""
    from benchmarks import budget
    from ground_station.simulate import simulate

    m = load_mission(REPO / "config/paper/consensus.toml", ["run.duration_s=0.5"])
    res = simulate(m, rng=np.random.default_rng(m.run.seed))
    tracker, steps = budget.replay_plume(m, res)
    assert len(steps) == len(res.ticks) == 5 and min(steps) >= 0
    np.testing.assert_array_equal(tracker.plume.rho, res.final_rho)
    tick_ms, plume_ms = budget.work_ms(m, repeats=1)
    assert tick_ms > 0 and plume_ms > 0


def test_startup_row_times_a_real_agent_to_its_first_heartbeat():
    """The start-up part execs a real agent against a mock and a router and stops the clock
    at the heartbeat the mock received: a measured row, not a failure."""
    r = _bench("--quick", "--only", "startup", timeout=150)
    assert r.returncode == 0, r.stderr[-2000:]
    (row,) = _table_rows(r.stdout, "5. onboard agent start-up")
    assert row[:3] == ["agent", "start-up,", "autopilot"] and "FAILED" not in " ".join(row), row
    runs, med, lo, hi, cpu = (float(x) for x in row[7:12])
    assert runs == 2 and 0 < lo <= med <= hi and 0 < cpu, row


def test_markdown_and_only():
    r = _bench("--quick", "--only", "paper", "--markdown", timeout=60)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "### 3. one whole paper case" in r.stdout
    assert "2. controller" not in r.stdout and "1. plume" not in r.stdout  # only the part asked for
    table = [ln for ln in r.stdout.splitlines() if ln.startswith("|")]
    assert len(table) == 3  # header, separator, one case
    assert len({ln.count("|") for ln in table}) == 1  # every line has the same columns


def test_unknown_part_is_a_one_line_error():
    r = _bench("--only", "plume,bogus", timeout=30)
    assert r.returncode == 2
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and "bogus" in err[0] and "plume,controller,paper,distributed" in err[0]
    assert r.stdout == ""


def test_grid_mission_64_is_an_even_grid_inside_the_domain():
    base = load_mission(REPO / "config/examples/sixteen_uavs.toml")
    m = grid_mission(base, 8, 0.08)
    xy = np.array([[v.start_east_m, v.start_north_m] for v in m.vehicles])
    assert [v.id for v in m.vehicles] == list(range(1, 65))
    assert m.control.r_s == 0.08 and m.control.algorithm == base.control.algorithm
    np.testing.assert_allclose(np.unique(xy[:, 0]), (np.arange(8) + 0.5) / 8)
    np.testing.assert_allclose(np.unique(xy[:, 1]), (np.arange(8) + 0.5) / 8)
    assert len({tuple(p) for p in xy}) == 64
    # the copy still passes the mission schema (ids, domain, name pattern)
    type(m).model_validate(m.model_dump())


def test_format_table_aligns_and_groups():
    rows = [{"table": "a", "benchmark": "x", "v": 1.23456, "met": True, "target": "t"},
            {"table": "b", "benchmark": "yy", "v": None, "met": False},
            {"table": "a", "benchmark": "z", "v": float("nan"), "met": None}]
    groups = split_tables(rows)
    assert [g for g, _ in groups] == ["a", "b"] and [len(r) for _, r in groups] == [2, 1]
    text = format_table("T", groups[0][1])
    lines = text.splitlines()
    assert lines[0] == "T"
    assert lines[2].split() == ["benchmark", "v", "target", "met"]  # target and met last
    assert lines[4].split() == ["x", "1.23", "t", "yes"] and lines[5].split() == ["z", "nan", "-", "-"]
    assert len({len(ln.rstrip()) for ln in lines[1:4:2]}) == 1


def test_the_lossy_link_run_reads_its_result_while_its_directory_exists():
    """Part 6's lossy-link run (`benchmarks.faults.loss_run`) summarises a run whose ticks are
    streamed to its temporary directory: it must read them before that is removed (it did not,
    and `make bench` failed at its last part). A short lossless run, real processes."""
    from benchmarks.faults import loss_run

    r = loss_run(0.0, 0, 1.0)
    assert set(r) == {"P_final", "spray_sum", "spray"} and np.isfinite(r["P_final"]) and r["P_final"] > 0
    assert len(r["spray"]) == 4 and r["spray_sum"] == pytest.approx(sum(r["spray"]))


def test_an_empty_only_is_an_error_not_every_part():
    """`--only ""` ran every part (an hour here) while `--only ,` was refused."""
    r = _bench("--only", "", timeout=30)
    assert r.returncode == 2 and r.stderr.strip().startswith("error: --only: unknown part(s) ['']"), r.stderr
    assert r.stdout == ""
