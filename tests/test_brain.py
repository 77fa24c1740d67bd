"""The agent's brain: it runs the controller on only what one UAV received, and degrades
gracefully when a neighbour or a sensor is missing."""

import dataclasses
import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.brain import Brain, Knowledge
from onboard.control import CONTROLLERS, ControlParams, adjacency_from_range, cell_stats
from sprayswarm import layout, wire
from sprayswarm.config import load_mission

REPO = Path(__file__).resolve().parent.parent


def _setup(rng):
    m = load_mission(REPO / "config/paper/consensus.toml")
    sensors = layout.sensor_positions(m)
    values = np.exp(-((sensors - [0.7, 0.3]) ** 2).sum(1) / 0.02) * 50 + rng.uniform(0, 0.1, len(sensors))
    pos = np.array([[0.3, 0.3], [0.35, 0.62], [0.62, 0.35], [0.64, 0.63]])
    return m, sensors, values, pos


def _messages(m, pos, stats, params):
    states = {v: wire.UavState(v, 3, 0.3, *pos[i], 10.0, 0.0, 0.0) for i, v in enumerate(m.vehicle_ids)}
    cells = {v: wire.UavCell(v, 3, 0.3, float(stats.p_total[i]), *map(float, stats.centroid[i]),
                             float(stats.mean_rho[i]), bool(stats.p_total[i] > params.k_a), 0.0)
             for i, v in enumerate(m.vehicle_ids)}
    return states, cells


def test_brain_row_equals_the_swarm_plan(rng):
    m, sensors, values, pos = _setup(rng)
    params = ControlParams.from_mission(m)
    area = layout.sensor_area_m2(m)
    stats = cell_stats(sensors, values, pos, params.r_s, area)
    ref = CONTROLLERS["consensus"](params, np.array(m.vehicle_ids), pos, np.zeros((4, 2)), stats,
                                   adjacency_from_range(pos, params.comm_range_m), np.zeros(4))
    states, cells = _messages(m, pos, stats, params)
    for i, vid in enumerate(m.vehicle_ids):
        brain = Brain(m, vid, sensors, area, params)
        others = {v: pos[j] for j, v in enumerate(m.vehicle_ids) if v != vid}
        c = brain.cell(pos[i], others, values)
        p = brain.plan(pos[i], np.zeros(2), c, 0.0, states, cells)
        np.testing.assert_allclose(p.setpoint, ref.setpoint[i], rtol=0, atol=1e-12)
        assert p.spray_rate == ref.spray_rate[i] and p.in_area == bool(ref.in_area[i])


def test_missing_neighbour_and_missing_sensors_degrade_gracefully(rng):
    m, sensors, values, pos = _setup(rng)
    params = ControlParams.from_mission(m)
    area = layout.sensor_area_m2(m)
    stats = cell_stats(sensors, values, pos, params.r_s, area)
    states, cells = _messages(m, pos, stats, params)
    brain = Brain(m, 1, sensors, area, params)
    del cells[3]  # the leader's cell never arrived
    holes = values.copy()
    holes[rng.choice(len(values), 300, replace=False)] = np.nan  # and many sensors are silent
    c = brain.cell(pos[0], {v: pos[v - 1] for v in (2, 3, 4)}, holes)
    p = brain.plan(pos[0], np.zeros(2), c, 0.0, states, cells)
    assert np.all(np.isfinite(p.setpoint)) and np.isfinite(p.spray_rate) and p.spray_rate >= 0
    assert 0 <= p.setpoint[0] <= 1 and 0 <= p.setpoint[1] <= 1
    # with nothing at all received it holds its position
    alone = brain.plan(pos[0], np.zeros(2), brain.cell(pos[0], {}, np.full(len(sensors), np.nan)), 0.0, {}, {})
    np.testing.assert_allclose(alone.setpoint, pos[0]) and alone.spray_rate == 0.0


def test_knowledge_waits_return_what_is_missing():
    know = Knowledge(10)
    t = threading.Timer(0.1, lambda: know.state(wire.UavState(2, 5, 0.5, 0, 0, 0, 0, 0), time.monotonic()))
    t.start()
    assert know.wait_for("state", {2}, 5, timeout_s=5.0) == set()
    assert know.wait_for("state", {2, 3}, 5, timeout_s=0.2) == {3}
    know.batch(wire.SensorBatch(5, 0.5, 0, (1, 4), (2.0, 3.0)), time.monotonic())
    assert list(know.wait_readings(np.array([1, 4, 7]), 5, timeout_s=0.1)) == [7]
    snap = know.sensor_snapshot(5, 0.5, 1.0)
    assert snap[1] == 2.0 and snap[4] == 3.0 and np.isnan(snap[7])


def test_one_tile_handed_to_knowledges_of_different_sizes():
    """A host hands one decoded tile to each agent in turn (converted once): each keeps only the
    ids of its own mission's sensors, and a new tile replaces the cached one."""
    small, big, again = Knowledge(5), Knowledge(10), Knowledge(10)
    b = wire.SensorBatch(3, 0.3, 0, (1, 7, 4), (1.5, 7.5, 4.5))
    for k in (big, small, again):
        k.batch(b, 0.0)
    assert small.sensor_snapshot(3, 0.3, 1.0)[[1, 4]].tolist() == [1.5, 4.5]
    for k in (big, again):
        assert k.sensor_snapshot(3, 0.3, 1.0)[[1, 4, 7]].tolist() == [1.5, 4.5, 7.5]
    again.batch(wire.SensorBatch(4, 0.4, 0, (7,), (9.0,)), 0.0)
    assert again.sensor_snapshot(4, 0.4, 1.0)[7] == 9.0 and big.sensor_snapshot(4, 0.4, 1.0)[7] != 9.0


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 9), on_grid=st.booleans(), holes=st.floats(0.0, 0.9),
       comm_range_m=st.sampled_from([math.inf, 0.4]))
def test_brain_cell_on_its_own_sensors_equals_the_whole_grid_bit_for_bit(seed, n, on_grid, holes, comm_range_m):
    """The brain computes its cell on the sensors within r_s of itself only; its row must be
    the one the whole grid gives (readings outside r_s masked), to the last bit, ties included
    (UAVs on sensor points and on each other's bisectors), over the UAVs in communication range."""
    rng = np.random.default_rng(seed)
    m = load_mission(REPO / "config/paper/consensus.toml")
    sensors = layout.sensor_positions(m)
    params = dataclasses.replace(ControlParams.from_mission(m), comm_range_m=comm_range_m)
    area = layout.sensor_area_m2(m)
    pos = sensors[rng.choice(len(sensors), n)] if on_grid else rng.uniform(0, 1, (n, 2))
    values = rng.exponential(1.0, len(sensors))
    values[rng.random(len(sensors)) < holes] = np.nan
    ids = list(m.vehicle_ids) + list(range(5, 5 + max(0, n - 4)))
    for i in range(n):
        brain = Brain(m.model_copy(update={"vehicles": [m.vehicles[0].model_copy(update={"id": v}) for v in ids[:n]]}),
                      ids[i], sensors, area, params)
        others = {ids[j]: pos[j] for j in range(n) if j != i}
        got = brain.cell(pos[i], others, values).stats_row
        in_range = [ids[j] for j in range(n) if j != i and np.hypot(*(pos[j] - pos[i])) <= comm_range_m]
        assert sorted(brain.neighbours(pos[i], others)) == sorted(in_range)
        kept, kpos = brain._local_rows(pos[i], {v: others[v] for v in in_range})
        near = np.hypot(*(sensors - pos[i]).T) <= params.r_s * (1 + 1e-9) + 1e-12
        full = cell_stats(sensors, np.where(near, values, np.nan), kpos, params.r_s, area)
        me = kept.index(ids[i])
        for f in ("mass", "p_total", "mean_rho", "count", "centroid"):
            assert np.array_equal(getattr(got, f)[0], getattr(full, f)[me]), f


@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_sensors=st.integers(1, 300), mesh=st.booleans(),
       where=st.sampled_from(["uniform", "on_sensor", "strip_edge"]), scale=st.sampled_from([1.0, 3.0]))
def test_near_sensors_tests_only_a_strip_and_finds_exactly_those_within_r_s(seed, n_sensors, mesh, where, scale):
    """near_sensors searches the strip of sensors within r_s east or west of the UAV; it must
    return exactly the indices, ascending, that testing every sensor gives, on a mesh (many
    equal east coordinates) or scattered, with the UAV anywhere, on a sensor, or r_s east of one;
    on a domain 1 m wide (the paper's: every sensor is tested) and 3 m wide (the strip)."""
    rng = np.random.default_rng(seed)
    m = load_mission(REPO / "config/paper/consensus.toml")
    params = ControlParams.from_mission(m)
    if mesh:
        k = max(1, int(np.sqrt(n_sensors)))
        g = (np.arange(k) + 0.5) / k * scale
        sensors = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    else:
        sensors = rng.uniform(0.0, scale, (n_sensors, 2))
    brain = Brain(m, 1, sensors, 1.0, params)
    for _ in range(5):
        if where == "uniform":
            own = rng.uniform(-0.1, scale + 0.1, 2)
        else:
            own = sensors[rng.integers(len(sensors))].copy()
            if where == "strip_edge":
                own[0] += params.r_s * rng.choice([-1.0, 1.0])
        want = np.flatnonzero(np.hypot(*(sensors - own).T) <= params.r_s * (1 + 1e-9) + 1e-12)
        got = brain.near_sensors(own)
        assert got.tolist() == want.tolist()


@pytest.mark.parametrize("gap", [2.0, 2.0 * (1 - 1e-6), 1.99])
def test_a_uav_2_r_s_away_still_takes_the_sensor_it_is_nearer_to_or_ties(gap):
    """The cell leaves out the UAVs farther than 2 r_s: one just inside that distance (or at it,
    tying for the sensor half-way, which goes to the lower id) must still take the sensor from
    this UAV's cell, as in the whole grid."""
    m = load_mission(REPO / "config/paper/consensus.toml")
    params = dataclasses.replace(ControlParams.from_mission(m), r_s=0.125)
    own, other = np.array([0.25, 0.5]), np.array([0.25 + gap * 0.125, 0.5])
    sensors = np.array([[0.375, 0.5], [0.25, 0.5], [0.3, 0.55]])  # the half-way sensor, two of its own
    values = np.array([4.0, 1.0, 2.0])
    ids = [m.vehicle_ids[0], m.vehicle_ids[1]]  # the other UAV has the lower id: a tie goes to it
    brain = Brain(m, ids[1], sensors, 0.01, params)
    got = brain.cell(own, {ids[0]: other}, values).stats_row
    full = cell_stats(sensors, values, np.array([other, own]), params.r_s, 0.01)
    for f in ("mass", "p_total", "mean_rho", "count", "centroid"):
        assert np.array_equal(getattr(got, f)[0], getattr(full, f)[1]), f
    assert got.count[0] == 2  # the half-way sensor is the other UAV's
