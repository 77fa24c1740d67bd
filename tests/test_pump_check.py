"""PumpCheck: the pump output read back against the spray commands (pure state)."""

import pytest
from hypothesis import given, strategies as st

from onboard.pump_check import PumpCheck

us = st.floats(800, 2200, allow_nan=False)


@given(expected=us, error=st.floats(0, 500), late=st.floats(0, 5))
def test_state_is_decided_by_error_and_settling_time(expected, error, late):
    c = PumpCheck(tolerance_us=10.0, settle_s=1.0)
    assert c.observe(expected, 0.0) == "unknown"  # nothing commanded yet
    c.command(expected, 10.0)
    state = c.observe(expected + error, 10.0 + late)
    if error <= 10.0:
        assert state == "confirmed" and c.confirmed == 1 and c.mismatched == 0
    elif late <= 1.0:
        assert state == "pending" and c.confirmed == c.mismatched == 0
    else:
        assert state == "mismatch" and c.mismatched == 1 and c.worst_error_us == pytest.approx(error)


@given(first=us, second=us)
def test_a_new_command_restarts_the_settling_time_an_unchanged_one_does_not(first, second):
    c = PumpCheck(tolerance_us=10.0, settle_s=1.0)
    c.command(first, 0.0)
    c.command(first, 5.0)  # the same command again: still settled since t = 0
    assert c.commanded_at_s == 0.0
    c.command(second, 6.0)
    assert c.commanded_at_s == (6.0 if abs(second - first) > 10.0 else 0.0)
    if abs(second - first) > 10.0:
        assert c.observe(first, 6.5) == "pending"  # the output still shows the old command


def test_missing_report_keeps_the_state():
    c = PumpCheck()
    c.command(1500, 0.0)
    assert c.observe(1500, 0.1) == "confirmed"
    assert c.observe(None, 0.2) == "confirmed" and c.confirmed == 1
    assert c.observe(float("nan"), 0.3) == "confirmed"


def test_off_for_counts_only_an_unbroken_run_of_disagreeing_reports():
    p = PumpCheck(settle_s=1.0)
    p.command(1500.0, 0.0)
    p.observe(900.0, 0.5)  # within the settling time: pending, not off
    assert p.off_for(0.5) == 0.0
    p.observe(900.0, 2.0)
    assert p.off_for(2.0) == 0.0  # one report is not a run
    p.observe(900.0, 3.0)
    assert p.off_for(5.0) == 3.0  # from the first disagreeing report
    p.observe(1500.0, 5.5)  # it follows again: the run is over
    assert p.off_for(9.0) == 0.0 and p.mismatch_run == 0
