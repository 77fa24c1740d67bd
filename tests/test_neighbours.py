"""Zones of the neighbour exchange: geometry (hypothesis) and whom a lockstep tick waits for."""

import math
from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from sprayswarm.layout import ZoneGrid, zone_grid
from onboard.neighbours import NeighbourLinks
from sprayswarm import keys, wire
from sprayswarm.config import load_mission

REPO = Path(__file__).resolve().parent.parent

grids = st.builds(ZoneGrid, st.integers(1, 12), st.integers(1, 12),
                  st.floats(0.5, 50.0), st.floats(0.5, 50.0))


@settings(max_examples=200, deadline=None)
@given(grids, st.floats(-0.2, 1.2), st.floats(-0.2, 1.2), st.floats(0.0, 30.0), st.floats(0, 1), st.floats(0, 1))
def test_zones_within_cover_the_disc_and_nothing_beyond(g, fx, fy, radius, ux, uy):
    xy = (fx * g.width_m, fy * g.height_m)
    zones = g.within(xy, radius)
    # any point of the domain within the radius lies in a returned zone
    p = (ux * g.width_m, uy * g.height_m)
    if math.dist(p, xy) <= radius:
        assert g.chunk(p) in zones
    # every returned zone has a point within the radius (its nearest point to xy)
    w, h = g.width_m / g.nx, g.height_m / g.ny
    for z in zones:
        zx, zy = (int(v) for v in z[1:].split("_"))
        near = (min(max(xy[0], zx * w), (zx + 1) * w), min(max(xy[1], zy * h), (zy + 1) * h))
        assert math.dist(near, xy) <= radius * (1 + 1e-12) + 1e-12


def test_zone_grid_only_when_the_range_is_shorter_than_the_domain():
    paper = load_mission(REPO / "config/paper/consensus.toml")
    assert zone_grid(paper) is None  # comm range 1e9: everyone hears everyone
    m = load_mission(REPO / "config/paper/consensus.toml", ["control.comm_range_m=0.3"])
    g = zone_grid(m)
    assert (g.nx, g.ny) == (7, 7)  # zones of about half the range
    assert g.chunk((0.0, 0.0)) == keys.zone(0, 0) and g.chunk((1.0, 1.0)) == keys.zone(6, 6)


def _state(vid, tick, x, y):
    return wire.UavState(vehicle_id=vid, tick=tick, t_s=0.1 * tick, east_m=x, north_m=y, alt_m=10.0,
                         vel_east_mps=0.0, vel_north_mps=0.0)


def test_lockstep_waits_for_every_uav_that_can_be_in_range():
    m = load_mission(REPO / "config/paper/consensus.toml", ["control.comm_range_m=0.3"])
    links = NeighbourLinks(m, 1, scope=None, on_state=None, on_cell=None, lockstep=True)
    step = links.step_m  # 0.05 m per tick at 0.5 m/s
    start = {1: np.array([0.1, 0.1]), 2: np.array([0.35, 0.1]), 3: np.array([0.9, 0.9]), 4: np.array([0.1, 0.49])}
    # tick 0: from the start positions; 4 is 0.39 m away = range + 1.8 steps: it can close in
    assert links.candidates(start[1], {}, 0, start) == {2, 4}
    # later, one never heard is not waited for even where it started: it left (heard or not,
    # a UAV within the subscribed zones would have been heard at the tick before). Before,
    # an agent that flew to where a never-heard one had started waited 20 s a tick for it
    assert links.candidates(start[3] + 0.01, {}, 5, start) == set()
    # later: from the previous tick's states; 2 drifted out to range + 3 steps: it cannot be
    # within range this tick, so it is not waited for; 3 was never heard (far away)
    states = {2: _state(2, 4, 0.1 + 0.3 + 3 * step, 0.1), 4: _state(4, 4, 0.1, 0.1 + 0.3 + 1.5 * step)}
    assert links.candidates((0.1, 0.1), states, 5, start) == {4}
    # a state of this tick already in is not waited for again; one two ticks old is not either
    states[4] = _state(4, 5, 0.1, 0.2)
    states[2] = _state(2, 3, 0.2, 0.1)
    assert links.candidates((0.1, 0.1), states, 5, start) == set()
    # losing every neighbour last heard within range is a lost link; far ones do not count
    assert links.expected((0.1, 0.1), {2: _state(2, 5, 0.9, 0.9), 4: _state(4, 5, 0.1, 0.3)}) == {4}


class _Subscriptions:
    """The scope NeighbourLinks declares through, reduced to what it subscribed (the zoning
    logic is under test here; the real Zenoh exchange is in tests/test_run_e2e.py)."""

    def subscriber(self, key, cls, handler):
        return key

    def release(self, sub):
        pass


def test_every_uav_a_lockstep_tick_waits_for_publishes_where_it_listens():
    """Replayed on the 256-UAV example's own trajectories (8 s, `sim`), for every UAV as the
    listener: at every tick, every UAV within range of it is among the ones it waits for, and
    every one it waits for publishes its state in a zone it declared two ticks before (so the
    state comes). The second failed (UAV 7 waiting at tick 68 for 43, which had left the place
    it started from; in a real run, 159 for 79 from tick 62) while a UAV never heard was
    waited for by its start position."""
    from ground_station.simulate import simulate

    m = load_mission(REPO / "config/examples/uavs_256.toml", ["run.duration_s=8"])
    P = np.array([r.pos for r in simulate(m).ticks])  # (ticks, n, 2)
    ids = [v.id for v in m.vehicles]
    start = {v: P[0, j] for j, v in enumerate(ids)}
    probe = NeighbourLinks(m, ids[0], scope=_Subscriptions(), on_state=None, on_cell=None, lockstep=True)
    zone = [[probe.grid.chunk(p) for p in row] for row in P]  # where each UAV publishes at each tick
    states = [[_state(v, k, *P[k, j]) for j, v in enumerate(ids)] for k in range(len(P))]
    for li, me in enumerate(ids):
        links = NeighbourLinks(m, me, scope=_Subscriptions(), on_state=None, on_cell=None, lockstep=True)
        links.update(P[0, li], -2)  # subscribed before the first tick
        heard: dict[int, wire.UavState] = {}
        for k in range(len(P)):
            want = links.candidates(P[k - 1, li] if k else P[0, li], heard, k, start)
            near = np.flatnonzero(np.hypot(*(P[k] - P[k, li]).T) <= links.range_m)
            assert {ids[j] for j in near} - {me} <= want, (me, k)
            subs, declared = links.zones(), links.declared_tick
            for j, v in enumerate(ids):
                if v == me:
                    continue
                if zone[k][j] in subs and declared[zone[k][j]] <= k - 2:
                    heard[v] = states[k][j]
                elif v in want:
                    raise AssertionError(f"UAV {me} waits at tick {k} for {v}, which publishes where it does not listen")
            links.update(P[k, li], k)
