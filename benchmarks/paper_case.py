"""Wall time of one whole paper case in one process (``ground_station.simulate.simulate``).

For each of the four Section 5 cases (``config/paper/{cvt,consensus,cvt_spray_limit,
consensus_spray_limit}.toml``, T = 10 s, 100 ticks of 0.1 s, 10 PDE sub-steps each):
one warm-up run, then the median (and min/max) of 5 timed runs of ``simulate(mission)``;
no figures, no outputs written. Target (reported, never asserted): median ≤ 1 s per case.
"""

from __future__ import annotations

import logging
import time

from ground_station.simulate import simulate
from sprayswarm.config import load_mission

from .common import REPO, failed_row, median

__all__ = ["rows", "CASES", "TARGET_S"]

log = logging.getLogger(__name__)

CASES = ("cvt", "consensus", "cvt_spray_limit", "consensus_spray_limit")
TARGET_S = 1.0
REPEATS = 5


def _case_row(name: str, repeats: int, overrides: list[str]) -> dict:
    m = load_mission(REPO / "config" / "paper" / f"{name}.toml", overrides)
    simulate(m)  # warm-up: imports, FFT plans, first-call caches
    walls = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = simulate(m)
        walls.append(time.perf_counter() - t0)
    med = median(walls)
    return {
        "benchmark": f"paper case {name}",
        "sim_s": m.run.duration_s,
        "ticks": len(res.ticks),
        "repeats": repeats,
        "median_wall_s": med,
        "min_wall_s": min(walls),
        "max_wall_s": max(walls),
        "x_real_time": m.run.duration_s / med if med > 0 else None,
        "target": f"median <= {TARGET_S:g} s",
        "met": med <= TARGET_S,
    }


def rows(quick: bool = False) -> list[dict]:
    """One row per paper case. ``quick``: the consensus case only, 1 s mission, 1 repeat."""
    cases = ("consensus",) if quick else CASES
    overrides = ["run.duration_s=1.0"] if quick else []
    out = []
    for name in cases:
        try:
            out.append(_case_row(name, 1 if quick else REPEATS, overrides))
        except Exception as e:  # noqa: BLE001 - a broken case is reported, the others still run
            log.exception("paper case %s failed", name)
            out.append(failed_row(f"paper case {name}", e))
    return out


if __name__ == "__main__":
    for r in rows():
        print(r)
