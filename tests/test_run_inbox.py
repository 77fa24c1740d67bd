"""The ground station's inbox: the lockstep loop's wait for every vehicle's truth."""

from __future__ import annotations

import threading
import time

from ground_station.run_inbox import _Inbox
from sprayswarm import wire


def truth(vid: int, tick: int, period_s: float = 0.1) -> wire.VehicleTruth:
    return wire.VehicleTruth(vehicle_id=vid, tick=tick, t_s=tick * period_s, east_m=0.5, north_m=0.5, alt_m=10.0,
                             vel_east_mps=0.0, vel_north_mps=0.0, spray_rate=0.0, tank_left=float("inf"),
                             sprayed_total=0.0)


def status(vid: int, tick: int) -> wire.UavStatus:
    return wire.UavStatus(vehicle_id=vid, tick=tick, t_s=tick * 0.1, mode="OFFBOARD", armed=True, battery_pct=90.0,
                          spray_rate=0.0, tank_left=float("inf"), setpoint_east_m=0.5, setpoint_north_m=0.5,
                          controller_mode=0, link_age_s=0.0, failsafe="")


def wait_in_thread(inbox: _Inbox, ids, t_s: float, timeout_s: float):
    out = {}

    def run():
        out["ok"] = inbox.wait_truths(ids, t_s, timeout_s)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th, out


def test_the_wait_ends_when_the_last_truth_arrives_and_not_before():
    inbox = _Inbox()
    ids = list(range(1, 65))
    for v in ids:
        inbox.put_truth(truth(v, 2))  # the previous tick: not what is waited for
    th, out = wait_in_thread(inbox, ids, 0.3, 10.0)
    time.sleep(0.05)
    for v in ids[:-1]:
        inbox.put_truth(truth(v, 3))
        inbox.put_status(status(v, 2))  # statuses arrive meanwhile: they end nothing
    time.sleep(0.3)
    assert th.is_alive(), "the wait ended with a vehicle still behind"
    inbox.put_truth(truth(ids[-1], 3))
    th.join(5.0)
    assert out["ok"] is True
    with inbox.cond:
        assert inbox.truths_behind(ids, 0.3) == []
        assert inbox._behind is None  # the next wait starts afresh


def test_a_truth_already_in_counts_and_a_later_one_does_too():
    inbox = _Inbox()
    inbox.put_truth(truth(1, 3))
    inbox.put_truth(truth(2, 5))  # ahead (a late check): counts for tick 3 as well
    assert inbox.wait_truths([1, 2], 0.3, 0.5) is True


def test_the_wait_times_out_naming_who_is_behind_and_an_abort_ends_it():
    inbox = _Inbox()
    inbox.put_truth(truth(1, 3))
    inbox.put_truth(truth(2, 2))
    t0 = time.monotonic()
    assert inbox.wait_truths([1, 2, 3], 0.3, 0.3) is False
    assert time.monotonic() - t0 >= 0.3
    with inbox.cond:
        assert inbox.truths_behind([1, 2, 3], 0.3) == [2, 3]
    th, out = wait_in_thread(inbox, [1, 2, 3], 0.3, 10.0)
    time.sleep(0.05)
    inbox.put_command(wire.Command(kind="abort", t_s=0.3, reason="test"))
    th.join(2.0)
    assert out["ok"] is True and inbox.aborted == "test"


def test_other_waits_are_still_woken_by_every_message():
    inbox = _Inbox()
    got = {}

    def run():
        got["ok"] = inbox.wait(lambda: 7 in inbox.status, 5.0)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    time.sleep(0.05)
    inbox.put_status(status(7, 0))
    th.join(5.0)
    assert got["ok"] is True
