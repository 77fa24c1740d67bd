"""Consensus terms and the consensus-CVT controller (paper Section 4, explicit (5.1))."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.control import (
    CONTROLLERS,
    CellStats,
    ControlParams,
    Mode,
    adjacency_from_range,
    cell_stats,
    consensus_command,
    in_range_of,
    plan_consensus,
    rendezvous_command,
    strongest_in_reach,
)
from tests.control_helpers import _strict_fp, paper_sensors  # noqa: F401 (fixture)


PAPER_POS = np.array([[0.33, 0.33], [0.33, 0.66], [0.66, 0.33], [0.66, 0.66]])
# The paper's Section 5 matrices, as printed; rows/columns = vehicles #1..#4.
L1_A = np.array([[-1, 0, 1, 0], [0, -1, 1, 0], [0, 0, -1, 0], [0, 0, 1, -1]], dtype=float)
L2_A = np.array([[0, 0, 0, 0], [0, 0, 0, 0], [0, 0, -1, 0], [0, 0, 0, 0]], dtype=float)
L1_B = np.array([[-1, 1, 1, 1], [0, -1, 0, 0], [0, 0, -1, 0], [0, 0, 0, -1]], dtype=float)
L2_B = np.array([[0, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 0], [0, 0, 0, -1]], dtype=float)


def free(**kw) -> ControlParams:
    base = dict(algorithm="consensus", max_speed_mps=math.inf, max_accel_mps2=math.inf, domain=(100.0, 100.0))
    base.update(kw)
    return ControlParams(**base)


def manual_stats(centroid, p_total, mass=None) -> CellStats:
    centroid = np.asarray(centroid, dtype=float)
    n = len(centroid)
    p_total = np.asarray(p_total, dtype=float)
    return CellStats(
        mass=np.ones(n) if mass is None else np.asarray(mass, dtype=float),
        p_total=p_total, mean_rho=np.zeros(n), count=np.ones(n, dtype=np.int64), centroid=centroid,
    )


# --- basic consensus (4.2) -------------------------------------------------------------


def test_laplacian_consensus_converges_to_the_average_at_the_analytic_rate():
    """Euler steps of (4.2) on a connected undirected path graph: the average is invariant and
    the disagreement shrinks at least as fast as max(|1 - dt λ2|, |1 - dt λn|) per step."""
    n, k, dt = 6, 1.3, 0.1
    adj = np.zeros((n, n), dtype=bool)
    idx = np.arange(n - 1)
    adj[idx, idx + 1] = adj[idx + 1, idx] = True
    w = k * adj
    lap = np.diag(w.sum(axis=1)) - w
    lam = np.sort(np.linalg.eigvalsh(lap))
    rate = max(abs(1 - dt * lam[1]), abs(1 - dt * lam[-1]))
    assert rate < 1
    rng = np.random.default_rng(0)
    p = rng.random((n, 2)) * 10
    mean0 = p.mean(axis=0)
    dis0 = np.linalg.norm(p - mean0)
    for step in range(1, 801):
        p = p + dt * consensus_command(p, w)
        np.testing.assert_allclose(p.mean(axis=0), mean0, rtol=1e-13)
        assert np.linalg.norm(p - mean0) <= dis0 * rate**step * (1 + 1e-9) + 1e-12
    np.testing.assert_allclose(p, np.broadcast_to(mean0, p.shape), atol=1e-6)


def test_consensus_command_formula():
    rng = np.random.default_rng(1)
    p = rng.random((5, 2))
    w = rng.random((5, 5)) * (rng.random((5, 5)) < 0.6)
    u = consensus_command(p, w)
    for i in range(5):
        ref = -sum(w[i, j] * (p[i] - p[j]) for j in range(5) if j != i)
        np.testing.assert_allclose(u[i], ref, rtol=1e-13, atol=1e-15)


def test_rendezvous_toward_a_fixed_leader_is_geometric():
    """Followers of a static leader: |p_i - p_L| shrinks by exactly (1 - k_c dt) per tick."""
    prm = free(k_c=2.0, dt_s=0.1, k_a=0.5, k_p=0.0)
    pos = np.array([[50.0, 50.0], [10.0, 20.0], [90.0, 80.0], [30.0, 95.0]])
    p_total = np.array([1.0, 0.0, 0.0, 0.0])  # vehicle 0 leads
    d0 = np.linalg.norm(pos[1:] - pos[0], axis=1)
    adj = ~np.eye(4, dtype=bool)
    vel = np.zeros((4, 2))
    for step in range(1, 60):
        plan = plan_consensus(prm, np.arange(4), pos, vel, manual_stats(pos, p_total), adj, np.zeros(4))
        assert list(plan.mode) == [Mode.LEADER, Mode.FOLLOW, Mode.FOLLOW, Mode.FOLLOW]
        pos, vel = plan.setpoint, plan.velocity
        np.testing.assert_allclose(np.linalg.norm(pos[1:] - pos[0], axis=1), d0 * 0.8**step, rtol=1e-9)
    np.testing.assert_array_equal(pos[0], [50.0, 50.0])


def test_multi_leader_follower_goes_to_the_leaders_average():
    prm = free(k_c=1.0, dt_s=0.1, k_a=0.5, k_p=0.0)
    pos = np.array([[20.0, 20.0], [60.0, 40.0], [5.0, 90.0]])
    p_total = np.array([1.0, 1.0, 0.0])
    adj = ~np.eye(3, dtype=bool)
    adj[0, 1] = adj[1, 0] = False  # the leaders do not hear each other (else both go to id 4)
    vel = np.zeros((3, 2))
    for _ in range(200):
        plan = plan_consensus(prm, np.array([4, 9, 2]), pos, vel, manual_stats(pos, p_total), adj, np.zeros(3))
        pos, vel = plan.setpoint, plan.velocity
    np.testing.assert_allclose(pos[2], [40.0, 30.0], atol=1e-6)


def test_followers_close_in_on_a_leader_through_the_sensed_plume():
    """Full loop with cell_stats on a static plume: the in-area UAV is the leader, the others
    follow and their distance to it decreases every tick."""
    s = paper_sensors()
    rho = 50.0 * np.exp(-((s[:, 0] - 0.8) ** 2 + (s[:, 1] - 0.2) ** 2) / 0.002)
    prm = ControlParams(algorithm="consensus", k_p=1.0, k_c=1.0, dt_s=0.1, k_a=0.05, r_s=0.2,
                        max_speed_mps=0.5, max_accel_mps2=5.0)
    pos = PAPER_POS.copy()
    vel = np.zeros_like(pos)
    ids = np.array([1, 2, 3, 4])
    adj = adjacency_from_range(pos, math.inf)
    dist = np.linalg.norm(pos - pos[2], axis=1)
    for _ in range(25):
        cs = cell_stats(s, rho, pos, prm.r_s, 1.0 / len(s), ids=ids)
        plan = plan_consensus(prm, ids, pos, vel, cs, adj, np.zeros(4))
        assert plan.in_area[2] and plan.mode[2] == Mode.LEADER
        pos, vel = plan.setpoint, plan.velocity
        new = np.linalg.norm(pos - pos[2], axis=1)
        followers = ~plan.in_area
        assert followers.any()
        assert (new[followers] < dist[followers]).all()
        dist = new


def test_nothing_detected_is_plain_cvt():
    prm = free(k_a=1.0, k_p=0.5)
    pos = PAPER_POS * 100
    c = pos + 3.0
    p_total = np.array([0.2, 0.0, 0.9, 0.1])
    adj = ~np.eye(4, dtype=bool)
    plan = plan_consensus(prm, np.arange(4), pos, np.zeros((4, 2)), manual_stats(c, p_total), adj, np.zeros(4))
    ref = CONTROLLERS["cvt"](prm, np.arange(4), pos, np.zeros((4, 2)), manual_stats(c, p_total), adj, np.zeros(4))
    np.testing.assert_array_equal(plan.setpoint, ref.setpoint)
    assert (plan.mode == Mode.CVT).all() and not plan.in_area.any()


def test_follower_without_leader_neighbours_uses_cvt():
    prm = free(k_a=0.5, k_p=1.0, k_c=3.0)
    pos = np.array([[10.0, 10.0], [12.0, 10.0], [80.0, 80.0]])
    c = pos + [[1.0, 0.0], [0.0, 0.0], [0.0, -2.0]]
    adj = adjacency_from_range(pos, 5.0)  # 2 hears nobody
    plan = plan_consensus(prm, np.arange(3), pos, np.zeros((3, 2)),
                          manual_stats(c, [1.0, 0.0, 0.0]), adj, np.zeros(3))
    assert list(plan.mode) == [Mode.LEADER, Mode.FOLLOW, Mode.CVT]
    np.testing.assert_allclose(plan.velocity[2], [0.0, -2.0])
    np.testing.assert_allclose(plan.velocity[1], 3.0 * (pos[0] - pos[1]))


# --- leaders (4.6) ---------------------------------------------------------------------


def test_leader_is_drawn_to_the_strongest_uav_in_reach():
    prm = free(k_a=0.5, k_p=0.8, k_c=0.3)
    pos = np.array([[10.0, 10.0], [30.0, 10.0], [10.0, 40.0], [70.0, 70.0]])
    c = pos + [[1.0, 2.0], [-1.0, 0.5], [0.0, 0.0], [2.0, 2.0]]
    p_total = np.array([1.0, 5.0, 0.1, 9.0])
    adj = ~np.eye(4, dtype=bool)
    adj[:3, 3] = adj[3, :3] = False  # 3 is out of reach of 0..2
    plan = plan_consensus(prm, np.arange(4), pos, np.zeros((4, 2)), manual_stats(c, p_total), adj, np.zeros(4))
    np.testing.assert_allclose(plan.velocity[0], -0.8 * (pos[0] - c[0]) - 0.3 * (pos[0] - pos[1]))
    np.testing.assert_allclose(plan.velocity[1], -0.8 * (pos[1] - c[1]))  # strongest: pure CVT
    np.testing.assert_allclose(plan.velocity[3], -0.8 * (pos[3] - c[3]))  # alone
    assert plan.mode[2] == Mode.FOLLOW


def test_strongest_tie_goes_to_lowest_id_whatever_the_order():
    p_total = np.array([3.0, 3.0, 1.0])
    adj = ~np.eye(3, dtype=bool)
    assert list(strongest_in_reach(np.array([5, 2, 9]), p_total, adj)) == [1, 1, 1]
    assert list(strongest_in_reach(np.array([2, 5, 9]), p_total, adj)) == [0, 0, 0]


def test_rendezvous_has_leader_flag():
    pos = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    adj = adjacency_from_range(pos, 1.0)
    u, has = rendezvous_command(pos, adj, np.array([True, False, False]), 2.0)
    assert list(has) == [False, True, False]
    np.testing.assert_allclose(u, [[0, 0], [-2.0, 0], [0, 0]])


# --- explicit topology (5.1) -----------------------------------------------------------


def explicit_params(**kw) -> ControlParams:
    return free(
        k_a=0.5, k_p=0.7, k_c=5.0, vehicle_order=(1, 2, 3, 4),
        explicit_topology=(
            {"inside": {3}, "L1": L1_A, "L2": L2_A},
            {"inside": {1, 3, 4}, "L1": L1_B, "L2": L2_B},
        ),
        **kw,
    )


def test_explicit_topology_reproduces_paper_first_matrices():
    prm = explicit_params()
    rng = np.random.default_rng(3)
    pos = PAPER_POS.copy()
    cbar = pos + rng.normal(scale=0.05, size=(4, 2))
    p_total = np.array([0.1, 0.0, 2.0, 0.3])  # only #3 inside
    adj = ~np.eye(4, dtype=bool)
    ids = np.array([1, 2, 3, 4])
    plan = plan_consensus(prm, ids, pos, np.zeros((4, 2)), manual_stats(cbar, p_total), adj, np.zeros(4))
    expected = 0.7 * (L1_A @ pos - L2_A @ cbar)
    np.testing.assert_allclose(plan.velocity, expected, rtol=1e-14, atol=1e-16)
    assert (plan.mode == Mode.EXPLICIT).all()
    # rows in another order map through ids/vehicle_order
    perm = np.array([2, 0, 3, 1])
    plan_p = plan_consensus(prm, ids[perm], pos[perm], np.zeros((4, 2)),
                            manual_stats(cbar[perm], p_total[perm]), adj, np.zeros(4))
    np.testing.assert_allclose(plan_p.velocity, expected[perm], rtol=1e-14, atol=1e-16)


def test_explicit_topology_second_matrices_and_fallbacks():
    prm = explicit_params()
    pos = PAPER_POS.copy()
    cbar = pos + 0.01
    ids = np.array([1, 2, 3, 4])
    adj = ~np.eye(4, dtype=bool)
    p_total = np.array([1.0, 0.0, 2.0, 0.9])  # #1, #3, #4 inside
    plan = plan_consensus(prm, ids, pos, np.zeros((4, 2)), manual_stats(cbar, p_total), adj, np.zeros(4))
    np.testing.assert_allclose(plan.velocity, 0.7 * (L1_B @ pos - L2_B @ cbar), rtol=1e-14, atol=1e-16)

    # an in-area set with no entry: the derived graph
    derived = free(k_a=0.5, k_p=0.7, k_c=5.0)
    p_other = np.array([1.0, 1.0, 2.0, 0.0])
    got = plan_consensus(prm, ids, pos, np.zeros((4, 2)), manual_stats(cbar, p_other), adj, np.zeros(4))
    ref = plan_consensus(derived, ids, pos, np.zeros((4, 2)), manual_stats(cbar, p_other), adj, np.zeros(4))
    np.testing.assert_array_equal(got.velocity, ref.velocity)
    assert Mode.EXPLICIT not in got.mode

    # a row that does not see the whole swarm falls back; the others keep the explicit law
    p_a = np.array([0.1, 0.0, 2.0, 0.3])
    adj2 = adj.copy()
    adj2[1, 3] = False
    got = plan_consensus(prm, ids, pos, np.zeros((4, 2)), manual_stats(cbar, p_a), adj2, np.zeros(4))
    ref = plan_consensus(derived, ids, pos, np.zeros((4, 2)), manual_stats(cbar, p_a), adj2, np.zeros(4))
    assert list(got.mode) == [Mode.EXPLICIT, Mode.FOLLOW, Mode.EXPLICIT, Mode.EXPLICIT]
    np.testing.assert_array_equal(got.velocity[1], ref.velocity[1])
    # and a problem missing a vehicle of vehicle_order never uses the matrices
    sub = [0, 2, 3]
    got = plan_consensus(prm, ids[sub], pos[sub], np.zeros((3, 2)), manual_stats(cbar[sub], p_a[sub]),
                         ~np.eye(3, dtype=bool), np.zeros(3))
    assert Mode.EXPLICIT not in got.mode


@settings(deadline=None, max_examples=200)
@given(pts=st.lists(st.tuples(st.integers(-1000, 1000), st.integers(-1000, 1000)), min_size=1, max_size=12),
       r=st.one_of(st.just(math.inf), st.integers(0, 800).map(lambda c: c / 400)), data=st.data())
def test_one_uavs_row_is_its_row_of_the_adjacency_bit_for_bit(pts, r, data):
    """The agent computes only its own row of the range graph: the same bits as the swarm's."""
    pos = np.array(pts, float) / 400
    i = data.draw(st.integers(0, len(pts) - 1))
    assert np.array_equal(in_range_of(pos, i, r), adjacency_from_range(pos, r)[i])
