"""A run's records streamed to its run directory (ground_station/live.py, records.py): what is
read back equals what was recorded bit for bit, the partial summary from running values equals
the summary of the records, and the ground station's memory does not grow with the mission."""

import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from ground_station.live import LiveOutputs
from ground_station.outputs import from_sim_result, load_run, write_run
from ground_station.records import LogHistogram, TickStore, row_width
from ground_station.simulate import PlumeTracker, TickRecord, simulate
from sprayswarm.config import load_mission

REPO = Path(__file__).resolve().parent.parent


def _replay(m, sim_res, out: Path, observe=None) -> LiveOutputs:
    """Record ``sim_res``'s ticks as ``run`` does: a streaming tracker (history=False) replays
    the same sinks on the same seed, and every record goes through LiveOutputs."""
    tracker = PlumeTracker(m, np.random.default_rng(m.run.seed), history=False)
    live = LiveOutputs(out, m, tracker)
    ends = [r.pos for r in sim_res.ticks[1:]] + [sim_res.final_pos]
    for rec, end in zip(sim_res.ticks, ends):
        tracker.read_sensors()
        tracker.advance(end, rec.spray_rate)
        live.tick(rec, end, rec.sprayed)
        if observe is not None:
            observe(rec.tick, tracker, live)
    return live


@pytest.mark.parametrize("case", ["paper/consensus.toml", "paper/cvt_spray_limit.toml", "examples/sensor_noise.toml"])
def test_streamed_records_read_back_equal_the_in_memory_run(tmp_path, case):
    m = load_mission(REPO / "config" / case)
    sim_res = simulate(m)
    partial = []
    live = _replay(m, sim_res, tmp_path, observe=lambda k, tr, lv: partial.append(
        lv.summary(sim_res.ticks[k].pos, sim_res.ticks[k].sprayed)) if k == len(sim_res.ticks) // 2 else None)
    res = live.result(sim_res.final_pos, sim_res.spray_total)
    np.testing.assert_array_equal(res.mass_t, sim_res.mass_t)
    np.testing.assert_array_equal(res.mass, sim_res.mass)
    assert len(res.ticks) == len(sim_res.ticks)
    for a, b in zip(res.ticks, sim_res.ticks):
        for f in TickRecord.__dataclass_fields__:
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    assert res.summary() == sim_res.summary()
    # the running summary (every second of a run) is the summary of the records so far
    half = len(sim_res.ticks) // 2 + 1
    upto = PlumeTracker(m, np.random.default_rng(m.run.seed))
    for rec, end in zip(sim_res.ticks[:half], [r.pos for r in sim_res.ticks[1:half + 1]]):
        upto.read_sensors()
        upto.advance(end, rec.spray_rate)
    assert partial[0] == upto.result(sim_res.ticks[:half], sim_res.ticks[half].pos,
                                     sim_res.ticks[half - 1].sprayed).summary()
    # the end-of-run outputs from the files equal those from the records in memory
    write_run(from_sim_result(res), tmp_path / "streamed", figures=False)
    write_run(from_sim_result(sim_res), tmp_path / "memory", figures=False)
    for name in ("summary.json", "timeseries.csv", "mass.csv"):
        assert (tmp_path / "streamed" / name).read_bytes() == (tmp_path / "memory" / name).read_bytes(), name
    # and the live timeseries.csv is already what the finished run writes
    assert (tmp_path / "timeseries.csv").read_bytes() == (tmp_path / "memory" / "timeseries.csv").read_bytes()
    np.testing.assert_array_equal(load_run(tmp_path / "memory").mass, sim_res.mass)


def test_ground_station_records_do_not_grow_with_the_mission(tmp_path):
    """Python memory held after 300 ticks and after 1,500 (the tracker, LiveOutputs and its
    store): what the old list of records grew by (~3 kB a tick) would be ~4 MB here."""
    m = load_mission(REPO / "config/paper/consensus.toml", [
        "run.duration_s=150", "plume.grid_nx=20", "plume.grid_ny=20", "sensors.nx=5", "sensors.ny=5"])
    n = len(m.vehicles)
    tracker = PlumeTracker(m, np.random.default_rng(0), history=False)
    live = LiveOutputs(tmp_path, m, tracker)
    pos = np.array([[0.3, 0.3], [0.3, 0.6], [0.6, 0.3], [0.6, 0.6]])
    traced = {}
    tracemalloc.start()
    try:
        for k in range(1500):
            tracker.read_sensors()
            tracker.advance(pos, np.ones(n))
            live.tick(TickRecord(tick=k, t_s=k * 0.1, pos=pos, setpoint=pos, spray_rate=np.ones(n),
                                 sprayed=np.full(n, k * 0.1), in_area=np.ones(n, bool), mode=np.zeros(n, int),
                                 p_total=np.ones(n), mass_start=1.0, removed=np.zeros(n), wasted=np.zeros(n),
                                 balance_error=0.0), pos, np.full(n, k * 0.1))
            if k in (299, 1499):
                traced[k] = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert traced[1499] - traced[299] < 100_000, traced
    assert len(live.ticks) == 1500 and (tmp_path / "ticks.bin").stat().st_size == 1500 * row_width(n) * 8
    assert len(tracker.mass) <= 10 * m.plume.substeps + 1


def test_a_short_tail_in_the_ticks_file_is_ignored(tmp_path):
    """A reader of a killed run's ticks.bin reads whole rows only (the writer writes whole rows
    in one write; this is the reader's side of that)."""
    store = TickStore(tmp_path / "ticks.bin", 2)
    z = np.zeros(2)
    for k in range(3):
        store.append(TickRecord(k, k * 0.1, np.full((2, 2), k), z.reshape(1, 2).repeat(2, 0), z, z, z > 0, z.astype(int),
                                z, 1.0, z, z, 0.0))
    store.flush()
    with (tmp_path / "ticks.bin").open("ab") as f:
        f.write(b"\0" * 13)
    store.release()  # read the file again
    assert [r.tick for r in store] == [0, 1, 2] and store[2].pos.tolist() == [[2.0, 2.0], [2.0, 2.0]]


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(1e-5, 1e3), min_size=1, max_size=400), st.sampled_from([0.0, 0.25, 0.5, 0.99, 1.0]))
def test_log_histogram_quantile_is_within_half_a_bin(values, q):
    h = LogHistogram()
    for v in values:
        h.append(v)
    x = np.sort(values)
    lo, hi = x[int(np.floor(q * (len(x) - 1)))], x[int(np.ceil(q * (len(x) - 1)))]
    half_bin = 10 ** (0.5 / h.per_decade) * (1 + 1e-12)  # (a value on a bin's edge: rounding)
    assert h.n == len(values)
    assert lo / half_bin <= h.quantile(q) <= hi * half_bin


def test_a_damaged_run_directory_is_one_line_naming_the_file_and_line(tmp_path):
    """`load_run` (replay, compare, report) on a damaged run: a ValueError naming the file, the
    line or column, and what was expected; never a bare KeyError or numpy's reshape error."""
    m = load_mission(REPO / "config/paper/cvt.toml", ["run.duration_s=0.3"])
    write_run(from_sim_result(simulate(m)), tmp_path, figures=False)
    ts = tmp_path / "timeseries.csv"
    good = ts.read_text().splitlines()
    head = good[0].split(",")
    cases = [
        ("\n".join([good[0], good[1], "x" + good[2][good[2].index(","):]]), "line 3: could not convert string to float"),
        ("\n".join([good[0], good[1].rsplit(",", 1)[0]]), f"line 2: {len(head) - 1} values for {len(head)} columns"),
        ("\n".join([",".join(h for h in head if h != "uav2_east_m")]), "header lacks column 'uav2_east_m'"),
        ("", "empty, expected a header line"),
    ]
    for text, want in cases:
        ts.write_text(text + "\n" if text else "")
        with pytest.raises(ValueError) as e:
            load_run(tmp_path)
        assert str(e.value).startswith(f"{ts}: ") and want in str(e.value), str(e.value)
    ts.write_text("\n".join(good) + "\n")
    (tmp_path / "summary.json").write_text("{bad")
    with pytest.raises(ValueError, match=r"summary\.json: invalid JSON"):
        load_run(tmp_path)
