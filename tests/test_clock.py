"""SimClock / WallClock semantics, with real threads."""

from __future__ import annotations

import math
import threading
import time

import pytest
from hypothesis import given
from hypothesis import strategies as st

from sprayswarm.clock import Clock, SimClock, WallClock


class Sleeper(threading.Thread):
    """Calls clock.sleep_until(target, timeout) in a thread and records the result."""

    def __init__(self, clock: Clock, target: float, timeout_s: float | None = 10.0) -> None:
        super().__init__(daemon=True)
        self.clock, self.target, self.timeout_s = clock, target, timeout_s
        self.result: bool | None = None
        self.now_at_wake: float | None = None

    def run(self) -> None:
        self.result = self.clock.sleep_until(self.target, self.timeout_s)
        self.now_at_wake = self.clock.now()


def test_both_clocks_satisfy_the_protocol() -> None:
    assert isinstance(SimClock(), Clock)
    assert isinstance(WallClock(), Clock)


# ----------------------------------------------------------------------------- SimClock


def test_simclock_advance_and_now() -> None:
    c = SimClock(2.5)
    assert c.now() == 2.5
    c.advance_to(3.0)
    assert c.now() == 3.0
    c.advance_to(3.0)  # same time is fine
    assert c.advance_by(0.5) == 3.5 and c.now() == 3.5
    with pytest.raises(ValueError, match="never goes back"):
        c.advance_to(3.4)
    for bad in (math.nan, math.inf, "1", None):
        with pytest.raises(ValueError, match="t_s"):
            c.advance_to(bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="dt_s"):
        c.advance_by(-0.1)
    assert c.now() == 3.5


@given(st.lists(st.floats(min_value=0, max_value=1e6, allow_nan=False), min_size=1, max_size=30))
def test_simclock_is_monotone_under_any_advances(steps: list[float]) -> None:
    c = SimClock()
    seen = [c.now()]
    for t in steps:
        if t >= c.now():
            c.advance_to(t)
        else:
            with pytest.raises(ValueError):
                c.advance_to(t)
        seen.append(c.now())
    assert seen == sorted(seen)
    assert c.now() == max([0.0, *steps])


def test_simclock_sleep_until_past_returns_at_once() -> None:
    c = SimClock(5.0)
    t0 = time.monotonic()
    assert c.sleep_until(5.0, timeout_s=0) is True
    assert c.sleep_until(1.0) is True  # no timeout needed: never blocks
    assert time.monotonic() - t0 < 1.0


def test_simclock_sleeper_wakes_only_when_time_reached() -> None:
    c = SimClock()
    s = Sleeper(c, 5.0)
    s.start()
    c.advance_to(3.0)  # not far enough
    s.join(0.2)
    assert s.is_alive() and s.result is None
    c.advance_to(5.0)
    s.join(5.0)
    assert not s.is_alive()
    assert s.result is True and s.now_at_wake is not None and s.now_at_wake >= 5.0


def test_simclock_many_sleepers_wake_in_time_order() -> None:
    c = SimClock()
    sleepers = [Sleeper(c, float(k)) for k in (1, 2, 3, 4)]
    for s in sleepers:
        s.start()
    for k in (1, 2, 3, 4):
        c.advance_to(k - 0.5)
        time.sleep(0.05)
        assert [s.result for s in sleepers] == [True] * (k - 1) + [None] * (5 - k)
        c.advance_to(float(k))
        sleepers[k - 1].join(5.0)
        assert sleepers[k - 1].result is True
    for s in sleepers:
        s.join(5.0)
        assert not s.is_alive()


def test_simclock_timeout_returns_false() -> None:
    c = SimClock()
    t0 = time.monotonic()
    assert c.sleep_until(1.0, timeout_s=0.1) is False
    assert time.monotonic() - t0 >= 0.09
    assert c.now() == 0.0
    d = SimClock(default_timeout_s=0.05)
    assert d.sleep_until(1.0) is False
    with pytest.raises(ValueError, match="timeout_s"):
        c.sleep_until(1.0, timeout_s=-1)


def test_simclock_close_wakes_sleepers() -> None:
    c = SimClock()
    s = Sleeper(c, 10.0, timeout_s=None)
    s.start()
    time.sleep(0.05)
    assert s.is_alive()
    c.close()
    s.join(5.0)
    assert not s.is_alive() and s.result is False
    assert c.closed
    assert c.sleep_until(10.0) is False  # closed: future sleeps return at once
    assert c.sleep_until(0.0) is True  # the past is still reached


def test_simclock_concurrent_advancers() -> None:
    """Several threads advancing concurrently never move time backwards or lose the maximum."""
    c = SimClock()
    errors: list[Exception] = []

    def advance(start: int) -> None:
        for k in range(start, 2000, 4):
            try:
                c.advance_to(max(c.now(), float(k)))
            except ValueError:
                pass  # another thread got further between now() and advance_to()
            except Exception as err:  # pragma: no cover - would be a bug
                errors.append(err)

    threads = [threading.Thread(target=advance, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10.0)
    assert not errors
    assert c.now() >= 1996.0


# ----------------------------------------------------------------------------- WallClock


def test_wallclock_is_monotonic_and_starts_near_zero() -> None:
    c = WallClock()
    values = [c.now() for _ in range(10000)]
    assert all(b >= a for a, b in zip(values, values[1:]))
    assert 0.0 <= values[0] < 1.0


def test_wallclock_uses_injected_time_and_start() -> None:
    fake = [100.0]
    c = WallClock(start=90.0, time_fn=lambda: fake[0])
    assert c.now() == 10.0
    fake[0] = 101.5
    assert c.now() == 11.5
    d = WallClock(time_fn=lambda: fake[0])
    assert d.now() == 0.0 and d.start == 101.5
    assert c.sleep_until(11.0) is True  # already past


def test_wallclock_sleep_until_reaches_target() -> None:
    c = WallClock()
    target = c.now() + 0.05
    assert c.sleep_until(target) is True
    assert c.now() >= target


def test_wallclock_sleep_until_times_out() -> None:
    c = WallClock()
    t0 = time.monotonic()
    assert c.sleep_until(c.now() + 60.0, timeout_s=0.05) is False
    assert 0.04 <= time.monotonic() - t0 < 5.0


def test_wallclock_close_wakes_sleepers() -> None:
    c = WallClock()
    s = Sleeper(c, c.now() + 60.0, timeout_s=None)
    s.start()
    time.sleep(0.05)
    assert s.is_alive()
    c.close()
    s.join(5.0)
    assert not s.is_alive() and s.result is False
    with pytest.raises(ValueError, match="t_s"):
        c.sleep_until(math.nan)
