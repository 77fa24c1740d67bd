"""The autopilots' local NED maps (``sprayswarm.localframe``) against the geometry they claim:
PX4's keeps the great-circle distance and bearing from its origin; ArduPilot's scales the
latitude and longitude differences."""

from __future__ import annotations

import math

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from sprayswarm import localframe

lat = st.floats(-80.0, 80.0)
lon = st.floats(-180.0, 180.0)
offset_m = st.floats(-5000.0, 5000.0)


def great_circle(lat0, lon0, lat1, lon1, r):
    """Distance (Vincenty's special case on the sphere) and initial bearing from 0 to 1."""
    p0, p1, dl = math.radians(lat0), math.radians(lat1), math.radians(lon1 - lon0)
    y = math.hypot(math.cos(p1) * math.sin(dl),
                   math.cos(p0) * math.sin(p1) - math.sin(p0) * math.cos(p1) * math.cos(dl))
    x = math.sin(p0) * math.sin(p1) + math.cos(p0) * math.cos(p1) * math.cos(dl)
    bearing = math.atan2(math.sin(dl) * math.cos(p1),
                         math.cos(p0) * math.sin(p1) - math.sin(p0) * math.cos(p1) * math.cos(dl))
    return r * math.atan2(y, x), bearing


@settings(max_examples=400, deadline=None)
@given(lat0=lat, lon0=lon, north=offset_m, east=offset_m)
@example(lat0=69.125, lon0=0.0, north=0.0, east=1.125)  # bearing off by 1.26e-9 rad: CI, stop 35
def test_px4_map_keeps_distance_and_bearing_and_inverts(lat0, lon0, north, east):
    f = localframe.PX4
    la, lo = f.to_latlon(lat0, lon0, north, east)
    dist, bearing = great_circle(lat0, lon0, la, lo, f.radius_m)
    assert dist == pytest.approx(math.hypot(north, east), abs=1e-6)
    if math.hypot(north, east) > 1.0:
        # A latitude or longitude in degrees keeps about 3e-9 m (its last bit at 180°), so the
        # bearing to a point d metres away is known only to a few 3e-9/d rad; 5e5 random cases
        # came within 7.8e-9 m, and the slack is 2e-8 m (a wrong map is off by far more).
        slack_rad = 2e-8 / math.hypot(north, east)
        assert math.remainder(bearing - math.atan2(east, north), math.tau) == pytest.approx(0.0, abs=slack_rad)
    n, e = f.to_ne(lat0, lon0, la, lo)
    assert (n, e) == (pytest.approx(north, abs=1e-6), pytest.approx(east, abs=1e-6))


@settings(max_examples=400, deadline=None)
@given(lat0=lat, lon0=lon, north=offset_m, east=offset_m)
def test_ardupilot_map_scales_the_differences_and_inverts(lat0, lon0, north, east):
    f = localframe.ARDUPILOT
    la, lo = f.to_latlon(lat0, lon0, north, east)
    m_per_deg = math.pi / 180.0 * 6378100.0
    assert (la - lat0) * m_per_deg == pytest.approx(north, abs=1e-6)
    mid = math.cos(math.radians((lat0 + la) / 2.0))
    assert math.remainder(lo - lon0, 360.0) * m_per_deg * mid == pytest.approx(east, abs=1e-6)
    n, e = f.to_ne(lat0, lon0, la, lo)
    assert (n, e) == (pytest.approx(north, abs=1e-6), pytest.approx(east, abs=1e-6))


@settings(max_examples=300, deadline=None)
@given(lat1=lat, lon1=lon, north=offset_m, east=offset_m, flavour=st.sampled_from(["px4", "ardupilot"]))
def test_the_origin_from_a_point_and_its_offset_puts_the_point_there(lat1, lon1, north, east, flavour):
    """The EKF origin found from home (its lat/lon and local x/y): home is at x/y from it. For
    PX4 the reverse offset from home alone misses (the meridians converge): 11 cm a kilometre
    east at 35°, more at higher latitudes."""
    f = localframe.for_flavour(flavour)
    lat0, lon0 = f.origin_of(lat1, lon1, north, east)
    n, e = f.to_ne(lat0, lon0, lat1, lon1)
    assert (n, e) == (pytest.approx(north, abs=1e-6), pytest.approx(east, abs=1e-6))


def test_the_reverse_offset_is_not_the_px4_origin():
    f = localframe.PX4
    naive = f.to_latlon(35.0, 149.0, 0.0, -1000.0)
    n, e = f.to_ne(*naive, 35.0, 149.0)
    assert 0.05 < abs(n) < 0.2 and e == pytest.approx(1000.0, abs=1e-3)  # what origin_of corrects


def test_px4_map_near_its_origin():
    """A millimetre from the origin is a millimetre, to the 1e-15° that a latitude in degrees
    keeps (about 1e-9 m), and the origin itself is (0, 0)."""
    f = localframe.PX4
    la, lo = f.to_latlon(47.0, 8.0, 0.001, -0.002)
    assert f.to_ne(47.0, 8.0, la, lo) == (pytest.approx(0.001, abs=1e-8), pytest.approx(-0.002, abs=1e-8))
    assert f.to_ne(47.0, 8.0, 47.0, 8.0) == (0.0, 0.0)
    assert f.to_latlon(47.0, 8.0, 0.0, 0.0) == (47.0, 8.0)


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
@pytest.mark.parametrize("north,east", [(float("nan"), 0.0), (0.0, float("inf")), (-3e7, 0.0), (3.4e38, 3.4e38)])
def test_a_local_offset_that_names_no_place_is_refused(flavour, north, east):
    """A fuzzed or corrupt LOCAL_POSITION_NED or HOME_POSITION x/y: not finite, beyond the far
    side of the globe (PX4's map ends at π·R) or past a pole (ArduPilot's) is a ValueError, which
    the link counts and drops, never a place (a NaN clamped into arcsine would be the North
    Pole)."""
    f = localframe.for_flavour(flavour)
    with pytest.raises(ValueError, match=r"local north/east .* m: expected a finite offset"):
        f.to_latlon(47.0, 8.0, north, east)
    with pytest.raises(ValueError, match=r"local north/east .* m: expected a finite offset"):
        f.origin_of(47.0, 8.0, north, east)


def test_an_unknown_flavour_is_named():
    with pytest.raises(ValueError, match=r"flavour: expected one of \['ardupilot', 'px4'\], got 'inav'"):
        localframe.for_flavour("inav")
