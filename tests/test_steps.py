"""The mission loop's two drivers (onboard.steps): a thread of its own per agent, or one
loop thread for every agent of a host. Real threads, real Knowledge and TelemetryTracker."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.autopilot.telemetry import PositionWait, TelemetryTracker
from onboard.brain import Knowledge, NeighbourWait, ReadingsWait
from onboard.steps import Call, HostLoop, Inbox, Sleep, TickWait, run_blocking
from sprayswarm import localframe
from sprayswarm import wire


def _state(vid: int, tick: int) -> wire.UavState:
    return wire.UavState(vehicle_id=vid, tick=tick, t_s=0.1 * tick, east_m=0.0, north_m=0.0, alt_m=10.0,
                         vel_east_mps=0.0, vel_north_mps=0.0)


def _sum_ticks(inbox: Inbox, n: int, seen_threads: list, timeout_s: float = 5.0):
    """Steps: add up ``n`` items of ``inbox``, noting the thread each step ran on."""
    total = 0
    for _ in range(n):
        item = yield TickWait(inbox, timeout_s)
        seen_threads.append(threading.current_thread().name)
        if item is None:
            return ("timeout", total)
        total += item
    return ("done", total)


def _drive(loop: HostLoop | None, steps, out: dict, key):
    out[key] = loop.run(steps, str(key)) if loop is not None else run_blocking(steps)


@pytest.mark.parametrize("shared", [False, True])
def test_both_drivers_give_every_agent_its_own_messages(shared):
    """Twelve agents, each on its own thread calling the driver, each fed by a producer in
    an interleaved order: each gets exactly its own items. Under the host loop every step but
    the agents' calls runs on the loop's one thread, and that thread ends with the last agent."""
    loop = HostLoop("test-loop") if shared else None
    n_agents, n_items = 12, 40
    inboxes = [Inbox() for _ in range(n_agents)]
    threads_seen = [[] for _ in range(n_agents)]
    out: dict = {}
    agents = [threading.Thread(target=_drive, args=(loop, _sum_ticks(inboxes[i], n_items, threads_seen[i]), out, i))
              for i in range(n_agents)]
    for t in agents:
        t.start()
    rng = np.random.default_rng(3)
    for j in range(n_items):
        for i in rng.permutation(n_agents):
            inboxes[i].put(1000 * i + j)
        time.sleep(0.001)
    for t in agents:
        t.join(10)
    assert not any(t.is_alive() for t in agents)
    for i in range(n_agents):
        assert out[i] == ("done", sum(1000 * i + j for j in range(n_items)))
    names = {name for seen in threads_seen for name in seen}
    if shared:
        assert names == {"test-loop"}
        assert loop.passes <= n_agents * n_items + 5  # woken by what completes a wait, not more
        deadline = time.monotonic() + 2.0
        while any(t.name == "test-loop" for t in threading.enumerate()) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not any(t.name == "test-loop" for t in threading.enumerate())
    else:
        assert len(names) == n_agents


@pytest.mark.parametrize("shared", [False, True])
def test_a_wait_times_out_with_its_value_and_a_call_runs_on_the_agents_own_thread(shared):
    loop = HostLoop("test-loop") if shared else None
    log = []

    def steps():
        t0 = time.monotonic()
        item = yield TickWait(Inbox(), 0.15)
        log.append(("tick", item, time.monotonic() - t0))
        value = yield Call(lambda: threading.current_thread().name)
        log.append(("call", value))
        try:
            yield Call(lambda: 1 / 0)
        except ZeroDivisionError:
            log.append(("caught",))
        t1 = time.monotonic()
        yield Sleep(0.05)
        log.append(("slept", time.monotonic() - t1))
        return "end"

    out = {}
    t = threading.Thread(target=_drive, args=(loop, steps(), out, "a"), name="agent-a")
    t.start()
    t.join(5)
    assert out["a"] == "end"
    assert log[0][:2] == ("tick", None) and 0.14 <= log[0][2] < 1.0
    assert log[1] == ("call", "agent-a") and log[2] == ("caught",)
    assert log[3][0] == "slept" and 0.05 <= log[3][1] < 1.0


def test_one_agents_blocking_call_does_not_hold_up_the_others():
    """Agent A's call blocks until agents B and C have finished their ticks: under one loop
    thread they still finish (the call runs on A's own thread), and then A does."""
    loop = HostLoop("test-loop")
    release = threading.Event()
    inboxes = {k: Inbox() for k in "BC"}

    def blocker():
        yield Call(lambda: release.wait(10))
        return "A"

    out = {}
    threads = [threading.Thread(target=_drive, args=(loop, blocker(), out, "A"))]
    threads += [threading.Thread(target=_drive, args=(loop, _sum_ticks(inboxes[k], 3, []), out, k)) for k in "BC"]
    for t in threads:
        t.start()
    for j in range(3):
        for k in "BC":
            inboxes[k].put(j)
    for t in threads[1:]:
        t.join(5)
    assert out == {"B": ("done", 3), "C": ("done", 3)}  # while A's call still blocks
    release.set()
    threads[0].join(5)
    assert out["A"] == "A"


def test_an_agent_whose_steps_raise_ends_alone_and_the_loop_runs_on():
    loop = HostLoop("test-loop")
    inbox = Inbox()

    def failing():
        yield TickWait(inbox, 5.0)
        raise RuntimeError("vehicle 7: broken")

    errors, out = [], {}

    def run_failing():
        try:
            loop.run(failing(), "bad")
        except RuntimeError as e:
            errors.append(str(e))

    good_inbox = Inbox()
    threads = [threading.Thread(target=run_failing),
               threading.Thread(target=_drive, args=(loop, _sum_ticks(good_inbox, 2, []), out, "good"))]
    for t in threads:
        t.start()
    inbox.put(1)
    threads[0].join(5)
    assert errors == ["vehicle 7: broken"]
    good_inbox.put(5)
    good_inbox.put(6)
    threads[1].join(5)
    assert out["good"] == ("done", 11)


@pytest.mark.parametrize("shared", [False, True])
def test_knowledge_waits_end_when_the_last_neighbour_reports_or_is_forgotten(shared):
    """A neighbour wait ends once every awaited vehicle's message of the tick has come, or
    the vehicle is gone (liveliness); a readings wait once every sensor has this tick's
    reading; each returns what is still missing, and what is missing at its deadline."""
    loop = HostLoop("test-loop") if shared else None
    know = Knowledge(6)
    got = []

    def steps():
        got.append((yield NeighbourWait(know, "state", {2, 3, 4}, 5, 10.0)))
        got.append((yield ReadingsWait(know, np.array([0, 2, 5]), 5, 10.0)))
        got.append((yield NeighbourWait(know, "cell", {2}, 5, 0.1)))
        return "ok"

    out = {}
    t = threading.Thread(target=_drive, args=(loop, steps(), out, "a"))
    t.start()
    know.state(_state(2, 5), 0.0)
    know.state(_state(3, 4), 0.0)  # an old tick: still missing
    time.sleep(0.05)
    assert not got
    know.state(_state(3, 5), 0.0)
    know.forget(4)
    for sid in (0, 2, 5):
        time.sleep(0.02)
        know.reading(wire.SensorReading(sensor_id=sid, east_m=0.0, north_m=0.0, value=1.0, t_s=0.5, tick=5, seq=5), 0.0)
    t.join(5)
    assert out["a"] == "ok"
    assert got[0] == set() and got[1].size == 0 and got[2] == {2}


@pytest.mark.parametrize("shared", [False, True])
def test_a_position_wait_ends_on_the_stamped_report(shared):
    loop = HostLoop("test-loop") if shared else None
    tr = TelemetryTracker(lambda b, c: "GUIDED", lambda mtype, f, t: (f["x"], f["y"]), "LOCAL_POSITION_NED",
                          local_frame=localframe.ARDUPILOT)
    got = []

    def steps():
        got.append((yield PositionWait(tr, 300, 5.0)))
        got.append((yield PositionWait(tr, 900, 0.1)))
        return "ok"

    out = {}
    t = threading.Thread(target=_drive, args=(loop, steps(), out, "a"))
    t.start()
    for ms in (100, 200, 300):
        time.sleep(0.02)
        tr.update("LOCAL_POSITION_NED", {"time_boot_ms": ms, "x": ms / 100, "y": 0.0, "z": -10.0,
                                         "vx": 0.0, "vy": 0.0, "vz": 0.0})
    t.join(5)
    assert out["a"] == "ok"
    assert got[0] is not None and got[0].position_time_boot_ms == 300 and got[1] is None


def test_a_yield_lets_every_ready_agent_go_first_on_the_host_loop():
    """Three agents woken by the same tick each send their 'setpoint', yield, then do the
    rest: on the host loop every setpoint goes before any rest (a real-time tick's order);
    run alone, the yield changes nothing."""
    from onboard.steps import YIELD

    loop = HostLoop("test-loop")
    order = []
    inboxes = [Inbox() for _ in range(4)]

    def tick(i):
        yield TickWait(inboxes[i], 5.0)
        order.append(("setpoint", i))
        yield YIELD
        order.append(("rest", i))
        return i

    def busy():  # holds the loop's thread while the three ticks come, so one pass wakes all three
        yield TickWait(inboxes[3], 5.0)
        time.sleep(0.3)
        return "busy"

    out = {}
    threads = [threading.Thread(target=_drive, args=(loop, tick(i), out, i)) for i in range(3)]
    threads.append(threading.Thread(target=_drive, args=(loop, busy(), out, 3)))
    for t in threads:
        t.start()
    time.sleep(0.2)  # every agent waits for its tick
    inboxes[3].put(1)
    time.sleep(0.1)
    for q in inboxes[:3]:
        q.put(1)
    for t in threads:
        t.join(5)
    assert out == {0: 0, 1: 1, 2: 2, 3: "busy"}
    assert [kind for kind, _ in order] == ["setpoint"] * 3 + ["rest"] * 3, order
    alone = []

    def lone():
        alone.append(1)
        yield YIELD
        alone.append(2)
        return "done"

    assert run_blocking(lone()) == "done" and alone == [1, 2]


def _script_steps(inbox: Inbox, script: list[str], log: list):
    """Steps that follow ``script``: "tick" waits for the next item, "call" runs a blocking
    call, "yield" yields; every value is logged, so two drivers can be compared."""
    for op in script:
        if op == "tick":
            log.append(("tick", (yield TickWait(inbox, 5.0))))
        elif op == "call":
            log.append(("call", (yield Call(lambda: len(log)))))
        else:
            from onboard.steps import YIELD

            yield YIELD
            log.append(("yield", None))
    return len(log)


@settings(max_examples=25, deadline=None)
@given(scripts=st.lists(st.lists(st.sampled_from(["tick", "tick", "call", "yield"]), max_size=8),
                        min_size=1, max_size=5),
       seed=st.integers(0, 2**16))
def test_any_script_runs_the_same_under_both_drivers(scripts, seed):
    """Whatever the agents wait for, call or yield, and in whatever order their messages come,
    each agent sees the same values in the same order under the host loop as on a thread of
    its own: the driver changes nothing but where the steps run."""
    logs = {}
    for shared in (False, True):
        loop = HostLoop("test-loop") if shared else None
        inboxes = [Inbox() for _ in scripts]
        per_agent = [[] for _ in scripts]
        out = {}
        threads = [threading.Thread(target=_drive, args=(loop, _script_steps(inboxes[i], s, per_agent[i]), out, i))
                   for i, s in enumerate(scripts)]
        for t in threads:
            t.start()
        # each agent's items in its own order; which agent's comes next, at random
        order = [i for i, s in enumerate(scripts) for _ in range(s.count("tick"))]
        sent = [0] * len(scripts)
        for i in np.random.default_rng(seed).permutation(order):
            inboxes[i].put((int(i), sent[i]))
            sent[i] += 1
        for t in threads:
            t.join(10)
        assert not any(t.is_alive() for t in threads)
        logs[shared] = (out, per_agent)
    assert logs[False] == logs[True]
    for i, s in enumerate(scripts):  # and what each got is its own items, in order
        assert [v for kind, v in logs[True][1][i] if kind == "tick"] == [(i, j) for j in range(s.count("tick"))]
