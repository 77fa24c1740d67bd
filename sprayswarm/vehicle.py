"""Vehicle model shared by the in-process simulation and the mock autopilots.

One function, :func:`step`, advances a batch of vehicles in the mission plane
for ``dt`` seconds toward their position setpoints, with a speed limit, an
acceleration limit, a spray pump and a tank. ``sim`` calls it for the whole
swarm at once; each mock autopilot in ``sim_bridge`` calls it with ``n = 1``.
Because both use this function, a lockstep distributed run reproduces ``sim``.

The horizontal position controller is first order: the commanded velocity is
``(setpoint - pos) / max(time_constant_s, dt)``, then limited. With
``time_constant_s`` equal to the control period and one step per period, a
setpoint ``p + u*dt`` makes the vehicle follow ``ṗ = u`` exactly (while the
limits are not active), which is the paper's first-order model (3.1).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

__all__ = ["VehicleParams", "VehicleState", "step", "limit_velocity"]


@dataclass(frozen=True)
class VehicleParams:
    """Physical limits of one airframe type (all vehicles in a batch share them)."""

    max_speed_mps: float = 1.0
    max_accel_mps2: float = 10.0
    time_constant_s: float = 0.1
    pump_max_rate: float = float("inf")
    """Largest spray rate the pump can deliver, in neutralizer units per second."""

    @classmethod
    def from_mission(cls, m) -> "VehicleParams":
        """The airframe of a mission (``vehicle_model``), with the position controller's time
        constant ``response_time_s``, by default the control period (see the module docstring)."""
        vm = m.vehicle_model
        tau = vm.response_time_s if vm.response_time_s is not None else m.control.period_s
        return cls(max_speed_mps=vm.max_speed_mps, max_accel_mps2=vm.max_accel_mps2,
                   time_constant_s=tau, pump_max_rate=vm.pump_max_rate)


@dataclass(frozen=True)
class VehicleState:
    """State of ``n`` vehicles. Arrays are never mutated in place."""

    pos: np.ndarray  # (n, 2) east_m, north_m
    vel: np.ndarray  # (n, 2) m/s
    tank: np.ndarray  # (n,) neutralizer units left (inf = unlimited)
    sprayed: np.ndarray  # (n,) cumulative neutralizer units released

    @classmethod
    def at_rest(cls, pos: np.ndarray, tank: np.ndarray | float = np.inf) -> "VehicleState":
        pos = np.asarray(pos, dtype=float).reshape(-1, 2)
        n = pos.shape[0]
        return cls(
            pos=pos.copy(),
            vel=np.zeros((n, 2)),
            tank=np.broadcast_to(np.asarray(tank, dtype=float), (n,)).copy(),
            sprayed=np.zeros(n),
        )


def limit_velocity(
    v_des: np.ndarray, v_prev: np.ndarray, dt: float, max_speed: float, max_accel: float
) -> np.ndarray:
    """Clip ``v_des`` (n,2) to ``|v| <= max_speed`` and ``|v - v_prev| <= max_accel*dt``."""
    v = np.asarray(v_des, dtype=float)
    dv = v - v_prev
    dv_max = max_accel * dt
    dv_norm = np.hypot(dv[:, 0], dv[:, 1])
    scale = np.ones_like(dv_norm)
    np.divide(dv_max, dv_norm, out=scale, where=dv_norm > dv_max)
    v = v_prev + dv * scale[:, None]
    speed = np.hypot(v[:, 0], v[:, 1])
    scale = np.ones_like(speed)
    np.divide(max_speed, speed, out=scale, where=speed > max_speed)
    return v * scale[:, None]


def step(
    state: VehicleState,
    setpoint: np.ndarray,
    spray_cmd: np.ndarray,
    dt: float,
    params: VehicleParams,
) -> tuple[VehicleState, np.ndarray]:
    """Advance ``n`` vehicles by ``dt`` seconds.

    Returns the new state and the spray rate actually delivered over the step
    (commanded rate, clipped to ``[0, pump_max_rate]`` and to what the tank holds).
    """
    if dt <= 0:
        raise ValueError(f"dt must be positive, got {dt}")
    setpoint = np.asarray(setpoint, dtype=float).reshape(state.pos.shape)
    tau = max(params.time_constant_s, dt)
    v_des = (setpoint - state.pos) / tau
    vel = limit_velocity(v_des, state.vel, dt, params.max_speed_mps, params.max_accel_mps2)
    pos = state.pos + vel * dt

    cmd = np.clip(np.asarray(spray_cmd, dtype=float).reshape(state.tank.shape), 0.0, params.pump_max_rate)
    rate = np.minimum(cmd, state.tank / dt)
    amount = rate * dt
    tank = np.where(np.isinf(state.tank), state.tank, np.maximum(state.tank - amount, 0.0))
    new = replace(state, pos=pos, vel=vel, tank=tank, sprayed=state.sprayed + amount)
    return new, rate
