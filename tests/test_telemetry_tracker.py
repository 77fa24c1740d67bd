"""TelemetryTracker: what the agent folds out of real autopilots' messages (pure, no I/O)."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from onboard.autopilot.base import TelemetryTracker
from sprayswarm import localframe
from sprayswarm.geo import GeoFrame

GEO = GeoFrame(-35.363261, 149.165230, 584.0)


def tracker(local_frame=localframe.PX4):
    return TelemetryTracker(lambda b, c: "X", lambda *a: None, "GLOBAL_POSITION_INT", clock=lambda: 0.0,
                            local_frame=local_frame)


def test_statustext_chunks_are_joined_and_the_event_tab_dropped():
    """PX4 sends texts longer than 50 characters in chunks sharing one id, and ends texts that
    are also events with a tab (measured on PX4 SIH)."""
    t = tracker()
    t.update("STATUSTEXT", {"severity": 2, "text": "Arming denied: Resolve system health failures firs", "id": 7,
                            "chunk_seq": 0})
    assert t.snapshot().status_texts == ()  # more to come
    t.update("STATUSTEXT", {"severity": 2, "text": "t\t", "id": 7, "chunk_seq": 1})
    t.update("STATUSTEXT", {"severity": 6, "text": "Takeoff detected", "id": 0, "chunk_seq": 0})
    assert t.snapshot().status_texts == ("Arming denied: Resolve system health failures first", "Takeoff detected")


def test_a_text_whose_last_chunk_was_lost_does_not_pile_up():
    t = tracker()
    for sid in range(1, 40):
        t.update("STATUSTEXT", {"severity": 6, "text": "x" * 50, "id": sid, "chunk_seq": 0})
    assert len(t._chunks) <= 9 and t.snapshot().status_texts == ()


def metres(lo, hi):  # centimetre steps: no subnormal floats (another module sets np.seterr to raise)
    return st.integers(lo * 100, hi * 100).map(lambda c: c / 100)


@settings(deadline=None)  # microseconds a case; a loaded machine stalls one now and then
@given(north=metres(-3000, 3000), east=metres(-3000, 3000), down=metres(-50, 50), ox=metres(0, 500),
       oy=metres(0, 500), flavour=st.sampled_from(["px4", "ardupilot"]))
def test_origin_from_home_position(north, east, down, ox, oy, flavour):
    """PX4 never sends GPS_GLOBAL_ORIGIN to a link that connects late: the origin is the point
    from which home's lat/lon is home's local x/y on the autopilot's own map (and its altitude
    less z). Found within a unit of the 1e-7° ints home is rounded to, up to 3 km from home."""
    lf = localframe.for_flavour(flavour)
    o_lat, o_lon, o_alt = GEO.to_global_int(np.array([ox, oy]))
    h_lat, h_lon = lf.to_latlon(o_lat / 1e7, o_lon / 1e7, north, east)
    lat, lon, alt = round(h_lat * 1e7), round(h_lon * 1e7), o_alt - round(down * 1000)
    t = tracker(lf)
    t.update("HOME_POSITION", {"latitude": lat, "longitude": lon, "altitude": alt, "x": north, "y": east, "z": down})
    s = t.snapshot()
    assert s.origin_set and s.origin_source == "HOME_POSITION"
    assert abs(s.origin_lat_e7 - o_lat) <= 1 and abs(s.origin_lon_e7 - o_lon) <= 1, (s, o_lat, o_lon)
    assert s.origin_alt_mm == pytest.approx(o_alt, abs=2)


def test_gps_global_origin_wins_over_home():
    t = tracker()
    t.update("GPS_GLOBAL_ORIGIN", {"latitude": 1, "longitude": 2, "altitude": 3})
    t.update("HOME_POSITION", {"latitude": 10, "longitude": 20, "altitude": 30, "x": 1.0, "y": 1.0, "z": 0.0})
    s = t.snapshot()
    assert (s.origin_lat_e7, s.origin_lon_e7, s.origin_alt_mm, s.origin_source) == (1, 2, 3, "GPS_GLOBAL_ORIGIN")
    assert s.home_set and (s.home_lat_e7, s.home_lon_e7) == (10, 20)


INT32 = st.integers(-2**31, 2**31 - 1)
FLOAT32 = st.floats(width=32, allow_nan=True, allow_infinity=True)


@settings(deadline=None)
@given(lat=INT32, lon=INT32, x=FLOAT32, y=FLOAT32, z=FLOAT32, gps=st.booleans())
def test_an_origin_off_the_globe_is_dropped_and_the_last_good_one_kept(lat, lon, x, y, z, gps):
    """Found by ``make fuzz``: a HOME_POSITION with a huge local x/y (float32 up to 3.4e38) put the
    derived origin at ~1e39 (1e-7 deg), and the next setpoint's conversion to int64 overflowed and
    stopped the agent. Any GPS_GLOBAL_ORIGIN or HOME_POSITION now either gives an origin on the
    globe or is dropped (ValueError, counted by the backend) with the previous origin kept."""
    t = tracker()
    good_lat, good_lon, _ = GEO.to_global_int(np.array([100.0, 200.0]), 0.0)
    t.update("HOME_POSITION", {"latitude": good_lat, "longitude": good_lon, "altitude": 0, "x": 0.0, "y": 0.0,
                               "z": 0.0})
    before = t.snapshot()
    try:
        if gps:
            t.update("GPS_GLOBAL_ORIGIN", {"latitude": lat, "longitude": lon, "altitude": 0})
        else:
            t.update("HOME_POSITION", {"latitude": lat, "longitude": lon, "altitude": 0, "x": x, "y": y, "z": z})
    except ValueError:
        s = t.snapshot()
        assert (s.origin_lat_e7, s.origin_lon_e7, s.home_lat_e7) == (before.origin_lat_e7, before.origin_lon_e7,
                                                                      before.home_lat_e7)
    s = t.snapshot()
    assert abs(s.origin_lat_e7) <= 900_000_000 and abs(s.origin_lon_e7) <= 1_800_000_000
    assert np.all(np.isfinite(GEO.from_global_int(s.origin_lat_e7, s.origin_lon_e7)))


_SOME_VALUES = {
    "alt_m": st.floats(allow_nan=False), "mode": st.text(max_size=8), "armed": st.booleans(),
    "landed_state": st.sampled_from(["undefined", "on_ground", "in_air"]), "gps_fix": st.integers(0, 6),
    "position_xy_m": st.tuples(st.floats(allow_nan=False), st.floats(allow_nan=False)),
    "heartbeat_age_s": st.floats(allow_nan=False), "status_texts": st.tuples(st.text(max_size=5)),
}


@settings(max_examples=200, deadline=None)
@given(st.fixed_dictionaries({}, optional=_SOME_VALUES), st.fixed_dictionaries({}, optional=_SOME_VALUES))
def test_the_fast_snapshot_copy_is_dataclasses_replace(first, second):
    """The tracker's copy-with-changes (``_with``) gives what ``dataclasses.replace`` gives, and
    leaves the snapshot it copied alone; a name that is no field is refused like there."""
    from dataclasses import replace

    from onboard.autopilot.telemetry import Telemetry, _with

    base = replace(Telemetry(), **first)
    before = replace(base)
    assert _with(base, second) == replace(base, **second)
    assert base == before
    with pytest.raises(TypeError):
        _with(base, {**second, "no_such_field": 1})


def test_a_wait_is_woken_only_by_the_message_that_completes_it():
    """Lockstep: the agent waits for position AND velocity of a step. The global position, a
    heartbeat or a status message alone must not wake it (each needless wake hands the GIL to
    the waiting thread); the local position that completes the pair wakes it once."""
    import threading

    t = TelemetryTracker(lambda b, c: "X", lambda *a: (0.5, 0.25), "GLOBAL_POSITION_INT",
                         local_frame=localframe.PX4)
    wakes = []
    notify = t._cond.notify_all
    t._cond.notify_all = lambda: (wakes.append(1), notify())[1]
    got = []
    waiter = threading.Thread(target=lambda: got.append(t.wait_after(200, 10.0)))
    waiter.start()
    while not t._waiting:  # the wait is under way
        pass
    t.update("HEARTBEAT", {"base_mode": 128, "custom_mode": 4})
    t.update("GLOBAL_POSITION_INT", {"time_boot_ms": 200, "lat": 0, "lon": 0, "relative_alt": 10_000})
    t.update("SYS_STATUS", {"voltage_battery": 12000, "battery_remaining": 90, "onboard_control_sensors_health": 0,
                            "onboard_control_sensors_present": 0, "onboard_control_sensors_enabled": 0})
    t.update("LOCAL_POSITION_NED", {"time_boot_ms": 100, "vx": 0.0, "vy": 0.0})  # an older step
    assert wakes == [] and waiter.is_alive()
    t.update("LOCAL_POSITION_NED", {"time_boot_ms": 200, "vx": 1.0, "vy": 2.0})
    waiter.join(5.0)
    assert wakes == [1] and got[0].position_xy_m == (0.5, 0.25) and got[0].velocity_xy_mps == (2.0, 1.0)
    t.update("LOCAL_POSITION_NED", {"time_boot_ms": 300, "vx": 1.0, "vy": 2.0})  # nobody waits: no wake
    assert wakes == [1] and t._waiting == []


def test_a_slow_swarm_is_not_taken_for_a_lossy_link():
    """Lockstep: a step's telemetry overdue by RESEND_AFTER_S makes the wait re-send the
    setpoint (a lost datagram). A link whose steps take 0.3 s every time (a 256-UAV swarm) is
    slow, not lossy: after a few such steps the wait re-sends only after four of its round
    trips, so a 0.6 s step is not re-sent twice; telemetry already in does not count."""
    import threading
    import time as _time
    from types import SimpleNamespace

    from onboard.autopilot.base import RESEND_AFTER_S, wait_position_resending
    from onboard.autopilot.telemetry import LinkCounters

    t = TelemetryTracker(lambda b, c: "X", lambda *a: (0.5, 0.25), "GLOBAL_POSITION_INT",
                         local_frame=localframe.PX4)
    link = SimpleNamespace(_clock=_time.monotonic, _tracker=t, _counters=LinkCounters(), vehicle_id=1, _step_rtt_s=0.0)
    resends = []

    def step_after(delay_s, ms):
        def report():
            t.update("GLOBAL_POSITION_INT", {"time_boot_ms": ms, "lat": 0, "lon": 0, "relative_alt": 10_000})
            t.update("LOCAL_POSITION_NED", {"time_boot_ms": ms, "vx": 0.0, "vy": 0.0})
        threading.Timer(delay_s, report).start()

    step_after(0.6, 100)  # a fresh link: re-sent after RESEND_AFTER_S, twice
    wait_position_resending(link, 100, 5.0, lambda: resends.append(100))
    assert resends == [100, 100]
    for k in range(2, 10):  # eight slow steps
        step_after(0.3, 100 * k)
        wait_position_resending(link, 100 * k, 5.0, lambda: resends.append(k))
    assert resends == [100, 100] and link._step_rtt_s > RESEND_AFTER_S  # none of them re-sent
    rtt = link._step_rtt_s
    wait_position_resending(link, 900, 5.0, lambda: resends.append("in"))  # already in: no change
    assert link._step_rtt_s == rtt
    step_after(0.6, 1000)
    wait_position_resending(link, 1000, 5.0, lambda: resends.append(10))
    assert 10 not in resends
