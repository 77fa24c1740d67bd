"""DashboardState: a pure fold of wire messages; alerts, garbage counting, cells, P estimate."""

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from ground_station.dashboard.state import P_LABEL_SENSORS, DashboardState, heat_weights, jsonable
from sprayswarm.layout import sensor_area_m2, sensor_positions
from sprayswarm import keys, wire
from sprayswarm.config import load_mission

CONFIG = "config/paper/consensus.toml"


@pytest.fixture(autouse=True)
def _strict():
    old = np.seterr(all="raise")
    yield
    np.seterr(**old)


@pytest.fixture(scope="module")
def mission():
    return load_mission(CONFIG)


def state_msg(vid, x, y, t=0.0, k=0):
    return wire.UavState(vehicle_id=vid, tick=k, t_s=t, east_m=x, north_m=y, alt_m=10.0,
                         vel_east_mps=0.0, vel_north_mps=0.0)


def status_msg(vid, t=0.0, tank=5.0, failsafe="", k=0):
    return wire.UavStatus(vehicle_id=vid, tick=k, t_s=t, mode="OFFBOARD", armed=True, battery_pct=80.0,
                          spray_rate=0.5, tank_left=tank, setpoint_east_m=0.5, setpoint_north_m=0.5,
                          controller_mode=1, link_age_s=0.1, failsafe=failsafe)


def kinds(s, now, vid):
    return {a.kind for a in s.alerts(now) if a.vehicle_id == vid}


def test_link_lost_by_silence_fires_and_clears(mission):
    s = DashboardState(mission, link_timeout_s=2.0)
    s.apply_message(state_msg(1, 0.5, 0.5), now_s=100.0)
    assert "link_lost" not in kinds(s, 101.9, 1)
    assert "link_lost" in kinds(s, 102.1, 1)
    s.apply_message(state_msg(1, 0.5, 0.5, t=0.1), now_s=102.2)
    assert "link_lost" not in kinds(s, 102.3, 1)
    # a UAV never heard from is "waiting", not lost
    assert "link_lost" not in kinds(s, 1e6, 2)


def test_link_lost_by_liveliness_delete(mission):
    s = DashboardState(mission)
    name = mission.name
    s.apply_liveliness(keys.uav_alive(name, 3), True, now_s=0.0)
    assert "link_lost" not in kinds(s, 0.5, 3)
    s.apply_liveliness(keys.uav_alive(name, 3), False, now_s=0.6)
    assert "link_lost" in kinds(s, 0.6, 3)
    s.apply_liveliness(keys.uav_alive(name, 3), True, now_s=0.7)
    assert "link_lost" not in kinds(s, 0.8, 3)


def test_tank_empty_fires_and_clears(mission):
    s = DashboardState(mission)
    s.apply_message(status_msg(2, tank=0.0), 0.0)
    assert "tank_empty" in kinds(s, 0.0, 2)
    s.apply_message(status_msg(2, t=0.1, tank=math.inf), 0.1)
    assert "tank_empty" not in kinds(s, 0.1, 2)


def test_geofence_outside_and_margin(mission):
    m = mission.model_copy(update={"control": mission.control.model_copy(update={"geofence_margin_m": 0.1})})
    s = DashboardState(m)
    s.apply_message(state_msg(1, 0.5, 0.5), 0.0)
    assert "geofence" not in kinds(s, 0.0, 1)
    s.apply_message(state_msg(1, 0.95, 0.5), 0.0)  # 0.05 m from the east edge < margin
    assert [a.severity for a in s.alerts(0.0) if a.kind == "geofence"] == ["warning"]
    s.apply_message(state_msg(1, 1.2, 0.5), 0.0)  # outside
    assert [a.severity for a in s.alerts(0.0) if a.kind == "geofence"] == ["critical"]
    s.apply_message(state_msg(1, 0.5, 0.5), 0.0)
    assert "geofence" not in kinds(s, 0.0, 1)


def test_failsafe_from_status_and_event(mission):
    s = DashboardState(mission)
    s.apply_message(status_msg(4, t=1.0, failsafe="link_timeout"), 0.0)
    assert "failsafe" in kinds(s, 0.0, 4)
    s.apply_message(status_msg(4, t=1.1), 0.0)
    assert "failsafe" not in kinds(s, 0.0, 4)
    ev = wire.Event(t_s=2.0, source="agent", severity="critical", kind="failsafe", text="RTL", vehicle_id=4)
    s.apply_sample(keys.uav_event(mission.name, 3), wire.encode(ev), 0.0)  # vehicle 3 speaking for 4
    assert "failsafe" not in kinds(s, 0.0, 4) and s.drops.as_dict().get("IdMismatch") == 1
    s.apply_sample(keys.uav_event(mission.name, 4), wire.encode(ev), 0.0)
    assert "failsafe" in kinds(s, 0.0, 4)
    s.apply_message(status_msg(4, t=1.9), 0.0)  # older than the event: still active
    assert "failsafe" in kinds(s, 0.0, 4)
    s.apply_message(status_msg(4, t=2.1), 0.0)
    assert "failsafe" not in kinds(s, 0.0, 4)


def test_garbage_is_counted_not_applied(mission):
    s = DashboardState(mission)
    k = keys.uav_state(mission.name, 1)
    assert s.apply_sample(k, b"junk", 0.0) is None
    assert s.apply_sample(k, b"SW\x09" + b"\x90", 0.0) is None
    assert s.apply_sample(k, wire.encode(status_msg(1)), 0.0) is None  # right codec, wrong key
    assert s.apply_sample(k, wire.encode(state_msg(2, 0.1, 0.1)), 0.0) is None  # id mismatch
    assert s.apply_sample("sprayswarm/other/uav/1/state", wire.encode(state_msg(1, 0.1, 0.1)), 0.0) is None
    d = s.drops.as_dict()
    assert d["BadMagic"] == 1 and d["VersionMismatch"] == 1 and d["UnexpectedMessage"] == 1
    assert d["IdMismatch"] == 1 and d["UnknownKey"] == 1 and s.drops.total == 5
    assert math.isnan(s.uavs[1].east_m) and math.isnan(s.uavs[2].east_m)
    snap = s.snapshot(0.0)
    assert snap["drops_total"] == 5 and snap["messages"] == 0
    assert s.apply_sample(k, wire.encode(state_msg(1, 0.2, 0.3)), 0.0) is not None
    assert (s.uavs[1].east_m, s.uavs[1].north_m) == (0.2, 0.3)


def test_cells_partition_the_sensors(mission):
    s = DashboardState(mission)
    xy = {1: (0.2, 0.2), 2: (0.2, 0.8), 3: (0.8, 0.2), 4: (0.8, 0.8)}
    for vid, (x, y) in xy.items():
        s.apply_message(state_msg(vid, x, y), 0.0)
    cells = s.sensor_cells()
    pos = sensor_positions(mission)
    assert len(cells) == len(pos) and set(cells) == {1, 2, 3, 4}
    # every sensor is in exactly one cell, the one of its nearest UAV (here: its quadrant)
    expected = np.where(pos[:, 0] < 0.5, np.where(pos[:, 1] < 0.5, 1, 2), np.where(pos[:, 1] < 0.5, 3, 4))
    off_axis = (np.abs(pos[:, 0] - 0.5) > 1e-9) & (np.abs(pos[:, 1] - 0.5) > 1e-9)
    assert np.array_equal(cells[off_axis], expected[off_axis])
    assert sum(np.count_nonzero(cells == v) for v in xy) == len(pos)


def test_p_estimate_is_sum_of_readings_times_area(mission):
    s = DashboardState(mission)
    pos = sensor_positions(mission)
    rng = np.random.default_rng(1)
    totals = []
    for k in range(3):
        vals = rng.uniform(0, 5, len(pos))
        for sid, v in enumerate(vals):
            s.apply_sample(keys.sensor(mission.name, sid),
                           wire.encode(wire.SensorReading(sid, *map(float, pos[sid]), float(v), 0.1 * k, k, k)), 0.0)
        s.apply_message(wire.ClockTick(tick=k, t_s=0.1 * k, period_s=0.1, mode="lockstep", phase="sense"), 0.0)
        totals.append(vals.sum() * sensor_area_m2(mission))
    snap = s.snapshot(0.0)
    assert snap["p_history"]["label"] == P_LABEL_SENSORS
    assert np.allclose(snap["p_history"]["p"], totals, rtol=1e-12)
    assert np.allclose(snap["p_history"]["t_s"], [0.0, 0.1, 0.2])


def test_tile_batches_give_the_same_readings_and_p_estimate_as_per_sensor_keys(mission):
    """sensors.transport = "tiles" (the paper configs' default): one SensorBatch per tile, a
    failed sensor left out. The dashboard folds them in exactly as it does per-sensor keys; a
    batch on another tile's key is dropped and counted."""
    from sprayswarm import layout

    m = mission.model_copy(update={"sensors": mission.sensors.model_copy(
        update={"transport": "tiles", "tiles_x": 2, "tiles_y": 2})})
    pos = sensor_positions(m)
    tile_of = layout.sensor_channels(m)
    per_key, tiled = DashboardState(m), DashboardState(m)
    vals = np.random.default_rng(2).uniform(0, 5, len(pos))
    vals[::7] = np.nan  # failed sensors publish nothing
    for sid, v in enumerate(vals):
        if np.isfinite(v):
            per_key.apply_sample(keys.sensor(m.name, sid),
                                 wire.encode(wire.SensorReading(sid, *map(float, pos[sid]), float(v), 0.0, 0, 0)), 0.0)
    for tile in np.unique(tile_of):
        ids = [int(i) for i in np.flatnonzero((tile_of == tile) & np.isfinite(vals))]
        tiled.apply_sample(keys.sensor_tile(m.name, int(tile)), wire.encode(wire.SensorBatch(
            tick=0, t_s=0.0, tile=int(tile), sensor_ids=tuple(ids), values=tuple(float(vals[i]) for i in ids))), 0.0)
    for s in (per_key, tiled):
        s.apply_message(wire.ClockTick(tick=0, t_s=0.0, period_s=0.1, mode="lockstep", phase="sense"), 0.0)
    np.testing.assert_array_equal(tiled.sensor_values, per_key.sensor_values)
    assert np.isfinite(tiled.sensor_values).sum() == np.isfinite(vals).sum()
    # (the same sum in tile order: equal to round-off)
    assert tiled.snapshot(0.0)["p_history"]["p"] == pytest.approx(per_key.snapshot(0.0)["p_history"]["p"], rel=1e-12)
    assert tiled.snapshot(0.0)["p_history"]["p"][0] == pytest.approx(np.nansum(vals) * sensor_area_m2(m), rel=1e-12)
    tiled.apply_sample(keys.sensor_tile(m.name, 1), wire.encode(wire.SensorBatch(
        tick=1, t_s=0.1, tile=0, sensor_ids=(0,), values=(1.0,))), 0.0)
    assert tiled.drops.as_dict().get("IdMismatch") == 1


@settings(max_examples=40, deadline=None)
@given(*[st.floats(-3, 3, allow_subnormal=False).map(lambda x: round(x, 6))] * 3)
def test_heatmap_reproduces_linear_fields(a, b, c):
    """Linear interpolation is exact for a linear field inside the hull and bounded outside."""
    pts = np.random.default_rng(0).uniform(0, 1, (60, 2))
    g = np.random.default_rng(1).uniform(0, 1, (200, 2))
    idx, w = heat_weights(pts, g)
    f = a * pts[:, 0] + b * pts[:, 1] + c
    est = (f[idx] * w).sum(1)
    assert np.allclose(w.sum(1), 1.0)
    from scipy.spatial import Delaunay

    inside = Delaunay(pts).find_simplex(g) >= 0
    assert np.allclose(est[inside], (a * g[:, 0] + b * g[:, 1] + c)[inside], atol=1e-9)
    assert np.all(est >= f.min() - 1e-9) and np.all(est <= f.max() + 1e-9)


def test_snapshot_is_strict_json(mission):
    import json

    s = DashboardState(mission)
    s.apply_message(status_msg(1, tank=math.inf), 0.0)
    snap = s.snapshot(0.0)
    text = json.dumps(snap, allow_nan=False)
    assert '"tank_left":"inf"' in text.replace(" ", "")
    assert jsonable(float("nan")) is None


def test_bad_parameters_are_rejected(mission):
    with pytest.raises(ValueError, match="link_timeout_s"):
        DashboardState(mission, link_timeout_s=0)
    with pytest.raises(ValueError, match="heat_n"):
        DashboardState(mission, heat_n=2)
