"""The agent's sensor-subscription worker (``AgentReceive._subscription_worker``): it applies
only the newest target, ends on the exit's ``None``, and sleeps while there is nothing to do
(a host of 64 agents runs 64 of them, and each wake-up competes for the host's one GIL)."""

import queue
import threading
import time
from pathlib import Path

from onboard.agent_rx import AgentReceive


class _Worker(AgentReceive):
    """The worker's own state only; what it applies is recorded (the Zenoh declarations behind
    ``_apply_subscriptions`` are tested by the runs that fly through new sensors)."""

    def __init__(self):
        self._sub_queue = queue.Queue()
        self.stop_evt = threading.Event()
        self.applied = []
        self.busy = threading.Event()
        self.release = threading.Event()

    def _apply_subscriptions(self, scope, want):
        self.applied.append(want)
        self.busy.set()
        self.release.wait(5.0)


def _voluntary_switches(native_id: int) -> int:
    with open(f"/proc/self/task/{native_id}/status") as f:
        line = next(ln for ln in f if ln.startswith("voluntary_ctxt_switches"))
    return int(line.split()[1])


def test_the_subscription_worker_applies_the_newest_target_sleeps_idle_and_ends_on_none():
    w = _Worker()
    th = threading.Thread(target=w._subscription_worker, args=(None,), daemon=True)
    th.start()
    w._sub_queue.put({1})
    assert w.busy.wait(5.0)
    for want in ({2}, {3}, {4}):  # queued while the first is applied: only the newest counts
        w._sub_queue.put(want)
    w.release.set()
    deadline = time.monotonic() + 5.0
    while len(w.applied) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert w.applied == [{1}, {4}]
    time.sleep(0.1)
    before = _voluntary_switches(th.native_id)
    time.sleep(1.0)  # idle: a worker that polled every 0.2 s woke five times meanwhile
    assert _voluntary_switches(th.native_id) - before <= 1
    w.stop_evt.set()  # the flag alone does not end it: the exit's None does
    w._sub_queue.put(None)
    th.join(2.0)
    assert not th.is_alive()


class _Scope:
    """Stands in for the agent's bus (the Zenoh declarations are not what is tested here)."""

    def __init__(self):
        self.declared = []

    def subscriber(self, key, cls, handler):
        self.declared.append(key)
        return key

    def release(self, sub):
        pass


def test_ensure_subscribed_keeps_every_sensor_the_next_ticks_need_on_any_walk():
    """Along a random walk at up to top speed, every channel within r_s plus three ticks of
    travel is subscribed after each call, though most calls do no work (the set is kept until
    the UAV has moved a tick's travel), and the worker, which releases what its newest target
    does not want, never drops one of them."""
    import numpy as np

    from onboard.agent import Agent, AgentOptions
    from sprayswarm.config import load_mission

    m = load_mission(Path(__file__).resolve().parent.parent / "config/paper/consensus.toml", ["sensors.transport=per_sensor"])
    a = Agent(m, 1, AgentOptions(router=["tcp/127.0.0.1:9"]))
    scope = _Scope()
    rng = np.random.default_rng(7)
    speed = min(m.vehicle_model.max_speed_mps, a.params.max_speed_mps)
    step = speed * a.period
    xy = np.array([0.5, 0.5])
    recomputed = 0
    for _ in range(300):
        xy = np.clip(xy + rng.uniform(-1, 1, 2) * step / np.sqrt(2), 0.0, 1.0)
        before = a._ensured_at
        a._ensure_subscribed(scope, xy)
        recomputed += a._ensured_at is not before
        a._apply_subscriptions(scope, set())  # the worker, wanting nothing: only must-keeps stay
        d = np.hypot(*(a.sensor_xy - xy).T)
        need = a._channels_within(d, a.params.r_s + 3.0 * step)
        assert need <= a.subscribed(), sorted(need - a.subscribed())
    assert 0 < recomputed < 300
