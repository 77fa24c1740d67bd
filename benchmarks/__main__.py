"""``python -m benchmarks`` (``make bench``): one table per part, targets reported, never asserted.

  python -m benchmarks [--quick] [--only plume,controller,paper,distributed,startup,faults] [--markdown]

Parts: ``plume`` (benchmarks.plume: ours vs py-pde), ``controller`` (benchmarks.controller:
one consensus-CVT tick), ``paper`` (benchmarks.paper_case: one whole paper case) and
``distributed`` (benchmarks.distributed: real processes, lockstep speed and real-time
latency) and ``startup`` (benchmarks.startup: an agent from exec to its first heartbeat) and ``faults``
(benchmarks.faults: a lost agent, lossy links). ``--quick`` runs tiny sizes (the smoke test); ``--markdown`` prints tables to paste
into the README. Exit code 0 even when a target is missed; 2 on bad arguments.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from typing import Callable

from .common import failed_row, format_header, format_table, load_avg, machine_info, speed_probe, split_tables

log = logging.getLogger("benchmarks")

PARTS = ("plume", "controller", "paper", "distributed", "startup", "faults")
TITLES = {
    "plume": "1. plume solver vs py-pde (wall s per simulated s)",
    "controller": "2. controller tick, whole swarm (consensus-CVT)",
    "paper": "3. one whole paper case in one process (simulate, no figures)",
    "distributed": "4. distributed stack, real processes",
    "startup": "5. onboard agent start-up, exec to its first heartbeat sent",
    "faults": "6. faults: a lost agent, lossy links (real processes, real time)",
}


# --------------------------------------------------------------------------- plume
def _plume_targets(r: dict) -> dict:
    """Attach the plume targets: >= 10x py-pde at 201^2; faster than real time at 1001^2."""
    r = dict(r)
    name, grid = r.get("name", ""), r.get("grid")
    if grid == "201x201" and name.startswith("diffusion"):
        r["target"] = ">= 10x py-pde"
        r["met"] = None if r.get("speedup_x") is None else bool(r["speedup_x"] >= 10.0)
    elif grid == "1001x1001" and (name.startswith("diffusion, target=ours@paper-dt") or "dct-exact" in name):
        r["target"] = "< 1 s per sim s (real time)"
        s = r.get("ours_s_per_sim_s")
        r["met"] = None if s is None else bool(s < 1.0)
    return r


def _plume_rows(quick: bool) -> list[dict]:
    from . import plume

    if quick:
        # tiny: one small grid only (the full run includes 1001^2 and an splu factorisation),
        # py-pde on its numpy backend (its numba compilation alone takes about 20 s)
        raw = plume._grid_rows(51, pypde_backend="numpy")
    else:
        raw = plume.rows()
    return [_plume_targets(r) for r in raw]


# --------------------------------------------------------------------------- controller
def _controller_rows(quick: bool) -> list[dict]:
    from . import controller

    saved = (controller.SIZES, controller._BUDGET_S, controller._MIN_REPEATS)
    if quick:
        controller.SIZES, controller._BUDGET_S, controller._MIN_REPEATS = (4, 16), 0.05, 10
    try:
        raw = controller.rows()
    finally:
        controller.SIZES, controller._BUDGET_S, controller._MIN_REPEATS = saved
    out = []
    for r in raw:
        r = dict(r)
        target = r.pop("target_us", None)
        ok = r.pop("ok", None)
        r["target"] = None if target is None else f"median <= {target / 1e3:g} ms"
        r["met"] = ok
        out.append(r)
    return out


def _paper_rows(quick: bool) -> list[dict]:
    from . import paper_case

    return paper_case.rows(quick=quick)


def _distributed_rows(quick: bool) -> list[dict]:
    from . import distributed

    return distributed.rows(quick=quick)


def _startup_rows(quick: bool) -> list[dict]:
    from . import startup

    return startup.rows(quick=quick)


def _faults_rows(quick: bool) -> list[dict]:
    from . import faults

    return faults.rows(quick=quick)


RUNNERS: dict[str, Callable[[bool], list[dict]]] = {
    "plume": _plume_rows,
    "controller": _controller_rows,
    "paper": _paper_rows,
    "distributed": _distributed_rows,
    "startup": _startup_rows,
    "faults": _faults_rows,
}


def _parse_only(text: str | None) -> list[str]:
    if text is None:  # ("" is an empty list, refused as "," is, not every part)
        return list(PARTS)
    parts = [p.strip() for p in text.split(",") if p.strip()]
    bad = [p for p in parts if p not in RUNNERS]
    if bad or not parts:
        raise argparse.ArgumentTypeError(f"--only: unknown part(s) {bad or [text]}; expected a comma list of "
                                          f"{','.join(PARTS)}")
    return parts


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks", description="sprayswarm benchmarks")
    p.add_argument("--quick", action="store_true", help="tiny sizes (smoke test)")
    p.add_argument("--only", help=f"comma list of parts: {','.join(PARTS)} (default: all)")
    p.add_argument("--markdown", action="store_true", help="print markdown tables")
    p.add_argument("-v", "--verbose", action="store_true", help="log progress to stderr")
    a = p.parse_args(argv)
    try:
        parts = _parse_only(a.only)
    except argparse.ArgumentTypeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.INFO if a.verbose else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    info = machine_info()
    print(format_header(info, a.markdown), flush=True)
    probe = info["speed_probe_ms"]  # each part's probe before it: the one just taken (nothing runs between)
    for part in parts:
        load0, probe0 = load_avg(), probe
        t0 = time.monotonic()
        try:
            rows = RUNNERS[part](a.quick)
        except Exception as e:  # noqa: BLE001 - one broken part must not hide the others
            log.exception("benchmark part %s failed", part)
            rows = [failed_row(part, e)]
        took = time.monotonic() - t0
        probe = speed_probe()
        title = (f"{TITLES[part]}{' [quick]' if a.quick else ''} — took {took:.0f} s; "
                 f"load avg {load0} -> {load_avg()}; speed probe {probe0:.2f} -> {probe:.2f} ms")
        for sub, group in split_tables(rows):
            print(format_table(title if sub is None else f"{title}\n{sub}", group, a.markdown), flush=True)
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:  # (the tables so far are printed; a traceback of each part's stack is not news)
        print("interrupted", file=sys.stderr)
        sys.exit(130)
