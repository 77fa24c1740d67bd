"""CVT motion laws, speed/acceleration limits and the geofence (paper Section 3).

Pipeline of one tick, per UAV (every function is row-wise: row ``i`` uses only row ``i``):

1. a control input ``u_i`` (e.g. :func:`cvt_command`, law (3.2));
2. the dynamics turn it into a desired velocity (:data:`DYNAMICS`): first order ``v = u``
   (3.1), second order ``v = v_prev + (u - k_d v_prev) dt`` (3.3)/(3.4);
3. :func:`limit_and_fence`: a braking-aware fence caps the velocity toward each wall so the
   UAV can always stop inside the fenced box, ``sprayswarm.vehicle.limit_velocity`` applies
   ``|v| <= k_v`` and ``|Δv| <= a_max dt``, and the setpoint ``p + v dt`` is finally clipped
   into ``[margin, W - margin] x [margin, H - margin]`` (a setpoint never leaves the domain).

Guarantees of :func:`limit_and_fence` (to rounding) for a UAV inside the fenced box with
``|v_prev| <= k_v``: the setpoint is inside the box and ``|v| <= k_v``; ``|v - v_prev| <= a_max dt``
holds too whenever ``v_prev`` itself respects the braking caps, which the output always does,
so in closed loop (the vehicle follows the planned velocity) all three hold every tick. If a
state violates the caps (a UAV faster than it may be near a wall) the fence wins over the
acceleration bound; if a UAV is outside the box the setpoint still goes into the box and the
velocity output may then exceed ``k_v`` (the vehicle model applies its limits anyway).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

import numpy as np

from sprayswarm.vehicle import limit_velocity

__all__ = [
    "cvt_command",
    "first_order_velocity",
    "second_order_velocity",
    "DYNAMICS",
    "stopping_speed",
    "velocity_bounds",
    "limit_and_fence",
]

log = logging.getLogger(__name__)


def cvt_command(pos: np.ndarray, centroid: np.ndarray, k_p: float) -> np.ndarray:
    """Law (3.2): ``u_i = -k_p (p_i - p̄_i)``, ``(n, 2)`` (m/s, or m/s² for second order)."""
    return -k_p * (np.asarray(pos, dtype=float) - np.asarray(centroid, dtype=float))


def first_order_velocity(u: np.ndarray, vel: np.ndarray, k_d: float, dt_s: float) -> np.ndarray:
    """First-order model (3.1) ``ṗ = u``: the desired velocity is ``u`` itself."""
    return np.asarray(u, dtype=float)


def second_order_velocity(u: np.ndarray, vel: np.ndarray, k_d: float, dt_s: float) -> np.ndarray:
    """Second-order model (3.3) with law (3.4): ``a = u - k_d v``, ``v_new = v + a dt``."""
    vel = np.asarray(vel, dtype=float)
    return vel + (np.asarray(u, dtype=float) - k_d * vel) * dt_s


DYNAMICS: dict[str, Callable[[np.ndarray, np.ndarray, float, float], np.ndarray]] = {
    "first_order": first_order_velocity,
    "second_order": second_order_velocity,
}
"""Desired-velocity function by ``ControlParams.dynamics``: ``f(u, vel, k_d, dt_s)``."""


def stopping_speed(distance_m: np.ndarray, dt_s: float, decel_mps2: float) -> np.ndarray:
    """Largest speed toward a wall ``distance_m`` away from which a UAV can still stop short of it.

    Discrete braking curve: the UAV moves ``v dt`` this tick, then its speed drops by
    ``decel dt`` per tick. With ``A = decel dt`` the distance covered from speed ``v`` is
    ``g(v) = dt Σ_{m>=0} max(v - m A, 0)``; this returns ``g⁻¹(d)`` (m/s). With an infinite
    deceleration it is ``d / dt`` (no overshoot within the tick).
    """
    d = np.maximum(np.asarray(distance_m, dtype=float), 0.0)
    if math.isinf(decel_mps2):
        return d / dt_s
    a_step = decel_mps2 * dt_s
    big_d = d / (a_step * dt_s)
    k = np.floor((np.sqrt(8.0 * big_d + 1.0) - 1.0) * 0.5)
    return (d / dt_s + a_step * k * (k + 1.0) * 0.5) / (k + 1.0)


def velocity_bounds(
    pos: np.ndarray, lo_m: np.ndarray, hi_m: np.ndarray, dt_s: float, max_accel_mps2: float
) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis velocity caps ``(v_lo, v_hi)``, each ``(n, 2)``, from the braking curve.

    Each axis may use ``a_max / √2`` to brake, so braking on both axes at once (a corner)
    stays within ``|Δv| <= a_max dt``.
    """
    pos = np.asarray(pos, dtype=float)
    decel = max_accel_mps2 / math.sqrt(2.0)
    v_hi = stopping_speed(hi_m - pos, dt_s, decel)
    v_lo = -stopping_speed(pos - lo_m, dt_s, decel)
    return v_lo, v_hi


def limit_and_fence(
    v_des: np.ndarray,
    pos: np.ndarray,
    vel: np.ndarray,
    dt_s: float,
    max_speed_mps: float,
    max_accel_mps2: float,
    lo_m: np.ndarray,
    hi_m: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Limit a desired velocity and fence the setpoint. Returns ``(setpoint (n,2) m, velocity (n,2) m/s)``.

    ``velocity = (setpoint - pos) / dt`` (exactly the limited velocity when the final clip
    did not bind). See the module docstring for the guarantees.
    """
    pos = np.asarray(pos, dtype=float)
    vel = np.asarray(vel, dtype=float)
    v_lo, v_hi = velocity_bounds(pos, lo_m, hi_m, dt_s, max_accel_mps2)
    v_cmd = np.clip(v_des, v_lo, v_hi)
    v1 = limit_velocity(v_cmd, vel, dt_s, max_speed_mps, max_accel_mps2)

    # limit_velocity scales Δv uniformly, which can leave an axis faster than its cap when
    # the previous velocity was over it. Walk back along the segment from the braking
    # velocity v_base (feasible) to v1 until every cap holds.
    over = (v1 > v_hi) | (v1 < v_lo)
    if over.any():
        v_base = np.clip(vel, v_lo, v_hi)
        step = v1 - v_base
        room = np.where(v1 > v_hi, v_hi - v_base, v_lo - v_base)
        safe = np.where(over, step, 1.0)
        frac = np.where(over, room / safe, 1.0)
        t = np.clip(frac.min(axis=1), 0.0, 1.0)
        walked = over.any(axis=1)
        v1 = np.where(walked[:, None], v_base + t[:, None] * step, v1)
        # only the walked rows can be over k_v here (if v_prev was); never touch the others,
        # so a row's result does not depend on the other rows
        speed = np.hypot(v1[:, 0], v1[:, 1])
        too_fast = walked & (speed > max_speed_mps)
        if too_fast.any():
            scale = np.where(too_fast, max_speed_mps / np.where(too_fast, speed, 1.0), 1.0)
            v1 = v1 * scale[:, None]

    setpoint = pos + v1 * dt_s
    fenced = np.clip(setpoint, lo_m, hi_m)
    moved = (fenced != setpoint).any(axis=1)
    if moved.any():
        v1 = np.where(moved[:, None], (fenced - pos) / dt_s, v1)
    return fenced, v1
