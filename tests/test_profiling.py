"""The diagnostics profiler (``SPRAYSWARM_PROFILE_DIR``, ``SPRAYSWARM_PROFILE_CLOCK``): a thread
that waits is charged for the wait by the wall clock and not by its CPU clock."""

import os
import pstats
import time

import pytest

from sprayswarm.process import PROFILE_CLOCK_ENV, PROFILE_ENV, profiled_call


def _sleep_then_spin(sleep_s: float, spin_s: float) -> str:
    time.sleep(sleep_s)
    t = time.thread_time()
    while time.thread_time() - t < spin_s:
        pass
    return "done"


def _total_s(path) -> float:
    return pstats.Stats(str(path)).total_tt


def test_without_the_variable_it_only_calls(tmp_path, monkeypatch):
    monkeypatch.delenv(PROFILE_ENV, raising=False)
    assert profiled_call(_sleep_then_spin, "x", 0.0, 0.0) == "done"
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("clock", ["wall", "cpu"])
def test_each_clock_times_what_it_says(tmp_path, monkeypatch, clock):
    monkeypatch.setenv(PROFILE_ENV, str(tmp_path))
    monkeypatch.setenv(PROFILE_CLOCK_ENV, clock)
    assert profiled_call(_sleep_then_spin, "probe", 0.3, 0.05) == "done"
    (prof,) = tmp_path.glob(f"probe-{os.getpid()}.prof")
    total = _total_s(prof)
    if clock == "wall":
        assert total >= 0.34  # the sleep and the spin
    else:
        assert 0.04 <= total < 0.2  # the spin only: 0.3 s asleep cost no CPU


def test_a_failing_call_still_leaves_its_profile(tmp_path, monkeypatch):
    monkeypatch.setenv(PROFILE_ENV, str(tmp_path / "new"))
    with pytest.raises(ZeroDivisionError):
        profiled_call(lambda: 1 / 0, "boom")
    assert len(list((tmp_path / "new").glob("boom-*.prof"))) == 1


def test_an_unknown_clock_is_one_warning_and_the_wall_clock(tmp_path, monkeypatch, caplog):
    monkeypatch.setenv(PROFILE_ENV, str(tmp_path))
    monkeypatch.setenv(PROFILE_CLOCK_ENV, "gpu")
    assert profiled_call(_sleep_then_spin, "x", 0.3, 0.0) == "done"  # a typo stops no agent
    assert "SPRAYSWARM_PROFILE_CLOCK: expected 'wall' or 'cpu', got 'gpu'; profiling by the wall clock" in caplog.text
    (prof,) = tmp_path.glob("x-*.prof")
    assert _total_s(prof) >= 0.29
