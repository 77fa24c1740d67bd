"""Controller benchmark: one full consensus-CVT tick for the whole swarm.

A tick is ``adjacency_from_range`` + ``cell_stats`` + ``CONTROLLERS["consensus"]`` for ``n``
UAVs on the paper's 29 x 29 sensors in the unit square, ``r_s = 0.3``, full communication,
against a plume near the paper's source. Goal: median <= 1 ms at 64 UAVs.
"""

from __future__ import annotations

import math
import time

import numpy as np

from onboard.control import CONTROLLERS, ControlParams, adjacency_from_range, cell_stats

SIZES = (4, 16, 64, 256)
TARGET_US = {64: 1000.0}
_MIN_REPEATS = 50
_BUDGET_S = 0.5


def _scene(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    g = np.arange(1, 30) / 30.0
    x, y = np.meshgrid(g, g)
    sensors = np.column_stack([x.ravel(), y.ravel()])
    rho = 20.0 * np.exp(-((sensors[:, 0] - 0.8) ** 2 + (sensors[:, 1] - 0.2) ** 2) / 0.02)
    rho[rng.random(len(rho)) < 0.02] = np.nan  # a few failed sensors
    pos = rng.random((n, 2))
    vel = rng.normal(scale=0.1, size=(n, 2))
    params = ControlParams(
        algorithm="consensus", dt_s=0.1, k_p=1.0, k_c=1.0, k_a=0.01, r_s=0.3, comm_range_m=math.inf,
        max_speed_mps=1.0, max_accel_mps2=10.0, k_pr=1.0, max_spray_rate=2.0, budget_mode="swarm",
        k_s=14.0, n_swarm=n,
    )
    return params, sensors, rho, np.arange(1, n + 1), pos, vel, rng.random(n)


def tick(params, sensors, rho, ids, pos, vel, sprayed):
    """One controller tick for the whole swarm (what ``sim`` does per period)."""
    stats = cell_stats(sensors, rho, pos, params.r_s, 1.0 / len(sensors), ids=ids)
    adj = adjacency_from_range(pos, params.comm_range_m)
    return CONTROLLERS[params.algorithm](params, ids, pos, vel, stats, adj, sprayed)


def _time_us(args) -> np.ndarray:
    tick(*args)  # warm-up
    out = []
    t_end = time.perf_counter() + _BUDGET_S
    while len(out) < _MIN_REPEATS or time.perf_counter() < t_end:
        t0 = time.perf_counter_ns()
        tick(*args)
        out.append((time.perf_counter_ns() - t0) / 1e3)
        if len(out) >= 20000:
            break
    return np.asarray(out)


def rows() -> list[dict]:
    """One row per swarm size: median and 90th-percentile tick time in microseconds."""
    result = []
    for n in SIZES:
        t = _time_us(_scene(n))
        target = TARGET_US.get(n)
        med = float(np.median(t))
        result.append(
            {
                "benchmark": "controller_tick_consensus",
                "n_uav": n,
                "repeats": int(t.size),
                "median_us": round(med, 1),
                "p90_us": round(float(np.percentile(t, 90)), 1),
                "target_us": target,
                "ok": None if target is None else med <= target,
            }
        )
    return result


if __name__ == "__main__":
    for r in rows():
        print(r)
