"""Controller invariants: the locality contract, spray budgets and saturation, validation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.control import (
    CONTROLLERS,
    CellStats,
    ControlInputError,
    ControlParams,
    ControlParamsError,
    adjacency_from_range,
    cell_stats,
    neighbour_sum,
)
from onboard.control.ledger import ledger_step, per_tick_bound, swarm_bound
from tests.control_helpers import _strict_fp, paper_sensors  # noqa: F401 (fixture)


SENSORS = paper_sensors()


def plume(rng: np.random.Generator) -> np.ndarray:
    """A random smooth non-negative field on the sensors (sum of Gaussian bumps)."""
    rho = np.zeros(len(SENSORS))
    for _ in range(3):
        c = rng.random(2)
        w = 0.005 + 0.05 * rng.random()
        rho += 20 * rng.random() * np.exp(-((SENSORS - c) ** 2).sum(axis=1) / w)
    return rho


# --- locality contract -----------------------------------------------------------------


def sub_problem(rng, i, nb, ids, pos, vel, cs: CellStats, sprayed):
    """What agent i holds: itself as row 0, its neighbours after it. It knows its own
    adjacency row only; other rows, and the neighbours' velocities, masses, means and counts,
    are junk here (they must not matter for row 0)."""
    rows = np.concatenate([[i], nb]).astype(np.intp)
    m = len(rows)
    adj = rng.random((m, m)) < 0.5
    adj[0] = True
    adj[0, 0] = False
    junk = rng.random(m) * 7
    junk[0] = 0
    mine = lambda a: np.where(np.arange(m) == 0, a[rows], junk)  # noqa: E731
    stats = CellStats(
        mass=mine(cs.mass),
        p_total=cs.p_total[rows],
        mean_rho=mine(cs.mean_rho),
        count=np.where(np.arange(m) == 0, cs.count[rows], 3),
        centroid=cs.centroid[rows],
    )
    v = vel[rows].copy()
    v[1:] = rng.normal(size=(m - 1, 2))
    return ids[rows], pos[rows], v, stats, adj, sprayed[rows]


def row(plan, k):
    return (plan.setpoint[k], plan.velocity[k], plan.spray_rate[k], plan.in_area[k], plan.mode[k])


@settings(max_examples=120, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 10),
    algorithm=st.sampled_from(["cvt", "consensus"]),
    dynamics=st.sampled_from(["first_order", "second_order"]),
    budget_mode=st.sampled_from(["none", "per_uav", "swarm"]),
    comm=st.floats(0.05, 1.5),
    explicit=st.booleans(),
)
def test_row_depends_only_on_own_and_neighbour_rows(seed, n, algorithm, dynamics, budget_mode, comm, explicit):
    rng = np.random.default_rng(seed)
    ids = rng.permutation(50)[:n] + 1
    pos = rng.random((n, 2))
    vel = rng.normal(scale=0.2, size=(n, 2))
    r_s = 0.1 + 0.3 * rng.random()
    cs = cell_stats(SENSORS, plume(rng), pos, r_s, 1.0 / len(SENSORS), ids=ids)
    k_a = float(np.quantile(cs.p_total, rng.random()))  # a mix of inside / outside
    in_set = frozenset(int(v) for v in ids[cs.p_total > k_a])
    k_s = 0.5 + 5 * rng.random()
    extra = {}
    if explicit:
        order = tuple(int(v) for v in rng.permutation(ids))
        extra = dict(
            vehicle_order=order,
            explicit_topology=(
                {"inside": in_set, "L1": rng.normal(size=(n, n)), "L2": rng.normal(size=(n, n))},
                {"inside": frozenset(order) - in_set, "L1": np.eye(n), "L2": np.eye(n)},
            ) if in_set != frozenset(order) - in_set else (),
        )
    prm = ControlParams(
        algorithm=algorithm, dynamics=dynamics, dt_s=0.1, k_p=1 + rng.random(), k_d=rng.random(),
        k_c=rng.random() * 2, k_a=k_a, r_s=r_s, comm_range_m=comm, max_speed_mps=0.3 + rng.random(),
        max_accel_mps2=1 + 5 * rng.random(), domain=(1.0, 1.0), geofence_margin_m=0.02,
        k_pr=rng.random() * 3, max_spray_rate=rng.choice([math.inf, 0.5]), budget_mode=budget_mode,
        k_s=k_s, n_swarm=n, **extra,
    )
    sprayed = rng.random(n) * k_s / max(n - 1, 1)
    adj = adjacency_from_range(pos, comm)
    plan = CONTROLLERS[algorithm]
    full = plan(prm, ids, pos, vel, cs, adj, sprayed)
    for i in range(n):
        nb = np.nonzero(adj[i])[0]
        # neighbours in the order the full problem has them: bit-identical
        sub = sub_problem(rng, i, nb, ids, pos, vel, cs, sprayed)
        got = plan(prm, *sub)
        for a, b in zip(row(got, 0), row(full, i)):
            assert np.array_equal(a, b), (i, a, b)
        # its own row alone (`rows`, with its adjacency row only), as the agent plans: the same bits
        s_ids, s_pos, s_vel, s_stats, s_adj, s_sprayed = sub
        alone = plan(prm, s_ids, s_pos, s_vel, s_stats, s_adj[:1], s_sprayed, rows=np.array([0]))
        assert alone.setpoint.shape == (1, 2)
        for a, b in zip(row(alone, 0), row(full, i)):
            assert np.array_equal(a, b), (i, "rows", a, b)
        # neighbours in any order: equal to rounding
        got = plan(prm, *sub_problem(rng, i, rng.permutation(nb), ids, pos, vel, cs, sprayed))
        for a, b in zip(row(got, 0), row(full, i)):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 40), algorithm=st.sampled_from(["cvt", "consensus"]),
       budget_mode=st.sampled_from(["none", "per_uav", "swarm"]), ledger=st.booleans())
def test_any_rows_of_a_plan_are_those_rows_of_the_whole_plan(seed, n, algorithm, budget_mode, ledger):
    """``rows`` plans a subset in any order: each row bit for bit the whole plan's (up to 40
    UAVs, past the eight where numpy's pairwise sums would change the order of a one-row sum)."""
    rng = np.random.default_rng(seed)
    ids = rng.permutation(90)[:n] + 1
    pos = rng.random((n, 2))
    vel = rng.normal(scale=0.2, size=(n, 2))
    cs = cell_stats(SENSORS, plume(rng), pos, 0.2, 1.0 / len(SENSORS), ids=ids)
    k_a = float(np.quantile(cs.p_total, rng.random()))
    prm = ControlParams(algorithm=algorithm, dt_s=0.1, k_p=1.5, k_c=0.7, k_a=k_a, r_s=0.2, comm_range_m=0.5,
                        max_speed_mps=0.8, max_accel_mps2=4.0, domain=(1.0, 1.0), geofence_margin_m=0.02,
                        k_pr=2.0, max_spray_rate=0.5, budget_mode=budget_mode, k_s=3.0, n_swarm=n)
    sprayed = rng.random(n) * 3.0 / n
    bound = rng.random(n) * 3.0 if ledger else None
    adj = rng.random((n, n)) < rng.random()
    full = CONTROLLERS[algorithm](prm, ids, pos, vel, cs, adj, sprayed, swarm_sprayed=bound)
    rows = rng.permutation(n)[: rng.integers(1, n + 1)]
    part = CONTROLLERS[algorithm](prm, ids, pos, vel, cs, adj[rows], sprayed, swarm_sprayed=bound, rows=rows)
    for k, i in enumerate(rows):
        for a, b in zip(row(part, k), row(full, i)):
            assert np.array_equal(a, b), (i, a, b)


def test_neighbour_sum_is_sequential_in_row_order():
    """Each row's sum is the sequential one, for the whole mask and for one row asked alone."""
    rng = np.random.default_rng(0)
    for n in (3, 20, 150):
        mask = rng.random((n, n)) < 0.5
        v = rng.normal(size=n) * 10.0 ** rng.integers(-3, 3, size=n)
        got = neighbour_sum(mask, v)
        for i in range(n):
            acc = 0.0
            for j in range(n):
                if mask[i, j] and j != i:
                    acc += v[j]
            assert got[i] == acc
            assert neighbour_sum(mask[i:i + 1], v, rows=[i])[0] == acc


# --- spraying --------------------------------------------------------------------------


def manual_stats(pos, mean_rho) -> CellStats:
    n = len(pos)
    return CellStats(mass=np.ones(n), p_total=np.zeros(n), mean_rho=np.asarray(mean_rho, dtype=float),
                     count=np.ones(n, dtype=np.int64), centroid=pos.copy())


@settings(max_examples=100, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 8),
    budget_mode=st.sampled_from(["per_uav", "swarm"]),
    k_s=st.floats(1e-3, 50.0),
    dt=st.floats(0.01, 1.0),
    k_pr=st.floats(0.1, 10.0),
    saturate=st.booleans(),
    algorithm=st.sampled_from(["cvt", "consensus"]),
)
def test_spray_budget_is_never_exceeded(seed, n, budget_mode, k_s, dt, k_pr, saturate, algorithm):
    rng = np.random.default_rng(seed)
    max_rate = float(rng.uniform(0.1, 5.0)) if saturate else math.inf
    prm = ControlParams(algorithm=algorithm, dt_s=dt, k_pr=k_pr, max_spray_rate=max_rate,
                        budget_mode=budget_mode, k_s=k_s, n_swarm=n, k_a=1.0)
    pos = rng.random((n, 2))
    # per-UAV budgets hold on any graph; the swarm share needs everyone to see everyone
    adj = ~np.eye(n, dtype=bool) if budget_mode == "swarm" else rng.random((n, n)) < 0.5
    sprayed = np.zeros(n)
    for _ in range(300):
        mean_rho = rng.exponential(20.0 * k_s / dt, size=n) * (rng.random(n) < 0.8)
        plan = CONTROLLERS[algorithm](prm, np.arange(n), pos, np.zeros((n, 2)), manual_stats(pos, mean_rho),
                                      adj, sprayed)
        assert (plan.spray_rate >= 0).all() and (plan.spray_rate <= max_rate).all()
        sprayed = sprayed + plan.spray_rate * dt
        if budget_mode == "per_uav":
            assert (sprayed <= k_s * (1 + 1e-12)).all()
        else:
            assert sprayed.sum() <= k_s * (1 + 1e-12)
    if not saturate:  # the demand is huge: the budget gets used, not just respected
        used = sprayed.min() if budget_mode == "per_uav" else sprayed.sum()
        assert used >= 0.99 * k_s


@settings(max_examples=100, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(2, 8),
    k_s=st.floats(1e-2, 50.0),
    dt=st.floats(0.01, 1.0),
    max_rate=st.floats(0.1, 5.0),
    p_edge=st.floats(0.0, 1.0),
    algorithm=st.sampled_from(["cvt", "consensus"]),
)
def test_swarm_budget_with_the_ledger_holds_on_any_graph(seed, n, k_s, dt, max_rate, p_edge, algorithm):
    """Random, changing, possibly disconnected communication graphs and a huge demand: with
    each UAV's ledger bound the swarm total never exceeds k_s. Every bound is at least the true
    total, and equals it when every UAV hears every other."""
    rng = np.random.default_rng(seed)
    prm = ControlParams(algorithm=algorithm, dt_s=dt, k_pr=1e6, max_spray_rate=max_rate,
                        budget_mode="swarm", k_s=k_s, n_swarm=n, k_a=1.0)
    per_tick = per_tick_bound(max_rate, math.inf, dt, k_s, n)
    pos = rng.random((n, 2))
    ticks, totals = np.zeros((n, n), np.int64), np.zeros((n, n))
    sprayed = np.zeros(n)
    for k in range(200):
        full = k % 10 == 0
        adj = ~np.eye(n, dtype=bool) if full else rng.random((n, n)) < p_edge
        ticks, totals = ledger_step(ticks, totals, k, sprayed, adj)
        bound = np.array([swarm_bound(ticks[i], totals[i], k, per_tick) for i in range(n)])
        assert (bound >= sprayed.sum() * (1 - 1e-12)).all()
        if full:
            np.testing.assert_allclose(bound, sprayed.sum(), rtol=1e-12, atol=1e-12)
        mean_rho = rng.exponential(20.0, size=n)
        plan = CONTROLLERS[algorithm](prm, np.arange(n), pos, np.zeros((n, 2)), manual_stats(pos, mean_rho),
                                      adj, sprayed, swarm_sprayed=bound)
        sprayed = sprayed + plan.spray_rate * dt
        assert sprayed.sum() <= k_s * (1 + 1e-12)


def test_without_the_ledger_a_split_swarm_overspends():
    """Why the ledger: two UAVs that never hear each other each count only themselves, and
    together spray past the swarm budget; with their ledgers they stay within it."""
    prm = ControlParams(algorithm="cvt", dt_s=0.1, k_pr=1e6, max_spray_rate=5.0, budget_mode="swarm", k_s=1.0,
                        n_swarm=2, k_a=1.0)
    pos = np.array([[0.1, 0.1], [0.9, 0.9]])
    apart = np.zeros((2, 2), dtype=bool)
    for use_ledger in (False, True):
        ticks, totals, sprayed = np.zeros((2, 2), np.int64), np.zeros((2, 2)), np.zeros(2)
        for k in range(100):
            ticks, totals = ledger_step(ticks, totals, k, sprayed, apart)
            bound = np.array([swarm_bound(ticks[i], totals[i], k, per_tick_bound(5.0, math.inf, 0.1, 1.0, 2))
                              for i in range(2)]) if use_ledger else None
            plan = CONTROLLERS["cvt"](prm, np.arange(2), pos, np.zeros((2, 2)), manual_stats(pos, np.full(2, 9.0)),
                                      apart, sprayed, swarm_sprayed=bound)
            sprayed = sprayed + plan.spray_rate * 0.1
        assert (sprayed.sum() > 1.0 + 1e-9) != use_ledger, (use_ledger, sprayed)


def test_ledger_passes_news_on_one_hop_a_tick():
    """A line 0 - 1 - 2: UAV 0 hears of UAV 2's spray one tick late, through UAV 1."""
    line = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], dtype=bool)
    ticks, totals = np.zeros((3, 3), np.int64), np.zeros((3, 3))
    ticks, totals = ledger_step(ticks, totals, 1, np.array([0.1, 0.2, 0.3]), line)
    assert ticks[0].tolist() == [1, 1, 0] and totals[0].tolist() == [0.1, 0.2, 0.0]
    ticks, totals = ledger_step(ticks, totals, 2, np.array([0.4, 0.5, 0.6]), line)
    assert ticks[0].tolist() == [2, 2, 1] and totals[0].tolist() == [0.4, 0.5, 0.3]
    assert swarm_bound(ticks[0], totals[0], 2, 0.25) == pytest.approx(0.4 + 0.5 + 0.3 + 0.25)


def test_spray_law_3_5_with_saturation():
    pos = np.zeros((4, 2)) + 0.5
    mean = np.array([-1.0, 0.0, 0.3, 4.0])
    prm = ControlParams(algorithm="cvt", k_pr=2.0, max_spray_rate=2.0)
    plan = CONTROLLERS["cvt"](prm, np.arange(4), pos, np.zeros((4, 2)), manual_stats(pos, mean),
                              np.zeros((4, 4), dtype=bool), np.zeros(4))
    np.testing.assert_array_equal(plan.spray_rate, [0.0, 0.0, 0.6, 2.0])


def test_swarm_budget_share_counts_only_what_is_seen():
    prm = ControlParams(budget_mode="swarm", k_s=10.0, n_swarm=4, dt_s=0.5, k_pr=1e6)
    pos = np.random.default_rng(0).random((4, 2))
    sprayed = np.array([1.0, 2.0, 3.0, 0.5])
    adj = np.zeros((4, 4), dtype=bool)
    adj[0, 1] = adj[0, 2] = True  # 0 sees 1 and 2; 3 sees nobody
    plan = CONTROLLERS["consensus"](prm, np.arange(4), pos, np.zeros((4, 2)), manual_stats(pos, np.full(4, 5.0)),
                                    adj, sprayed)
    assert plan.spray_rate[0] == pytest.approx((10.0 - 6.0) / (4 * 0.5))
    assert plan.spray_rate[3] == pytest.approx((10.0 - 0.5) / (4 * 0.5))


# --- validation ------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kw,field",
    [
        (dict(algorithm="lloyd"), "algorithm"),
        (dict(dynamics="third_order"), "dynamics"),
        (dict(budget_mode="tank"), "budget_mode"),
        (dict(dt_s=0.0), "dt_s"),
        (dict(dt_s=math.nan), "dt_s"),
        (dict(k_p=-1.0), "k_p"),
        (dict(r_s=0.0), "r_s"),
        (dict(max_speed_mps=-2.0), "max_speed_mps"),
        (dict(domain=(1.0,)), "domain"),
        (dict(domain=(1.0, -1.0)), "domain.height_m"),
        (dict(geofence_margin_m=0.6), "geofence_margin_m"),
        (dict(n_swarm=0), "n_swarm"),
        (dict(vehicle_order=(1, 1)), "vehicle_order"),
        (dict(vehicle_order=(1, 2), explicit_topology=({"inside": {1}, "L1": np.eye(3), "L2": np.eye(3)},)),
         "explicit_topology[0].L1"),
        (dict(vehicle_order=(1, 2), explicit_topology=({"inside": {5}, "L1": np.eye(2), "L2": np.eye(2)},)),
         "explicit_topology[0].inside"),
        (dict(vehicle_order=(1, 2), explicit_topology=({"inside": {1}, "L1": np.eye(2)},)), "explicit_topology[0]"),
    ],
)
def test_params_validation_names_the_field(kw, field):
    with pytest.raises(ControlParamsError) as e:
        ControlParams(**kw)
    assert f"ControlParams.{field}" in str(e.value)
    assert "expected" in str(e.value) and "\n" not in str(e.value)


def test_plan_rejects_bad_inputs():
    prm = ControlParams()
    pos = np.zeros((2, 2)) + 0.5
    cs = manual_stats(pos, [0.0, 0.0])
    plan = CONTROLLERS["consensus"]
    adj = np.zeros((2, 2), dtype=bool)
    with pytest.raises(ControlInputError, match="ids"):
        plan(prm, np.array([1, 1]), pos, np.zeros((2, 2)), cs, adj, np.zeros(2))
    with pytest.raises(ControlInputError, match="adjacency"):
        plan(prm, np.array([1, 2]), pos, np.zeros((2, 2)), cs, adj.astype(int), np.zeros(2))
    with pytest.raises(ControlInputError, match="vel"):
        plan(prm, np.array([1, 2]), pos, np.zeros((3, 2)), cs, adj, np.zeros(2))
    with pytest.raises(ControlInputError, match="n_swarm"):
        plan(ControlParams(budget_mode="swarm", n_swarm=1), np.array([1, 2]), pos, np.zeros((2, 2)), cs, adj,
             np.zeros(2))
    with pytest.raises(ControlInputError, match=r"rows: expected distinct row indices in \[0, 2\)"):
        plan(prm, np.array([1, 2]), pos, np.zeros((2, 2)), cs, adj[:1], np.zeros(2), rows=[2])
    with pytest.raises(ControlInputError, match=r"adjacency: expected \(1, 2\) bool"):
        plan(prm, np.array([1, 2]), pos, np.zeros((2, 2)), cs, adj, np.zeros(2), rows=[0])


@settings(max_examples=100, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 8),
    budget_mode=st.sampled_from(["per_uav", "swarm"]),
    k_s=st.floats(1e-2, 50.0),
    dt=st.floats(0.01, 1.0),
    lease=st.floats(1.0, 4.0),
)
def test_a_real_time_spray_lease_keeps_the_budget_when_ticks_come_late(seed, n, budget_mode, k_s, dt, lease):
    """Real time: each command stays in force until the next tick's, which comes after a random
    time up to the lease (the agent stops the pump itself then). With ``spray_hold_s`` = the
    lease, the budget holds however late the ticks are; with the lockstep cap (one period per
    command) the same late ticks overspend it."""
    rng = np.random.default_rng(seed)
    hold = lease * dt
    kw = dict(algorithm="cvt", dt_s=dt, k_pr=1e6, budget_mode=budget_mode, k_s=k_s, n_swarm=n, k_a=1.0)
    adj = ~np.eye(n, dtype=bool)
    pos = rng.random((n, 2))
    stats = manual_stats(pos, np.full(n, 1e3))
    for prm, must_hold in ((ControlParams(spray_hold_s=hold, **kw), True), (ControlParams(**kw), False)):
        sprayed, over = np.zeros(n), False
        for _ in range(50):
            rate = CONTROLLERS["cvt"](prm, np.arange(n), pos, np.zeros((n, 2)), stats, adj, sprayed).spray_rate
            lasted = hold if not must_hold else rng.uniform(0.0, hold)  # the worst case for the lockstep cap
            sprayed = sprayed + rate * lasted
            spent = sprayed.max() if budget_mode == "per_uav" else sprayed.sum()
            over |= spent > k_s * (1 + 1e-9)
            if must_hold:
                assert not over, (spent, k_s)
        if not must_hold and lease > 1.05:
            assert over  # why the lease is needed
