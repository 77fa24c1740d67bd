"""Mission files for flying SITL vehicles with ``run --arm`` (a 40 m square, a software plume)."""

from __future__ import annotations

from pathlib import Path

from sprayswarm.config import load_mission
from sprayswarm.geo import GeoFrame

ORIGIN = (-35.363261, 149.165230, 584.0)  # ArduPilot SITL's default home (CMAC)
STARTS = [(8.0, 8.0), (16.0, 6.0), (6.0, 16.0)]


def sitl_mission(path: Path, vehicles: list[dict], *, speedup: float, duration_s: float = 40.0,
                 end_action: str = "land", extra: str = "", frame: str = "global_int") -> Path:
    """Write a real-time mission for SITL vehicles. Each entry of ``vehicles`` has ``connection``,
    ``flavour`` and optionally ``backend`` and ``agent_system_id``; they start at :data:`STARTS`
    (their SITL home)."""
    vs = []
    for i, v in enumerate(vehicles):
        east, north = STARTS[i]
        vs.append(f"""
[[vehicles]]
id = {i + 1}
system_id = {i + 1}
start_east_m = {east}
start_north_m = {north}
flavour = "{v['flavour']}"
connection = "{v['connection']}"
backend = "{v.get('backend', 'pymavlink')}"
agent_system_id = {v.get('agent_system_id', 255)}
tank_capacity = 60.0
""")
    path.write_text(f"""
name = "sitl"
[domain]
width_m = 40.0
height_m = 40.0
[geo]
origin_lat_deg = {ORIGIN[0]}
origin_lon_deg = {ORIGIN[1]}
origin_alt_m = {ORIGIN[2]}
flight_alt_m = 10.0
[plume]
k = 2.0
grid_nx = 40
grid_ny = 40
substeps = 2
[[plume.sources]]          # beyond the geofence (3 m inside the domain): centroids are fenced
east_m = 38.5
north_m = 38.5
profile = "exp"
amplitude = 20.0
decay_per_s = 0.05
[sensors]
nx = 9
ny = 9
[control]
algorithm = "consensus"
period_s = 0.5
k_p = 0.3
k_c = 0.2
k_a = 0.05
r_s = 12.0
max_speed_mps = 3.0
max_accel_mps2 = 2.0
geofence_margin_m = 3.0
[spray]
k_pr = 200.0
max_rate = 1.0
budget = "per_uav"
k_s = 20.0
servo_output = 9
pwm_min_us = 1000
pwm_max_us = 2000
[vehicle_model]
max_speed_mps = 5.0
max_accel_mps2 = 3.0
pump_max_rate = 1.0
[run]
clock = "realtime"
speedup = {speedup:g}
duration_s = {duration_s:g}
setpoint_frame = "{frame}"
end_action = "{end_action}"
link_timeout_s = {2.0 * speedup:g}   # stack seconds: 2 s of wall time on a loaded machine
autopilot_timeout_s = 120.0
{extra}
""" + "".join(vs))
    load_mission(path)  # a bad template fails here, not in the run
    return path


def home_of(path: Path, i: int) -> tuple[float, float, float, float]:
    """SITL ``--home`` (lat, lon, AMSL alt, heading) of vehicle ``i`` (0-based): its start."""
    m = load_mission(path)
    geo = GeoFrame.from_mission(m.geo)
    v = m.vehicles[i]
    lat, lon = geo.to_latlon(v.start_east_m, v.start_north_m)
    return lat, lon, m.geo.origin_alt_m, 0.0
