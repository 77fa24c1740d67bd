"""CVT motion: laws (3.2)/(3.4), Lloyd-like convergence, speed/acceleration limits, geofence."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.control import (
    CONTROLLERS,
    CellStats,
    ControlParams,
    Mode,
    cell_stats,
    partition,
    plan_cvt,
    stopping_speed,
)
from sprayswarm.vehicle import VehicleParams, VehicleState, step

EPS = np.finfo(float).eps
from tests.control_helpers import _strict_fp, paper_sensors  # noqa: F401 (fixture)


def free_params(**kw) -> ControlParams:
    """CVT without limits or fence effects."""
    base = dict(algorithm="cvt", max_speed_mps=math.inf, max_accel_mps2=math.inf, r_s=math.inf, k_a=0.0)
    base.update(kw)
    return ControlParams(**base)


def stats_with_centroids(pos: np.ndarray, centroid: np.ndarray) -> CellStats:
    n = len(pos)
    return CellStats(
        mass=np.ones(n), p_total=np.zeros(n), mean_rho=np.zeros(n), count=np.ones(n, dtype=np.int64),
        centroid=np.asarray(centroid, dtype=float),
    )


def run_plan(params, pos, vel, stats, sprayed=None):
    n = len(pos)
    return CONTROLLERS[params.algorithm](
        params, np.arange(n), pos, vel, stats, ~np.eye(n, dtype=bool),
        np.zeros(n) if sprayed is None else sprayed,
    )


def cvt_cost(s, rho, pos) -> float:
    """Discrete (2.3): K = Σ_i Σ_{q ∈ V_i} ρ_q |q - p_i|²."""
    lab = partition(s, pos)
    d = s - pos[lab]
    return float((rho * (d * d).sum(axis=1)).sum())


# --- laws ------------------------------------------------------------------------------


def test_first_order_step_is_law_3_2():
    rng = np.random.default_rng(0)
    p = rng.random((5, 2))
    c = rng.random((5, 2))
    prm = free_params(k_p=0.7, dt_s=0.1)
    plan = run_plan(prm, p, rng.normal(size=(5, 2)), stats_with_centroids(p, c))
    np.testing.assert_allclose(plan.velocity, -0.7 * (p - c), rtol=1e-15, atol=1e-16)
    np.testing.assert_allclose(plan.setpoint, p + plan.velocity * 0.1, rtol=0, atol=1e-16)
    assert (plan.mode == Mode.CVT).all()


def test_second_order_step_is_law_3_4():
    rng = np.random.default_rng(1)
    p = rng.random((5, 2))
    c = rng.random((5, 2))
    v = rng.normal(size=(5, 2)) * 0.1
    prm = free_params(k_p=2.0, k_d=0.5, dt_s=0.05, dynamics="second_order", domain=(10.0, 10.0))
    plan = run_plan(prm, p + 4.0, v, stats_with_centroids(p + 4.0, c + 4.0))
    np.testing.assert_allclose(plan.velocity, v + (-2.0 * (p - c) - 0.5 * v) * 0.05, rtol=1e-14, atol=1e-15)


def test_lloyd_like_cvt_decreases_cost_monotonically_and_converges():
    s = paper_sensors()
    rho = 0.1 + np.exp(-((s[:, 0] - 0.7) ** 2 + (s[:, 1] - 0.3) ** 2) / 0.02)
    rng = np.random.default_rng(2)
    pos = 0.2 + 0.6 * rng.random((6, 2))
    prm = free_params(k_p=4.0, dt_s=0.1)  # k_p dt = 0.4: a relaxed Lloyd step
    costs = [cvt_cost(s, rho, pos)]
    vel = np.zeros_like(pos)
    for _ in range(80):
        cs = cell_stats(s, rho, pos, prm.r_s, 1.0 / len(s))
        plan = plan_cvt(prm, np.arange(6), pos, vel, cs, ~np.eye(6, dtype=bool), np.zeros(6))
        pos, vel = plan.setpoint, plan.velocity
        costs.append(cvt_cost(s, rho, pos))
    diffs = np.diff(costs)
    assert (diffs <= 1e-12 * costs[0]).all(), diffs.max()
    assert costs[-1] < 0.9 * costs[0]
    cs = cell_stats(s, rho, pos, prm.r_s, 1.0 / len(s))
    assert np.abs(cs.centroid - pos).max() < 1e-4  # a centroidal Voronoi configuration


def test_second_order_converges_to_static_centroid():
    prm = free_params(k_p=4.0, k_d=4.0, dt_s=0.05, dynamics="second_order", domain=(10.0, 10.0))
    pos = np.array([[1.0, 1.0], [9.0, 2.0]])
    target = np.array([[5.0, 5.0], [3.0, 7.0]])
    vel = np.zeros_like(pos)
    for _ in range(400):
        plan = run_plan(prm, pos, vel, stats_with_centroids(pos, target))
        pos, vel = plan.setpoint, plan.velocity
    np.testing.assert_allclose(pos, target, atol=1e-6)
    np.testing.assert_allclose(vel, 0.0, atol=1e-5)


def test_zero_mass_cell_holds():
    prm = free_params()
    p = np.array([[0.3, 0.4]])
    cs = CellStats(mass=np.zeros(1), p_total=np.zeros(1), mean_rho=np.zeros(1), count=np.zeros(1, dtype=int),
                   centroid=p.copy())
    plan = run_plan(prm, p, np.zeros((1, 2)), cs)
    np.testing.assert_array_equal(plan.setpoint, p)
    assert plan.mode[0] == Mode.HOLD


# --- braking curve ---------------------------------------------------------------------


@pytest.mark.parametrize("d,dt,a", [(0.0, 0.1, 2.0), (0.013, 0.1, 2.0), (1.0, 0.1, 2.0), (37.5, 0.02, 0.7), (5.0, 0.5, 40.0)])
def test_stopping_speed_is_the_discrete_braking_distance(d, dt, a):
    def distance(v0: float) -> float:
        x, v = 0.0, v0
        while v > 0:
            x += v * dt
            v -= a * dt
        return x

    v0 = float(stopping_speed(np.array(d), dt, a))
    assert distance(v0) == pytest.approx(d, rel=1e-9, abs=1e-15)
    if d > 0:
        assert distance(v0 * (1 + 1e-6)) > d
    assert float(stopping_speed(np.array(d), dt, math.inf)) == pytest.approx(d / dt)


# --- limits and geofence ---------------------------------------------------------------

limits = st.fixed_dictionaries(
    dict(
        dynamics=st.sampled_from(["first_order", "second_order"]),
        dt_s=st.floats(0.05, 0.5),
        # no subnormal gains: vehicle.limit_velocity's guarded division overflows on them
        k_p=st.one_of(st.just(0.0), st.floats(1e-3, 30.0)),
        k_d=st.one_of(st.just(0.0), st.floats(1e-3, 5.0)),
        max_speed_mps=st.floats(0.05, 5.0),
        max_accel_mps2=st.floats(0.2, 50.0),
        width=st.floats(1.0, 20.0),
        height=st.floats(1.0, 20.0),
        margin_frac=st.floats(0.0, 0.3),
    )
)


def make_limited(d: dict) -> ControlParams:
    margin = d["margin_frac"] * min(d["width"], d["height"])
    return ControlParams(
        algorithm="cvt", dynamics=d["dynamics"], dt_s=d["dt_s"], k_p=d["k_p"], k_d=d["k_d"],
        max_speed_mps=d["max_speed_mps"], max_accel_mps2=d["max_accel_mps2"],
        domain=(d["width"], d["height"]), geofence_margin_m=margin,
    )


def rounding_floor(prm: ControlParams) -> float:
    """Velocity error of one rounded position step: a few ulp of a coordinate over dt."""
    return 8 * EPS * sum(prm.domain) / prm.dt_s


def check_bounds(prm, pos, vel_prev, plan, check_accel):
    lo, hi = prm.fence_lo_m, prm.fence_hi_m
    assert (plan.setpoint >= lo).all() and (plan.setpoint <= hi).all()
    floor = rounding_floor(prm)
    speed = np.hypot(plan.velocity[:, 0], plan.velocity[:, 1])
    assert (speed <= prm.max_speed_mps * (1 + 1e-12) + floor).all(), speed.max() - prm.max_speed_mps
    if check_accel is not None:
        dv = np.hypot(*(plan.velocity - vel_prev).T)[check_accel]
        bound = prm.max_accel_mps2 * prm.dt_s
        assert (dv <= bound * (1 + 1e-12) + floor).all(), (dv.max(), bound)
    np.testing.assert_allclose(plan.setpoint, pos + plan.velocity * prm.dt_s, rtol=0, atol=4 * EPS * sum(prm.domain))


@settings(max_examples=200, deadline=None)
@given(d=limits, seed=st.integers(0, 2**32 - 1))
def test_limits_and_fence_hold_for_random_states(d, seed):
    """Random positions in the fenced box, centroids anywhere in the domain, |v| <= k_v.
    The setpoint is always fenced and |v| <= k_v; |Δv| <= a_max dt for UAVs starting at rest
    (a moving UAV near a wall may be over its braking curve: then the fence wins)."""
    prm = make_limited(d)
    rng = np.random.default_rng(seed)
    n = 16
    lo, hi = prm.fence_lo_m, prm.fence_hi_m
    pos = lo + (hi - lo) * rng.random((n, 2))
    pos[:4] = np.array([lo, hi, [lo[0], hi[1]], [hi[0], lo[1]]])  # on the fence corners
    centroid = np.array(prm.domain) * rng.random((n, 2))
    vel = rng.normal(size=(n, 2))
    vel *= (prm.max_speed_mps * rng.random(n) / np.maximum(np.hypot(*vel.T), 1e-300))[:, None]
    vel[::2] = 0.0
    plan = run_plan(prm, pos, vel, stats_with_centroids(pos, centroid))
    check_bounds(prm, pos, vel, plan, check_accel=np.all(vel == 0.0, axis=1))


@settings(max_examples=100, deadline=None)
@given(d=limits, seed=st.integers(0, 2**32 - 1))
def test_limits_and_fence_hold_in_closed_loop_with_jumping_targets(d, seed):
    """From rest, with a new random centroid every tick (adversarial), the planned trajectory
    respects the speed bound, the acceleration bound and the fence at every tick."""
    prm = make_limited(d)
    rng = np.random.default_rng(seed)
    n = 8
    lo, hi = prm.fence_lo_m, prm.fence_hi_m
    pos = lo + (hi - lo) * rng.random((n, 2))
    vel = np.zeros((n, 2))
    for _ in range(40):
        # targets beyond the fence too, to push the UAVs into the walls
        centroid = np.array(prm.domain) * (1.4 * rng.random((n, 2)) - 0.2)
        plan = run_plan(prm, pos, vel, stats_with_centroids(pos, centroid))
        check_bounds(prm, pos, vel, plan, check_accel=slice(None))
        pos, vel = plan.setpoint, plan.velocity


def test_vehicle_model_stays_inside_fence():
    """Plan -> sprayswarm.vehicle.step (same limits, time constant = dt) stays inside the fence."""
    prm = ControlParams(algorithm="cvt", k_p=20.0, dt_s=0.1, max_speed_mps=2.0, max_accel_mps2=3.0,
                        domain=(10.0, 6.0), geofence_margin_m=0.5)
    vp = VehicleParams(max_speed_mps=2.0, max_accel_mps2=3.0, time_constant_s=0.1)
    rng = np.random.default_rng(7)
    state = VehicleState.at_rest(np.array([[1.0, 1.0], [9.0, 5.0], [5.0, 3.0]]))
    for k in range(300):
        target = np.array([[-3.0, 3.0], [14.0, 7.0], [5.0, -2.0]]) if k < 150 else rng.random((3, 2)) * [14, 10] - 2
        plan = run_plan(prm, state.pos, state.vel, stats_with_centroids(state.pos, target))
        state, _ = step(state, plan.setpoint, plan.spray_rate, prm.dt_s, vp)
        assert (state.pos >= prm.fence_lo_m - 1e-9).all() and (state.pos <= prm.fence_hi_m + 1e-9).all()
        np.testing.assert_allclose(state.vel, plan.velocity, atol=1e-9)  # the limits agree


def test_uav_driven_at_a_wall_stops_on_the_fence():
    prm = ControlParams(algorithm="cvt", k_p=10.0, dt_s=0.1, max_speed_mps=1.0, max_accel_mps2=2.0,
                        domain=(1.0, 1.0), geofence_margin_m=0.1)
    pos = np.array([[0.8, 0.5]])
    vel = np.zeros((1, 2))
    xs = []
    for _ in range(100):
        plan = run_plan(prm, pos, vel, stats_with_centroids(pos, np.array([[-2.0, 0.5]])))
        pos, vel = plan.setpoint, plan.velocity
        xs.append(pos[0, 0])
    assert min(xs) >= 0.1
    assert xs[-1] == pytest.approx(0.1, abs=1e-9)
    assert np.all(np.diff(xs) <= 1e-15)  # never bounces back: it brakes onto the fence
    assert abs(vel[0, 0]) < 1e-8


def test_lateral_jerks_near_a_wall_keep_all_bounds():
    """Approaching a wall while the target jumps sideways: limit_velocity's uniform Δv scaling
    alone would keep too much speed toward the wall; the fence must still brake in time."""
    prm = ControlParams(algorithm="cvt", k_p=50.0, dt_s=0.1, max_speed_mps=2.0, max_accel_mps2=4.0,
                        domain=(10.0, 10.0), geofence_margin_m=1.0)
    pos = np.array([[2.0, 5.0]])
    vel = np.zeros((1, 2))
    for k in range(200):
        side = 1e3 if (k // 3) % 2 else -1e3
        target = np.array([[1e3, 5.0 + side]]) if k > 20 else np.array([[1e3, 5.0]])
        plan = run_plan(prm, pos, vel, stats_with_centroids(pos, target))
        check_bounds(prm, pos, vel, plan, check_accel=slice(None))
        pos, vel = plan.setpoint, plan.velocity
