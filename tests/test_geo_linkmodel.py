"""Geo frame and MAVLink quantization model: inverses, bounds, idempotence, monotonicity."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sprayswarm import linkmodel as lm
from sprayswarm.geo import EARTH_RADIUS_M, GeoError, GeoFrame
from sprayswarm.signing import SigningKeyError, load_signing_key

np.seterr(all="raise", under="ignore")

GEO = GeoFrame(47.397742, 8.545594, 488.0)
coords = st.floats(min_value=0.0, max_value=2000.0, allow_nan=False)
lats = st.floats(min_value=-80.0, max_value=80.0)
lons = st.floats(min_value=-179.0, max_value=179.0)


class Spray:
    pwm_min_us = 1000
    pwm_max_us = 2000


def test_scale_factors_are_the_sphere_arc_lengths():
    assert GEO.m_per_deg_lat == pytest.approx(2 * math.pi * EARTH_RADIUS_M / 360)
    assert GEO.m_per_deg_lon == pytest.approx(GEO.m_per_deg_lat * math.cos(math.radians(GEO.lat0_deg)))
    # one degree of latitude north of the origin
    lat, lon = GEO.to_latlon(0.0, GEO.m_per_deg_lat)
    assert lat == pytest.approx(GEO.lat0_deg + 1) and lon == GEO.lon0_deg


@settings(max_examples=200, deadline=None)
@given(lat0=lats, lon0=lons, e=coords, n=coords)
def test_latlon_inverse(lat0, lon0, e, n):
    g = GeoFrame(lat0, lon0, 0.0)
    lat, lon = g.to_latlon(e, n)
    e2, n2 = g.from_latlon(lat, lon)
    assert abs(e2 - e) < 1e-6 and abs(n2 - n) < 1e-6


@settings(max_examples=300, deadline=None)
@given(lat0=lats, lon0=lons, e=coords, n=coords)
def test_global_int_error_bounded_and_idempotent(lat0, lon0, e, n):
    g = GeoFrame(lat0, lon0, 100.0)
    q = g.quantize_xy_global([e, n])
    # half a unit of 1e-7 degree (≈0.56 cm of north; less of east away from the equator)
    assert abs(q[1] - n) <= 0.5e-7 * g.m_per_deg_lat + 1e-9
    assert abs(q[0] - e) <= 0.5e-7 * g.m_per_deg_lon + 1e-9
    assert 0.5e-7 * g.m_per_deg_lat < 0.0056
    assert g.to_global_int(q)[:2] == g.to_global_int([e, n])[:2]
    np.testing.assert_array_equal(g.quantize_xy_global(q), q)


def test_global_int_types_vectorised_and_alt():
    lat, lon, alt = GEO.to_global_int([3.0, 4.0], 10.0)
    assert all(isinstance(v, int) for v in (lat, lon, alt))
    assert alt == 498000
    assert GEO.alt_from_mm(alt) == pytest.approx(10.0)
    xy = np.array([[0.0, 0.0], [1.0, 2.0], [500.0, 900.0]])
    la, lo, al = GEO.to_global_int(xy, 0.0)
    assert la.shape == (3,) and la.dtype == np.int64
    for i in range(3):
        assert (int(la[i]), int(lo[i])) == GEO.to_global_int(xy[i])[:2]
    np.testing.assert_array_equal(GEO.quantize_xy_global(xy)[1], GEO.quantize_xy_global(xy[1]))


def test_global_int_monotone():
    n = np.linspace(0, 50, 5001)
    xy = np.stack([np.full_like(n, 7.0), n], axis=1)
    lat, lon, _ = GEO.to_global_int(xy)
    assert np.all(np.diff(lat) >= 0) and np.all(lon == lon[0])
    assert lat[-1] - lat[0] == pytest.approx(50 / GEO.m_per_deg_lat * 1e7, abs=1)


@pytest.mark.parametrize(
    "args, field",
    [((95.0, 0.0, 0.0), "lat0_deg"), ((0.0, 200.0, 0.0), "lon0_deg"), ((0.0, 0.0, float("nan")), "alt0_m")],
)
def test_geo_bad_origin(args, field):
    with pytest.raises(GeoError, match=field):
        GeoFrame(*args)


def test_geo_bad_shape():
    with pytest.raises(GeoError, match=r"shape"):
        GEO.to_global_int(np.zeros(3))


@settings(max_examples=300, deadline=None)
@given(e=coords, n=coords, oe=coords, on=coords, flavour=st.sampled_from(["px4", "ardupilot"]))
def test_local_ned_roundtrip_float32_bound_and_idempotent(e, n, oe, on, flavour):
    """A local setpoint comes back within its float32 rounding (a metre's float32 step times
    its distance from the EKF origin, on the autopilot's map), and a second trip moves it by
    no more than a latitude in degrees keeps (1e-15°, about 1e-9 m)."""
    origin = lm.vehicle_origin_e7(GEO, (oe, on))
    xy = np.array([e, n])
    rt = lm.roundtrip_setpoint(GEO, xy, origin, "local_ned", flavour)
    d = np.hypot(e - oe, n - on) + 0.02  # (the origin's own 1e-7° rounding)
    eps = float(np.finfo(np.float32).eps)
    assert np.all(np.abs(rt - xy) <= d * eps + 1e-9)
    np.testing.assert_allclose(lm.roundtrip_setpoint(GEO, rt, origin, "local_ned", flavour), rt, rtol=0, atol=1e-8)
    north, east = lm.encode_setpoint_local(GEO, flavour, xy, origin)
    assert np.float32(north) == north and np.float32(east) == east


def test_a_local_setpoint_is_made_on_the_autopilots_map_not_the_missions():
    """100 m north of the EKF origin in the mission's frame (6 378 137 m) is 99.888 m on PX4's
    map (6 371 000 m) and 99.9994 m on ArduPilot's (6 378 100 m): the 11 cm PX4 flew off."""
    origin = lm.vehicle_origin_e7(GEO, (0.0, 0.0))
    o_xy = GEO.from_global_int(*origin)
    north = {f: lm.encode_setpoint_local(GEO, f, o_xy + (0.0, 100.0), origin)[0] for f in ("px4", "ardupilot")}
    assert north["px4"] == pytest.approx(100.0 * 6371000.0 / 6378137.0, abs=2e-5)
    assert north["ardupilot"] == pytest.approx(100.0 * 6378100.0 / 6378137.0, abs=2e-5)


def test_origin_is_quantized_start():
    o = lm.vehicle_origin_xy(GEO, [12.345678, 9.87654])
    lat, lon, _ = GEO.to_global_int([12.345678, 9.87654])
    np.testing.assert_array_equal(o, GEO.from_global_int(lat, lon))
    assert lm.vehicle_origin_e7(GEO, (12.345678, 9.87654)) == (lat, lon)


@pytest.mark.parametrize("frame", ["local_ned", "global_int"])
def test_observe_matches_the_wire(frame):
    rng = np.random.default_rng(0)
    pos = rng.uniform(0, 100, (20, 2))
    vel = rng.normal(0, 1, (20, 2))
    origins = np.array([lm.vehicle_origin_e7(GEO, xy) for xy in rng.uniform(0, 100, (20, 2))])
    flavours = ["px4", "ardupilot"] * 10
    p, v = lm.observe(GEO, pos, vel, origins, frame, flavours)
    if frame == "global_int":
        np.testing.assert_array_equal(p, GEO.quantize_xy_global(pos))
    else:  # each row as its own agent decodes what its own vehicle encoded
        for i in range(20):
            n, e = lm.encode_setpoint_local(GEO, flavours[i], pos[i], origins[i])
            assert p[i].tobytes() == lm.decode_setpoint_local(GEO, flavours[i], n, e, origins[i]).tobytes()
    np.testing.assert_array_equal(v, vel.astype(np.float32).astype(float))
    assert np.max(np.abs(p - pos)) < 0.006


def test_bad_frame():
    with pytest.raises(lm.LinkModelError, match="setpoint_frame"):
        lm.roundtrip_setpoint(GEO, [0, 0], (0, 0), "body")
    with pytest.raises(lm.LinkModelError, match="local_ned: expected each vehicle's autopilot flavour"):
        lm.roundtrip_setpoint(GEO, [0, 0], (0, 0), "local_ned")


@settings(max_examples=200, deadline=None)
@given(r=st.floats(min_value=-5, max_value=20, allow_nan=False), pump=st.floats(min_value=0.1, max_value=100))
def test_pwm_range_bound_idempotent(r, pump):
    pwm = lm.spray_to_pwm(r, pump, 1000, 2000)
    assert isinstance(pwm, int) and 1000 <= pwm <= 2000
    back = lm.pwm_to_spray(pwm, pump, 1000, 2000)
    assert 0.0 <= back <= pump
    want = min(max(r, 0.0), pump)
    assert back <= want + 1e-12 * pump, "rounded up: a budget could be exceeded"
    assert want - back <= pump / 1000 + 1e-12
    rt = lm.roundtrip_spray(r, "ardupilot", Spray, pump)
    assert lm.roundtrip_spray(rt, "ardupilot", Spray, pump) == rt


@settings(max_examples=200, deadline=None)
@given(r=st.floats(min_value=-5, max_value=20, allow_nan=False), pump=st.floats(min_value=0.1, max_value=100))
def test_actuator_range_bound_idempotent(r, pump):
    a = lm.spray_to_actuator(r, pump)
    assert a.dtype == np.float32 and -1.0 <= a <= 1.0
    back = lm.actuator_to_spray(a, pump)
    want = min(max(r, 0.0), pump)
    assert back <= want, "rounded up: a budget could be exceeded"
    assert want - back <= 2 * pump * float(np.finfo(np.float32).eps)
    rt = lm.roundtrip_spray(r, "px4", Spray, pump)
    assert abs(lm.roundtrip_spray(rt, "px4", Spray, pump) - rt) <= pump * 1e-7


@settings(max_examples=100, deadline=None)
@given(rates=st.lists(st.floats(min_value=-5, max_value=20, allow_nan=False), min_size=1, max_size=20),
       pump=st.floats(min_value=0.1, max_value=100))
def test_one_rate_is_converted_as_in_an_array(rates, pump):
    """A single rate takes a kept (cached) path; it must give the bits the array path gives,
    each time it is asked (the cache answers the second)."""
    act = lm.spray_to_actuator(np.array(rates), pump)
    pwm = lm.spray_to_pwm(np.array(rates), pump, 1000, 2000)
    for _ in range(2):
        for k, r in enumerate(rates):
            one = lm.spray_to_actuator(r, pump)
            assert isinstance(one, np.float32) and one.tobytes() == act[k].tobytes()
            assert lm.spray_to_pwm(r, pump, 1000, 2000) == int(pwm[k])


def test_spray_endpoints_and_monotone():
    rates = np.linspace(0, 10, 1001)
    pwm = lm.spray_to_pwm(rates, 10.0, 1100, 1900)
    act = lm.spray_to_actuator(rates, 10.0)
    assert np.all(np.diff(pwm) >= 0) and np.all(np.diff(act) >= 0)
    assert pwm[0] == 1100 and pwm[-1] == 1900 and act[0] == -1 and act[-1] == 1
    for fl in ("px4", "ardupilot"):
        assert lm.roundtrip_spray(0.0, fl, Spray, 10.0) == 0.0
        assert lm.roundtrip_spray(10.0, fl, Spray, 10.0) == 10.0


def test_spray_errors():
    with pytest.raises(lm.LinkModelError, match="pump_max_rate"):
        lm.spray_to_pwm(1.0, math.inf, 1000, 2000)
    with pytest.raises(lm.LinkModelError, match="flavour"):
        lm.roundtrip_spray(1.0, "betaflight", Spray, 10.0)
    with pytest.raises(lm.LinkModelError, match="pwm_max_us"):
        lm.pwm_to_spray(1500, 10.0, 2000, 1000)


def test_signing_key_files(tmp_path):
    raw = bytes(range(32))
    (tmp_path / "raw.key").write_bytes(raw)
    (tmp_path / "hex.key").write_text(raw.hex() + "\n")
    (tmp_path / "bad.key").write_text("short")
    assert load_signing_key(tmp_path / "raw.key") == raw
    assert load_signing_key(tmp_path / "hex.key") == raw
    with pytest.raises(SigningKeyError, match="32 raw bytes or 64 hex"):
        load_signing_key(tmp_path / "bad.key")
    with pytest.raises(SigningKeyError, match="cannot read"):
        load_signing_key(tmp_path / "missing.key")


@settings(deadline=None, max_examples=300)
@given(lat0=st.floats(-80, 80), lon0=st.floats(-179, 179), alt0=st.floats(-100, 3000),
       e=st.floats(-5000, 5000), n=st.floats(-5000, 5000), alt=st.floats(-50, 500))
def test_one_position_takes_the_scalar_path_with_the_array_paths_bits(lat0, lon0, alt0, e, n, alt):
    """The mock encodes, and the agent decodes, one position a message: that path runs on
    Python floats. It must give the ints and metres of the (n, 2) array path exactly, or a
    lockstep run would stop equalling ``sim``."""
    g = GeoFrame(lat0, lon0, alt0)
    one = g.to_global_int((e, n), alt)
    rows = g.to_global_int(np.array([[e, n], [0.0, 0.0]]), alt)
    assert all(type(v) is int for v in one) and one == tuple(int(r[0]) for r in rows)
    assert g.to_global_int(np.array([e, n]), np.float64(alt)) == one
    back = g.from_global_int(one[0], one[1])
    back_rows = g.from_global_int(np.array([one[0], 0]), np.array([one[1], 0]))
    assert back.shape == (2,) and back.tobytes() == back_rows[0].tobytes()
    assert g.from_global_int(np.int64(one[0]), np.int32(one[1])).tobytes() == back.tobytes()
    lat, lon = g.to_latlon(e, n)
    assert (lat, lon) == tuple(float(v[0]) for v in g.to_latlon(np.array([e]), np.array([n])))
    assert g.from_latlon(lat, lon) == tuple(float(v[0]) for v in g.from_latlon(np.array([lat]), np.array([lon])))


def test_a_mocks_origin_is_its_row_of_sims():
    """A mock vehicle derives its own EKF origin from its start: the same ints as its row of
    the swarm's origins that `sim` uses."""
    from sprayswarm import layout
    from sprayswarm.config import load_mission

    m = load_mission(Path(__file__).resolve().parents[1] / "config" / "examples" / "uavs_256.toml")
    every = layout.vehicle_origins_e7(m)
    geo = layout.geo_frame(m)
    for i in (0, 17, 255):
        v = m.vehicles[i]
        assert lm.vehicle_origin_e7(geo, np.array([v.start_east_m, v.start_north_m])) == tuple(every[i])
