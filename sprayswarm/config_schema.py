"""The mission configuration's schema: every section of a mission file, its fields, their
defaults, descriptions and checks (pydantic models).

Every field has a description; where the paper has a symbol for it, the description starts
with that symbol. A check across sections raises :class:`_FieldError` naming the field, which
:mod:`sprayswarm.config` turns into a one-line :class:`ConfigError`. Reading files, layering
and CLI overrides are :mod:`sprayswarm.config`'s; import from there.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from .vehicle_ids import MAX_VEHICLE_ID

__all__ = ["ConfigError", "Mission", "MAX_VEHICLE_ID", "Domain", "Geo", "Source", "Plume", "Sensors", "Topology",
           "Control", "Spray", "VehicleModel", "Vehicle", "Run", "LinkFaults"]


class ConfigError(ValueError):
    """A mission file could not be read or is invalid. The message is one line."""


class _FieldError(ValueError):
    def __init__(self, field: str, problem: str):
        super().__init__(problem)
        self.field = field
        self.problem = problem


NETWORK_URL_SCHEMES = ("udpin", "udpout", "udp", "udpbcast", "tcp", "tcpin")
"""pymavlink's network URL schemes: ``SCHEME:HOST:PORT``."""


def validate_mavlink_url(url: str) -> str:
    """``url`` if it is ``mock``, a network URL ``SCHEME:HOST:PORT`` (:data:`NETWORK_URL_SCHEMES`,
    port 1..65535) or a serial device (anything else, such as ``/dev/ttyUSB0:57600``); else
    ``ValueError``. ``udpin:127.0.0.1:99999`` failed inside pymavlink with a traceback and
    ``udpin:127.0.0.1:x`` as a bare ``invalid literal for int()``."""
    scheme, sep, rest = url.partition(":")
    if url == "mock" or not sep or scheme not in NETWORK_URL_SCHEMES:
        if not url.strip():
            raise ValueError("expected 'mock' or a MAVLink URL such as udpin:127.0.0.1:14541, got ''")
        return url
    host, colon, port = rest.rpartition(":")
    if not colon or not host:
        raise ValueError(f"{url!r}: expected {scheme}:HOST:PORT")
    if not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"{url!r}: expected a port in 1..65535, got {port!r}")
    return url


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True, ser_json_inf_nan="constants")


AUTO_LOCKSTEP_SPEEDUP = 5.0
AUTO_LOCKSTEP_SPEEDUP_MAX_VEHICLES = 64
"""``run.speedup = "auto"`` in lockstep: the real-time clock around the mission (the mock
autopilots' seconds, the take-off and the landing) runs 5 times faster for a swarm of up to 64
vehicles (docs/benchmark-log.md, 2026-12-24 night: the paper case's take-off 3.4 s → 0.7 s). A larger swarm's start-up
is bound by the CPU, not the clock, and the mocks' streams, 5 times as many a wall second, would
slow it (256 UAVs at 5×: a mode command went unanswered)."""

AUTO_LOCKSTEP_SPEEDUP_MAX_PROCESSES = 16
"""…and for up to this many agent processes (``run.agent_hosts``: one a vehicle with
``"per_vehicle"``, N with an integer). At 5× PX4's offboard-loss timeout (``COM_OF_LOSS_T``,
1 s of the stack's clock) is 0.2 s of the wall clock, and 64 agent processes on 2 cores starved
one take-off's setpoint stream that long: its mock PX4 left OFFBOARD for LAND and the run
stopped (docs/benchmark-log.md, 2026-12-24 late night). Agent hosts ("auto") step their agents
on one loop thread and stream setpoints from one timer thread, and keep 5×."""

# MAX_VEHICLE_ID (sprayswarm.vehicle_ids, one bound for configs and command lines): vehicle ids
# are 1..50000 (the wire allows 1..65535); a mock's default UDP port is 14540 + id.

PosFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Finite = Annotated[float, Field(allow_inf_nan=False)]
PosOrInf = Annotated[float, Field(gt=0)]  # NaN is rejected by gt; inf means "no limit"
NonNegOrInf = Annotated[float, Field(ge=0)]


class Domain(_Model):
    width_m: PosFloat = Field(1.0, description="Ω: east extent of the rectangular domain, metres.")
    height_m: PosFloat = Field(1.0, description="Ω: north extent of the rectangular domain, metres.")


class Geo(_Model):
    origin_lat_deg: float = Field(
        47.397742, ge=-90, le=90, description="Latitude of the domain's south-west corner (WGS84 degrees)."
    )
    origin_lon_deg: float = Field(
        8.545594, ge=-180, le=180, description="Longitude of the domain's south-west corner (WGS84 degrees)."
    )
    origin_alt_m: Finite = Field(488.0, description="AMSL altitude of the mission origin, metres.")
    flight_alt_m: PosFloat = Field(10.0, description="Flight altitude above alt_reference, metres.")
    alt_reference: Literal["takeoff", "origin"] = Field(
        "takeoff",
        description="What flight_alt_m is above. 'takeoff': each vehicle's own altitude (its EKF's) on "
        "the ground at pre-flight, so a GNSS altitude error or a wrong origin_alt_m moves neither its "
        "climb nor its height over the ground. 'origin': origin_alt_m (AMSL), one plane for the swarm; "
        "pre-flight then checks each home against it (home_alt_tolerance_m).",
    )
    home_alt_tolerance_m: PosFloat = Field(
        5.0,
        description="Pre-flight check with alt_reference 'origin': how far a vehicle's home (AMSL) may be "
        "from origin_alt_m, metres. A wrong origin_alt_m would move every vehicle by as much.",
    )


class Source(_Model):
    east_m: NonNegFloat = Field(description="d_j: source position, east metres.")
    north_m: NonNegFloat = Field(description="d_j: source position, north metres.")
    profile: Literal["exp", "constant", "pulse"] = Field(
        "exp", description="Time profile of f_d: 'exp' = amplitude·e^(−decay·t), 'constant', or 'pulse'."
    )
    amplitude: NonNegFloat = Field(
        20.0, description="f_d amplitude: release rate at t=0 (exp) or the constant/pulse rate, units/s."
    )
    decay_per_s: NonNegFloat = Field(1.0, description="Decay rate of the 'exp' profile, 1/s.")
    start_s: NonNegFloat = Field(0.0, description="Pulse start time, s.")
    duration_s: NonNegFloat = Field(1.0, description="Pulse duration, s.")
    path: list[tuple[Finite, Finite, Finite]] | None = Field(
        None, description="Moving source: waypoints [t_s, east_m, north_m], linearly interpolated."
    )


class Plume(_Model):
    k: NonNegFloat = Field(0.01, description="k: diffusion coefficient, m²/s.")
    grid_nx: int = Field(101, ge=3, le=4001, description="PDE grid cells along east (independent of sensors).")
    grid_ny: int = Field(101, ge=3, le=4001, description="PDE grid cells along north.")
    substeps: int = Field(10, ge=1, le=10000, description="Implicit PDE steps per control period.")
    solver: Literal["auto", "dct", "dct-exact", "sparse"] = Field(
        "auto", description="'dct' fast backward-Euler path (no wind), 'dct-exact' the exact-in-time DCT "
        "propagator (no wind), 'sparse' general path (splu), 'auto' picks dct or sparse."
    )
    wind_east_mps: Finite = Field(0.0, description="Uniform wind (advection) toward east, m/s. The paper has none.")
    wind_north_mps: Finite = Field(0.0, description="Uniform wind toward north, m/s.")
    sources: list[Source] = Field(default_factory=list, description="f_d: pollution sources.")


class Sensors(_Model):
    nx: int = Field(29, ge=1, le=1000, description="Sensor mesh columns, evenly spaced in the open domain.")
    ny: int = Field(29, ge=1, le=1000, description="Sensor mesh rows.")
    positions: list[tuple[NonNegFloat, NonNegFloat]] | None = Field(
        None, min_length=1, description="Explicit sensor positions [east_m, north_m]; overrides nx/ny (leave it "
        "out for the nx × ny mesh: an empty list is refused, not read as the mesh)."
    )
    noise_std: NonNegFloat = Field(0.0, description="Std. dev. of additive Gaussian sensor noise, concentration units.")
    detection_limit: NonNegFloat = Field(
        0.0, description="Limit of detection: a reading below it reads 0, concentration units. The paper's sensors have none.")
    roundoff_floor: NonNegFloat = Field(
        1e-14, le=1e-3,
        description="A reading below this fraction of the field's largest value reads 0: far from the plume the "
                    "solver's field is its roundoff (about 1e-17 of the peak), and steering by it makes runs depend "
                    "on the CPU's last bits (README, Paper fidelity, Numerics). 0 reads roundoff as signal.")
    failed: list[int] = Field(default_factory=list, description="Ids (0-based, row-major) of failed sensors.")
    failed_fraction: float = Field(0.0, ge=0, lt=1, description="Fraction of sensors failed at random (seeded).")
    rate_hz: PosFloat = Field(10.0, description="Sensor publication rate, Hz (distributed runs).")
    max_age_s: PosFloat = Field(0.5, description="Readings older than this are excluded by agents, s.")
    transport: Literal["per_sensor", "tiles"] = Field(
        "per_sensor",
        description="How readings travel: each sensor on its own key (as mesh nodes do), or one SensorBatch "
        "per tile (as a mesh gateway forwards them; far fewer messages).",
    )
    tiles_x: int = Field(8, ge=1, le=256, description="Tiles along east for transport = 'tiles'.")
    tiles_y: int = Field(8, ge=1, le=256, description="Tiles along north for transport = 'tiles'.")


class Topology(_Model):
    inside: list[int] = Field(description="The set of vehicle ids inside the affected area for this entry.")
    L1: list[list[Finite]] = Field(description="L1 of U = L1·P − L2·P̄ (paper eq. 5.1), rows/cols in vehicle order.")
    L2: list[list[Finite]] = Field(description="L2 of U = L1·P − L2·P̄ (paper eq. 5.1).")


class Control(_Model):
    algorithm: Literal["cvt", "consensus"] = Field("consensus", description="Controller name in the registry.")
    dynamics: Literal["first_order", "second_order"] = Field(
        "first_order", description="Vehicle model of the controller: (3.1)/(3.2) or (3.3)/(3.4)."
    )
    period_s: PosFloat = Field(0.1, description="Control (and sensor) update period, s.")
    k_p: NonNegFloat = Field(1.0, description="k_p: CVT gain of (3.2)/(3.4)/(4.6), 1/s.")
    k_d: NonNegFloat = Field(1.0, description="k_d: viscous damping of (3.4), 1/s.")
    k_c: NonNegFloat = Field(1.0, description="k_ij: consensus weight of (4.2)/(4.4)/(4.6), 1/s.")
    k_a: NonNegFloat = Field(0.1, description="k_a: affected-area threshold on P_total_i (pollutant units).")
    r_s: PosFloat = Field(0.3, description="r_s: sensing radius of each UAV, metres (C_i in (3.5)).")
    comm_range_m: PosFloat = Field(1e9, description="Communication range between UAVs, metres (g_ij from state). "
                                   "Shorter than the domain's diagonal: agents exchange states and cells "
                                   "on zone keys and hear only the zones in range (docs/protocol.md).")
    max_speed_mps: PosFloat = Field(1.0, description="k_v: speed limit |ṗ_i| < k_v, m/s.")
    max_accel_mps2: PosFloat = Field(10.0, description="k_a (in 2.3): acceleration limit |p̈_i| < k_a, m/s².")
    geofence_margin_m: NonNegFloat = Field(0.0, description="Setpoints stay this far inside the domain, metres.")
    topology: Literal["derived", "explicit"] = Field(
        "derived", description="'derived': g_ij from who is inside and comm range; 'explicit': use the matrices."
    )
    explicit: list[Topology] = Field(default_factory=list, description="Explicit L1/L2 matrices, keyed by inside set.")


class Spray(_Model):
    k_pr: NonNegFloat = Field(0.05, description="k_pr: spray gain of (3.5), (units/s) per concentration unit "
                              "(law 'mass': per pollutant unit, 1/s).")
    law: Literal["mean", "mass"] = Field(
        "mean", description="What (3.5) multiplies by k_pr: 'mean', the mean concentration over V̄_i as the paper "
        "prints it; or 'mass', the pollutant P_total_i = ∫ρ over V̄_i, which sprays a fixed fraction of what the "
        "UAV senses however small its cell (README 'Paper fidelity', constraint 12).")
    max_rate: PosOrInf = Field(
        math.inf, description="Saturation of each spray rate, units/s (the paper's [−2, 0] → 2). inf = none."
    )
    footprint_radius_m: PosFloat = Field(
        0.05, description="Spray footprint radius, metres: σ for gaussian, the radius for disc, and for cell the radius "
        "of the disc C_i that bounds the UAV's cell (set it to control.r_s for the paper's V̄_i = V_i ∩ C_i).")
    footprint: Literal["gaussian", "disc", "cell"] = Field(
        "gaussian", description="Spray footprint: gaussian or disc under the UAV, or cell: spread over the UAV's "
        "Voronoi cell within footprint_radius_m in proportion to the pollutant there (a model of the paper's f_c, "
        "not a nozzle; README 'Paper fidelity').")
    budget: Literal["none", "per_uav", "swarm"] = Field(
        "none", description="Which budget k_s limits: none, each UAV's tank, or the swarm total."
    )
    k_s: PosOrInf = Field(math.inf, description="k_s: spray budget (per UAV or swarm total), neutralizer units.")
    swarm_count: Literal["ledger", "heard"] = Field(
        "ledger", description="budget = 'swarm': how a UAV counts the swarm's spray. 'ledger': an upper bound from "
        "its spray ledger (every UAV's newest known total, passed on one hop a tick), so k_s holds on any "
        "communication graph, conservatively while UAVs are out of touch. 'heard': only the UAVs it hears this "
        "tick, exact only when every UAV hears every other. The two are equal with full communication.")
    pwm_min_us: int = Field(1000, ge=500, le=2500, description="ArduPilot: PWM for zero spray rate, µs.")
    pwm_max_us: int = Field(2000, ge=500, le=2500, description="ArduPilot: PWM for the pump's max rate, µs.")
    servo_output: int = Field(9, ge=1, le=32, description="ArduPilot: servo output driving the pump (SERVOn_FUNCTION=0).")
    actuator_index: int = Field(1, ge=1, le=6, description="PX4: DO_SET_ACTUATOR index (Peripheral via Actuator Set n).")
    px4_pump_output: int = Field(
        5, ge=1, le=16,
        description="PX4: the output wired to the pump, whose function (PWM_MAIN_FUNCn or the SITL's output "
                    "function) is Peripheral via Actuator Set n = 300 + actuator_index. The agent reads it back "
                    "from SERVO_OUTPUT_RAW to confirm the pump follows the command.")

    @model_validator(mode="after")
    def _pwm_order(self) -> "Spray":
        if self.pwm_max_us <= self.pwm_min_us:
            raise ValueError("pwm_max_us must be greater than pwm_min_us")
        return self


class VehicleModel(_Model):
    max_speed_mps: PosFloat = Field(1.0, description="Airframe speed limit used by the vehicle model, m/s.")
    max_accel_mps2: PosFloat = Field(10.0, description="Airframe acceleration limit, m/s².")
    response_time_s: PosFloat | None = Field(
        None, description="Time constant of the vehicle's first-order response to a position setpoint, s "
                          "(default: control.period_s, the paper's model ṗ = u). `python -m ground_station "
                          "fit-vehicle RUN` fits it, with the two limits, to a real or SITL vehicle.")
    pump_max_rate: PosOrInf = Field(10.0, description="Pump's largest spray rate, units/s (maps to pwm_max_us / +1).")
    climb_rate_mps: PosFloat = Field(5.0, description="Mock autopilot climb/descent rate, m/s.")
    battery_drain_pct_per_s: NonNegFloat = Field(0.05, description="Mock battery drain, % per s.")


class Vehicle(_Model):
    id: int = Field(ge=1, le=MAX_VEHICLE_ID, description="Vehicle id (1-based, unique). Up to 250 it is also the "
                    "default MAVLink system id; above, the default is (id - 1) mod 250 + 1.")
    start_east_m: NonNegFloat = Field(description="p_i(0): start position, east metres.")
    start_north_m: NonNegFloat = Field(description="p_i(0): start position, north metres.")
    flavour: Literal["px4", "ardupilot"] = Field("px4", description="Autopilot flavour.")
    system_id: int | None = Field(None, ge=1, le=254, description="MAVLink system id (default: id, see id). "
                                  "Unique among vehicles that are not mock: real autopilots may share a radio "
                                  "network, while each mock has a link of its own.")
    component_id: int = Field(1, ge=1, le=255, description="Autopilot MAVLink component id.")
    agent_system_id: int = Field(
        255, ge=1, le=255,
        description="MAVLink system id the vehicle's agent sends as (component 190), the GCS identity the "
                    "autopilot's failsafe counts: ArduPilot's SYSID_MYGCS (MAV_GCS_SYSID from 4.7) must equal it, "
                    "which the pre-flight checklist checks. 255 is also QGroundControl's and Mission Planner's: "
                    "with one of them on the same autopilot, give the agent an id of its own (and set the "
                    "parameter to it), or that ground station's heartbeats keep ArduPilot's GCS failsafe from "
                    "firing when the agent dies. Mock: the mock's parameter is set to it.")
    connection: str = Field(
        "mock", description="'mock' (sim_bridge) or a MAVLink URL: udpin:/udpout:/tcp:HOST:PORT, /dev/ttyUSB0:57600."
    )
    mavlink_port: int | None = Field(None, ge=1024, le=65535, description="Mock: UDP port (default 14540+id).")
    tank_capacity: NonNegOrInf = Field(math.inf, description="Physical neutralizer tank, units (inf = unlimited).")
    backend: Literal["pymavlink", "mavsdk"] = Field("pymavlink", description="Agent's autopilot backend.")
    signing_key_file: str | None = Field(None, description="MAVLink 2 signing key file (32 bytes or 64 hex chars).")
    autopilot_params: dict[str, float] = Field(
        default_factory=dict,
        description="Mock: autopilot parameters set on top of the documented companion-loss set "
        "(sim_bridge/failsafe.py), e.g. {COM_OBL_RC_ACT = 5}. A real vehicle's are set on the vehicle.",
    )

    @field_validator("connection")
    @classmethod
    def _url(cls, v: str) -> str:
        return validate_mavlink_url(v)

    @property
    def sysid(self) -> int:
        if self.system_id is not None:
            return self.system_id
        return self.id if self.id <= 250 else (self.id - 1) % 250 + 1

    @property
    def port(self) -> int:
        return self.mavlink_port if self.mavlink_port is not None else 14540 + self.id


ZENOH_LEASE_RANGE_S = (1.0, 600.0)
"""``run.zenoh_lease_s``'s bounds (and ``python -m onboard --zenoh-lease-s``'s), s."""


class Run(_Model):
    duration_s: PosFloat = Field(10.0, description="Final time of the mission, s.")
    clock: Literal["lockstep", "realtime"] = Field("lockstep", description="Distributed run clock mode.")
    seed: int = Field(0, ge=0, description="Seed of every random generator in the run.")
    setpoint_frame: Literal["local_ned", "global_int"] = Field(
        "global_int", description="MAVLink setpoint frame: SET_POSITION_TARGET_LOCAL_NED or _GLOBAL_INT."
    )
    router_listen: list[str] = Field(
        default_factory=lambda: ["tcp/127.0.0.1:7447"], description="Zenoh router listen endpoints."
    )
    zenoh_lease_s: float = Field(
        10.0, ge=ZENOH_LEASE_RANGE_S[0], le=ZENOH_LEASE_RANGE_S[1],
        description="Zenoh link lease of every process of the mission (transport/link/tx/lease, Zenoh's 10 s "
                    "by default), s: a process whose link dies without closing (a companion computer that lost "
                    "power, a cut radio link) is dropped by the router, and its agents' liveliness tokens with "
                    "it, this long after it last spoke. Shorter: the swarm counts a silent agent lost sooner "
                    "(and a lockstep run waits less for it); longer: a flaky radio link's gaps are ridden out. "
                    "A process's own lease is what the router applies to it.")
    end_action: Literal["land", "rtl"] = Field("land", description="What vehicles do at the end of the mission.")
    link_timeout_s: PosFloat = Field(3.0, description="Agent failsafe: Zenoh link silence before hold then RTL, s.")
    autopilot_timeout_s: PosFloat = Field(15.0, description="Agent exits if its autopilot never answers, s.")
    battery_low_pct: float = Field(20.0, ge=0, le=100, description="Agent failsafe: battery below this → stop spraying, RTL, %.")
    battery_min_arm_pct: float = Field(50.0, ge=0, le=100, description="Pre-flight check: battery needed to arm, %.")
    speedup: Annotated[float, Field(ge=1.0, le=100.0)] | Literal["auto"] = Field(
        "auto",
        description="The stack's real-time clock runs this many times faster than the wall clock. Real time: to fly "
                    "SITL started with --speedup N (ArduPilot) or PX4_SIM_SPEED_FACTOR=N: control periods, the "
                    "rates the stack sends at (setpoints, heartbeats) and its timeouts scale by N. Lockstep (mock "
                    "autopilots only): the mission's ticks follow the ground station's clock whatever N is; N "
                    "speeds up what runs on the real-time clock around them (the mocks' own seconds, the take-off "
                    "and the landing). \"auto\": 1 in real time; in lockstep "
                    f"{AUTO_LOCKSTEP_SPEEDUP:g} for up to {AUTO_LOCKSTEP_SPEEDUP_MAX_VEHICLES} vehicles in up to "
                    f"{AUTO_LOCKSTEP_SPEEDUP_MAX_PROCESSES} agent processes, 1 otherwise (a larger swarm's start-up is "
                    "bound by the CPU, and N times the mocks' traffic would slow it; many agent processes on few "
                    "cores can starve a take-off's setpoint stream past PX4's offboard-loss timeout, N times shorter "
                    "in wall time).")
    agent_hosts: Literal["auto", "per_vehicle"] | Annotated[int, Field(ge=1)] = Field(
        "auto", description="How `run` lays out the agents of mock vehicles: \"per_vehicle\" (one process each, "
        "as on companion computers), N (that many agent hosts, each several agents in one process) or \"auto\" "
        "(one host per usable core, with at least 8 agents a host). A vehicle whose connection is not mock always gets a "
        "process of its own.")

    host_loop: Literal["shared", "threads"] = Field(
        "shared", description="How an agent host runs its agents' mission ticks: \"shared\" (one thread steps every "
        "hosted agent, each waiting for its messages without a thread of its own; a blocking action such as a "
        "failsafe's mode change runs on the agent's own thread) or \"threads\" (each agent's ticks on its own "
        "thread, as a lone agent on its companion computer runs them). The agents' code and results are the same.")

    host_startup_slots: int = Field(
        64, ge=1, le=4096, description="Agents of one agent host that start at once (connect to their autopilot, "
        "pre-flight, take off); the others wait their turn with their link closed. Bounds the start-up load of a "
        "large software swarm; a lone agent has no such limit.")

    @field_validator("speedup", mode="before")
    @classmethod
    def _speedup(cls, v):
        if v == "auto" or (isinstance(v, (int, float)) and not isinstance(v, bool) and 1.0 <= v <= 100.0):
            return v
        raise ValueError("expected \"auto\" or a factor from 1 to 100")

    @field_validator("agent_hosts", mode="before")
    @classmethod
    def _hosts(cls, v):
        if v in ("auto", "per_vehicle") or (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
            return v
        raise ValueError(f"expected \"auto\", \"per_vehicle\" or a number of hosts >= 1")


Fraction = Annotated[float, Field(ge=0, lt=1, allow_inf_nan=False)]


class LinkFaults(_Model):
    """Seeded faults on the links, for tests and benchmarks (off by default). They start with the
    mission clock and stop at its end, so pre-flight and landing run on a clean link. Zenoh:
    what every agent receives (sensor readings, states, cells, the clock's sense ticks). MAVLink:
    every frame between each mock autopilot and its agent, in both directions."""

    zenoh_drop: Fraction = Field(0.0, description="Fraction of Zenoh samples an agent drops on receipt.")
    zenoh_duplicate: Fraction = Field(0.0, description="Fraction of Zenoh samples an agent receives twice.")
    zenoh_delay: Fraction = Field(0.0, description="Fraction of Zenoh samples an agent receives late.")
    zenoh_delay_s: NonNegFloat = Field(0.05, description="How late a delayed Zenoh sample arrives, s.")
    mavlink_drop: Fraction = Field(0.0, description="Fraction of MAVLink frames lost, each direction.")
    mavlink_duplicate: Fraction = Field(0.0, description="Fraction of MAVLink frames delivered twice, each direction.")
    mavlink_delay: Fraction = Field(0.0, description="Fraction of MAVLink frames delivered late, each direction.")
    mavlink_delay_s: NonNegFloat = Field(0.05, description="How late a delayed MAVLink frame arrives, s.")

    @property
    def active(self) -> bool:
        return any(getattr(self, f) > 0 for f in ("zenoh_drop", "zenoh_duplicate", "zenoh_delay", "mavlink_drop",
                                                     "mavlink_duplicate", "mavlink_delay"))


class Mission(_Model):
    name: str = Field("sprayswarm", pattern=r"^[A-Za-z0-9_\-]+$", description="Mission name (Zenoh namespace chunk).")
    description: str = Field("", description="Free text.")
    domain: Domain = Field(default_factory=Domain)
    geo: Geo = Field(default_factory=Geo)
    plume: Plume = Field(default_factory=Plume)
    sensors: Sensors = Field(default_factory=Sensors)
    control: Control = Field(default_factory=Control)
    spray: Spray = Field(default_factory=Spray)
    vehicle_model: VehicleModel = Field(default_factory=VehicleModel)
    vehicles: list[Vehicle] = Field(min_length=1, description="The UAVs, in vehicle order.")
    run: Run = Field(default_factory=Run)
    link_faults: LinkFaults = Field(default_factory=LinkFaults)

    @field_validator("vehicles")
    @classmethod
    def _unique_ids(cls, v: list[Vehicle]) -> list[Vehicle]:
        ids = [x.id for x in v]
        if len(set(ids)) != len(ids):
            raise ValueError(f"vehicle ids must be unique, got {ids}")
        sysids = [x.sysid for x in v if x.connection != "mock"]
        if len(set(sysids)) != len(sysids):
            raise ValueError(f"MAVLink system ids of real vehicles must be unique, got {sysids}")
        return v

    @model_validator(mode="after")
    def _inside_domain(self) -> "Mission":
        w, h = self.domain.width_m, self.domain.height_m
        for i, v in enumerate(self.vehicles):
            if not (0 <= v.start_east_m <= w and 0 <= v.start_north_m <= h):
                raise _FieldError(
                    f"vehicles.{i}.start_east_m",
                    f"vehicle {v.id} starts at ({v.start_east_m}, {v.start_north_m}), outside the domain "
                    f"[0, {w}]×[0, {h}]",
                )
        for i, s in enumerate(self.plume.sources):
            times = [p[0] for p in (s.path or [])]
            if any(b <= a for a, b in zip(times, times[1:])):
                raise _FieldError(f"plume.sources.{i}.path", f"expected strictly increasing times t_s, got {times}")
            pts = [(s.east_m, s.north_m)] + [(p[1], p[2]) for p in (s.path or [])]
            for x, y in pts:
                if not (0 <= x <= w and 0 <= y <= h):
                    raise _FieldError(f"plume.sources.{i}", f"source point ({x}, {y}) outside the domain")
        for i, p in enumerate(self.sensors.positions or []):
            if not (0 <= p[0] <= w and 0 <= p[1] <= h):
                raise _FieldError(f"sensors.positions.{i}", f"sensor ({p[0]}, {p[1]}) outside the domain")
        n_sensors = len(self.sensors.positions) if self.sensors.positions else self.sensors.nx * self.sensors.ny
        for s in self.sensors.failed:
            if not 0 <= s < n_sensors:
                raise _FieldError("sensors.failed", f"sensor id {s} out of range 0..{n_sensors - 1}")
        n = len(self.vehicles)
        ids = {v.id for v in self.vehicles}
        for i, t in enumerate(self.control.explicit):
            for m, name in ((t.L1, "L1"), (t.L2, "L2")):
                if len(m) != n or any(len(r) != n for r in m):
                    raise _FieldError(f"control.explicit.{i}.{name}", f"expected a {n}×{n} matrix")
            if not set(t.inside) <= ids:
                raise _FieldError(f"control.explicit.{i}.inside", f"unknown vehicle ids {sorted(set(t.inside) - ids)}")
        if self.control.topology == "explicit" and not self.control.explicit:
            raise _FieldError("control.explicit", "topology = 'explicit' needs at least one [[control.explicit]] entry")
        if self.spray.budget != "none" and math.isinf(self.spray.k_s):
            raise _FieldError("spray.k_s", f"budget = '{self.spray.budget}' needs a finite k_s")
        if self.run.duration_s / self.control.period_s + 1e-9 < 1:  # layout.tick_count's rule: no tick
            raise _FieldError("run.duration_s", f"{self.run.duration_s} s is shorter than one control period "
                              f"(control.period_s = {self.control.period_s} s): the mission would have no tick")
        if self.run.clock == "lockstep" and any(v.connection != "mock" for v in self.vehicles):
            real = [v.id for v in self.vehicles if v.connection != "mock"]
            raise _FieldError("run.clock", f"vehicles {real} are real autopilots: they cannot run in lockstep; "
                              "use clock = 'realtime'")
        if self.plume.solver.startswith("dct") and (self.plume.wind_east_mps or self.plume.wind_north_mps):
            raise _FieldError("plume.solver", f"the '{self.plume.solver}' fast path cannot model wind; "
                              "use 'sparse' or 'auto'")
        return self

    # Convenience -----------------------------------------------------------
    @property
    def speedup(self) -> float:
        """``run.speedup`` resolved: how many of the stack's real-time seconds pass in one wall second."""
        if self.run.speedup != "auto":
            return float(self.run.speedup)
        hosts = self.run.agent_hosts
        processes = len(self.vehicles) if hosts == "per_vehicle" else (hosts if isinstance(hosts, int) else 1)
        if (self.run.clock == "lockstep" and len(self.vehicles) <= AUTO_LOCKSTEP_SPEEDUP_MAX_VEHICLES
                and processes <= AUTO_LOCKSTEP_SPEEDUP_MAX_PROCESSES):
            return AUTO_LOCKSTEP_SPEEDUP
        return 1.0

    @property
    def vehicle_ids(self) -> list[int]:
        return [v.id for v in self.vehicles]

    def vehicle(self, vid: int) -> Vehicle:
        for v in self.vehicles:
            if v.id == vid:
                return v
        raise KeyError(f"no vehicle with id {vid} in mission {self.name!r}")
