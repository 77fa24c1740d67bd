"""Lossy links: seeded drops, duplicates and delays of the Zenoh samples every agent receives
and of the MAVLink frames between every mock and its agent, both ways (``[link_faults]``).
Real processes in real time. Whatever the rate, the spray budgets and the geofence hold."""

import re

import numpy as np
import pytest

from ground_station.mission_run import RunOptions, run_mission, with_free_ports
from onboard.linkfaults import SampleFaults
from sim_bridge.faults import FaultError, Faults
from sprayswarm.config import ConfigError, load_mission

from benchmarks.faults import CONSENSUS, LOSS_RATES


@pytest.mark.parametrize("rate", LOSS_RATES)
def test_budgets_and_geofence_hold_at_every_loss_rate(tmp_path, rate):
    """A swarm budget k_s and a tank on every UAV; ``rate`` of everything lost, rate/4 delayed
    and rate/4 duplicated. The swarm never sprays more than k_s, no UAV more than its tank, no
    UAV leaves the geofence, and the faults really happened (each agent counts them)."""
    k_s, tank, margin = 3.0, 1.2, 0.05
    m = load_mission(CONSENSUS, [
        "run.agent_hosts=per_vehicle",  # each agent logs (and counts) its own faults
        "run.clock=realtime", "run.duration_s=3.0", f"run.seed={int(rate * 100)}", "sensors.transport=tiles",
        "spray.budget=swarm", f"spray.k_s={k_s}", "spray.max_rate=4.0", f"control.geofence_margin_m={margin}",
        f"link_faults.zenoh_drop={rate}", f"link_faults.mavlink_drop={rate}",
        f"link_faults.zenoh_duplicate={rate / 4}", f"link_faults.mavlink_duplicate={rate / 4}",
        f"link_faults.zenoh_delay={rate / 4}", f"link_faults.mavlink_delay={rate / 4}"])
    m = with_free_ports(m.model_copy(update={"vehicles": [v.model_copy(update={"tank_capacity": tank})
                                                          for v in m.vehicles]}))
    res = run_mission(m, RunOptions(out=tmp_path))
    assert len(res.ticks) == 30
    sprayed = np.asarray(res.spray_total)
    assert sprayed.sum() <= k_s * (1 + 1e-9) and sprayed.max() <= tank + 1e-9, sprayed
    pos = np.array([r.pos for r in res.ticks] + [res.final_pos])
    w, h = m.domain.width_m, m.domain.height_m
    assert pos.min() >= margin - 1e-6 and pos[..., 0].max() <= w - margin + 1e-6 and pos[..., 1].max() <= h - margin + 1e-6
    logs = [(tmp_path / "logs" / f"agent{v}.log").read_text() for v in m.vehicle_ids]
    if rate > 0:
        assert all("link faults: {" in t and "'drop'" in t for t in logs), "no agent counted its faults"
    assert not any("Traceback" in t for t in logs)


def test_a_lost_clock_tick_is_run_on_its_readings(tmp_path):
    """Half of every agent's Zenoh samples are lost, the ClockTicks among them: an agent that
    has a tick's readings but not its ClockTick runs the tick on them (30 % of a period after
    they came), so it still runs nearly every tick. Without that it ran about half of them."""
    m = with_free_ports(load_mission(CONSENSUS, [
        "run.agent_hosts=per_vehicle", "run.clock=realtime", "run.duration_s=3.0", "run.seed=7",
        "sensors.transport=tiles", "link_faults.zenoh_drop=0.5"]))
    res = run_mission(m, RunOptions(out=tmp_path))
    assert len(res.ticks) == 30
    for v in m.vehicle_ids:
        log_v = (tmp_path / "logs" / f"agent{v}.log").read_text()
        got = re.search(r"mission ticks run: (\d+) \((\d+) on their readings alone", log_v)
        assert got, log_v
        run, stand_in = int(got.group(1)), int(got.group(2))
        # 27-30 of 30 on an idle machine, 26 seen in a loaded `make test` (real time: a tick
        # whose readings come late is missed too); without the stand-in about 15
        assert stand_in >= 3 and run >= 24, (v, run, stand_in)
        assert "Traceback" not in log_v


def test_sample_faults_are_seeded_and_counted():
    """The same seed drops, delays and duplicates the same samples; each outcome is counted."""
    class S:
        def __init__(self, i):
            self.key_expr, self.payload = f"k/{i}", type("P", (), {"to_bytes": lambda self, i=i: bytes([i % 256])})()

    def run(seed):
        got = []
        f = SampleFaults(drop=0.2, duplicate=0.1, delay=0.1, delay_s=0.01, seed=seed)
        cb = f.wrap(lambda s: got.append(str(s.key_expr)))
        cb(S(-1))  # inert before the mission clock starts
        f.start()
        for i in range(2000):
            cb(S(i))
        import time

        time.sleep(0.1)
        f.stop()
        return got, dict(f.counts)

    a, ca = run(7)
    b, cb_ = run(7)
    assert sorted(a) == sorted(b) and ca == cb_
    assert a[0] == "k/-1" and abs(ca["drop"] / 2000 - 0.2) < 0.04 and ca["duplicate"] > 100 and ca["delay"] > 100
    assert len(a) == 1 + 2000 - ca["drop"] + ca["duplicate"]


def test_bad_fault_settings_are_one_line_errors(tmp_path):
    with pytest.raises(FaultError, match="duplicate_in: expected a probability"):
        Faults(duplicate_in=1.5)
    with pytest.raises(ValueError, match="zenoh_drop \\+ zenoh_duplicate \\+ zenoh_delay must be < 1"):
        SampleFaults(drop=0.5, duplicate=0.3, delay=0.3)
    with pytest.raises(ConfigError, match="link_faults.zenoh_drop"):
        load_mission(CONSENSUS, ["link_faults.zenoh_drop=1.5"])
