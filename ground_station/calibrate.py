"""``calibrate``: fit open parameters, within bounds, to the paper's Tables 1 and 2 (or to any
target numbers), then predict held-out rows with the same parameters.

1. **Search** (``scipy.optimize.differential_evolution``, seeded, Latin-hypercube start, the
   population evaluated as one batch of missions) on a coarse PDE grid.
2. **Refine** (Nelder–Mead within the bounds) from the search's best point on the full grid:
   the coarse grid finds the basin, the full one confirms and polishes it.
3. **Report** on the full grid: the residual of every number (fitted and held-out rows apart),
   a sensitivity table (each fitted parameter ×0.8 and ×1.2, the change in every number), the
   paper's four claims under the calibrated parameters, and one calibrated config per row.

The cost is the sum of squared relative errors over the fitted rows and fields; it never looks
at the held-out rows or at the claims. Parameters live in the unit cube (log-scaled where the
spec says ``log:``), so the optimiser sees every axis alike. Every mission is one task of
:mod:`ground_station.executors`, so the search runs on a local pool or a Dask cluster alike.
"""

from __future__ import annotations

import csv
import inspect
import json
import math
import os
import sys
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sprayswarm.config import apply_overrides, load_mission
from sprayswarm.numerics import numeric_platform, numerics_line

from . import paper_targets as pt
from .sweep import (ParamSpec, SweepError, add_executor_args, check_distinct, check_workers, columns, mission_tasks,
                    parse_param, run_task)

__all__ = ["Case", "Problem", "calibrate", "DEFAULT_PARAMS", "COARSE", "CALIBRATED_DIR", "CALIBRATED_CONFIGS",
           "add_parser"]

REPO = Path(__file__).resolve().parent.parent
CALIBRATED_DIR = REPO / "config/paper_calibrated"
CALIBRATED_CONFIGS = [CALIBRATED_DIR / f"{s}.toml" for s in ("cvt", "consensus", "cvt_spray_limit", "consensus_spray_limit")]
DEFAULT_PARAMS = ["control.k_p=0.2:5", "spray.k_pr=log:0.01:1", "control.r_s=0.1:0.8",
                  "spray.footprint_radius_m=0.02:0.15", "control.max_speed_mps=0.1:1",
                  "control.max_accel_mps2=log:0.02:10"]
"""The open parameters fitted by default and their bounds. The acceleration bound is (2.3)'s
|p̈_i| < k_a: the paper states it and gives no value (README 'Paper fidelity')."""
PAPER_TIES = ["control.k_c=control.k_p"]  # the printed L1/L2 carry one gain (README)
COARSE = ["plume.grid_nx=50", "plume.grid_ny=50", "plume.substeps=5"]
FAILED_COST = 1e3  # a mission that failed, or a NaN number: finite, so the search can go on
TOLERANCE = 0.15  # the target on the fitted rows


@dataclass(frozen=True)
class Case:
    config: str
    row: pt.PaperRow
    role: str  # "fit" or "held-out"


@dataclass
class Problem:
    """What is fitted to what. ``point(u)`` maps the unit cube to config values (with ties)."""

    cases: list[Case]
    specs: list[ParamSpec]
    fields: list[str]
    fixed: list[str] = field(default_factory=list)  # --set, for every mission
    ties: list[tuple[str, str]] = field(default_factory=list)  # (dest, src): dest takes src's value
    coarse: list[str] = field(default_factory=lambda: list(COARSE))
    missions_run: int = 0

    @property
    def fit_cases(self) -> list[Case]:
        return [c for c in self.cases if c.role == "fit"]

    def point(self, u) -> dict[str, float]:
        u = np.clip(np.asarray(u, float), 0.0, 1.0)
        p = {s.name: float(_sig(s.from_unit(ui))) for s, ui in zip(self.specs, u)}
        for dest, src in self.ties:
            p[dest] = p[src]
        return p

    def tasks(self, points: list[dict[str, float]], cases: list[Case], coarse: bool) -> list[dict]:
        base = self.fixed + (self.coarse if coarse else [])
        out = []
        for p in points:
            for c in cases:
                out += mission_tasks(c.config, [p], [None], base, start_index=len(out))
        return out

    def run(self, ex, points: list[dict[str, float]], cases: list[Case], coarse: bool, desc: str = "",
            quiet: bool = True) -> list[list[dict]]:
        """Rows per point, one per case, all points' missions in one batch."""
        tasks = self.tasks(points, cases, coarse)
        rows = ex.map(run_task, tasks, desc=desc, quiet=quiet)
        self.missions_run += len(tasks)
        k = len(cases)
        return [rows[i * k:(i + 1) * k] for i in range(len(points))]

    def cost(self, rows: list[dict], cases: list[Case] | None = None) -> float:
        cases = cases or self.fit_cases
        total = 0.0
        for r, c in zip(rows, cases):
            if r.get("error"):
                return FAILED_COST
            tgt = pt.target_values(c.row, self.fields)
            got = pt.model_values(r, self.fields)
            for f in self.fields:
                e = (got[f] - tgt[f]) / abs(tgt[f]) if tgt[f] else got[f]
                if not math.isfinite(e):
                    return FAILED_COST
                total += e * e
        return total


def _sig(v: float, digits: int = 6) -> float:
    """Round to ``digits`` significant digits: the configs hold what was evaluated."""
    return float(f"{float(v):.{digits}g}")


def _de_kwargs(seed: int) -> dict:
    params = inspect.signature(__import__("scipy.optimize", fromlist=["x"]).differential_evolution).parameters
    return {"rng": np.random.default_rng(seed)} if "rng" in params else {"seed": seed}


def calibrate(prob: Problem, ex, *, seed: int = 0, popsize: int = 8, maxiter: int = 20, local_maxfev: int = 60,
              search_budget_s: float = 600.0, quiet: bool = False, x0: dict[str, float] | None = None,
              history: list[dict] | None = None, on_evaluation=None) -> dict:
    """Global search on the coarse grid, then a local refinement on the full grid. Returns the
    result as plain data: the point, the cost at each stage, the history and the timings.

    ``history`` (each generation's best, each refinement evaluation) is filled as the fit goes,
    in the caller's list when given, and ``on_evaluation(row)`` is called with every point
    evaluated (its stage, grid and cost) as it is made: what an interrupted calibration had done
    is still the caller's."""
    from scipy.optimize import differential_evolution, minimize
    from tqdm import tqdm

    d = len(prob.specs)
    fit = prob.fit_cases
    history = [] if history is None else history
    t0 = time.perf_counter()

    def evaluated(stage: str, point: dict[str, float], cost: float) -> None:
        if on_evaluation is not None:
            on_evaluation({"stage": stage, "grid": "coarse" if stage == "search" else "full", "cost": cost,
                           "elapsed_s": time.perf_counter() - t0, "missions": prob.missions_run, **point})

    def batch(func, xs):  # differential_evolution's map: the whole population as one batch
        points = [prob.point(np.asarray(x)) for x in xs]
        costs = [prob.cost(r) for r in prob.run(ex, points, fit, coarse=True)]
        for pt_, c in zip(points, costs):
            evaluated("search", pt_, c)
        return costs

    bar = tqdm(total=maxiter, desc="search (coarse grid)", unit="gen", disable=quiet, file=sys.stderr, leave=False)

    def on_generation(intermediate_result):
        history.append({"stage": "search", "generation": len(history) + 1, "cost": float(intermediate_result.fun),
                        "elapsed_s": time.perf_counter() - t0, **prob.point(intermediate_result.x)})
        bar.update(1)
        bar.set_postfix(cost=f"{intermediate_result.fun:.4f}")
        return time.perf_counter() - t0 > search_budget_s  # True stops the search

    start = None
    if x0:
        start = np.clip([float(s.to_unit(x0[s.name])) for s in prob.specs], 0, 1)
    with bar:
        de = differential_evolution(
            lambda x: batch(None, [x])[0], [(0.0, 1.0)] * d, popsize=popsize, maxiter=maxiter, tol=1e-3,
            init="latinhypercube", updating="deferred", workers=batch, polish=False, callback=on_generation,
            x0=start, **_de_kwargs(seed))
    t_search = time.perf_counter() - t0
    search_missions = prob.missions_run

    # confirm on the full grid, then refine there
    t1 = time.perf_counter()
    full_cache: dict[tuple, float] = {}

    def full_cost(u):
        key = tuple(np.round(np.clip(u, 0, 1), 12))
        if key not in full_cache:
            full_cache[key] = prob.cost(prob.run(ex, [prob.point(u)], fit, coarse=False)[0])
            evaluated("refine", prob.point(u), full_cache[key])
            history.append({"stage": "refine", "evaluation": len(full_cache), "cost": full_cache[key],
                            "elapsed_s": time.perf_counter() - t0, **prob.point(u)})
        return full_cache[key]

    confirmed = full_cost(de.x)
    step = 0.05
    simplex = [np.asarray(de.x)]
    for i in range(d):
        v = np.array(de.x, float)
        v[i] = v[i] + step if v[i] + step <= 1 else v[i] - step
        simplex.append(v)
    loc = minimize(full_cost, de.x, method="Nelder-Mead", bounds=[(0.0, 1.0)] * d,
                   options={"maxfev": local_maxfev, "xatol": 1e-3, "fatol": 1e-5, "initial_simplex": np.array(simplex)})
    best_u = loc.x if loc.fun <= confirmed else de.x
    t_refine = time.perf_counter() - t1
    return {
        "point": prob.point(best_u), "unit": [float(x) for x in np.clip(best_u, 0, 1)],
        "search": {"cost_coarse": float(de.fun), "generations": int(de.nit), "evaluations": int(de.nfev),
                   "missions": search_missions, "wall_s": t_search, "message": str(de.message),
                   "point": prob.point(de.x)},
        "refine": {"cost_full_at_search_best": confirmed, "cost_full": float(min(loc.fun, confirmed)),
                   "evaluations": len(full_cache), "missions": prob.missions_run - search_missions,
                   "wall_s": t_refine, "message": str(loc.message)},
        "history": history,
    }


# -- reports -----------------------------------------------------------------------------------
def residual_rows(prob: Problem, summaries: list[dict]) -> list[dict]:
    out = []
    for c, s in zip(prob.cases, summaries):
        tgt = pt.target_values(c.row, pt.expand_fields(["P_max", "t_max", "P_final", "S"], len(c.row.S)))
        got = pt.model_values(s, list(tgt)) if not s.get("error") else {k: math.nan for k in tgt}
        for f, v in tgt.items():
            rel = (got[f] - v) / abs(v)
            out.append({"row": c.row.name, "role": c.role, "field": f, "fitted": f in prob.fields,
                        "paper": v, "model": got[f], "rel_error": rel, "within_15pct": bool(abs(rel) <= TOLERANCE)})
    return out


def _rms(rows: list[dict], role: str, fields: list[str] | None = None) -> float:
    e = [r["rel_error"] for r in rows if r["role"] == role and (fields is None or r["field"] in fields)]
    return float(np.sqrt(np.mean(np.square(e)))) if e else math.nan


def sensitivity(prob: Problem, ex, point: dict[str, float], base: list[dict], quiet: bool = True) -> list[dict]:
    """Each fitted parameter ×0.8 and ×1.2 (ties follow), every row, the change in every number."""
    pts = []
    for s in prob.specs:
        for f in (0.8, 1.2):
            p = dict(point)
            p[s.name] = _sig(point[s.name] * f)
            for dest, src in prob.ties:
                p[dest] = p[src]
            pts.append((s.name, f, p))
    rows = prob.run(ex, [p for _, _, p in pts], prob.cases, coarse=False, desc="sensitivity", quiet=quiet)
    out = []
    fields = ["P_max", "t_max", "P_final", "S1", "S2", "S3", "S4"]
    for (name, f, _), rr in zip(pts, rows):
        for c, r, b in zip(prob.cases, rr, base):
            if r.get("error") or b.get("error"):
                continue
            got, ref = pt.model_values(r, fields), pt.model_values(b, fields)
            for k in fields:
                out.append({"param": name, "factor": f, "row": c.row.name, "role": c.role, "field": k,
                            "base": ref[k], "value": got[k], "change": got[k] - ref[k],
                            "rel_change": (got[k] - ref[k]) / abs(ref[k]) if ref[k] else math.nan})
    return out


def _write_csv(rows: list[dict], path: Path) -> None:
    if not rows:
        path.write_text("")
        return
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns(rows))
        w.writeheader()
        w.writerows(rows)


EVALUATION_COLUMNS = ["stage", "grid", "cost", "elapsed_s", "missions"]
"""The first columns of ``evaluations.csv``; the fitted parameters follow."""


class _CsvLog:
    """A CSV file written a row at a time and flushed after each, so that what a long run did
    is on disk whatever ends it (Ctrl-C, a kill, a crash)."""

    def __init__(self, path: Path, columns: list[str]) -> None:
        self.path, self.columns = path, columns
        self._f = None

    def __enter__(self) -> "_CsvLog":
        self._f = self.path.open("w", newline="")
        self._w = csv.DictWriter(self._f, fieldnames=self.columns, extrasaction="ignore")
        self._w.writeheader()
        self._f.flush()
        return self

    def write(self, row: dict) -> None:
        self._w.writerow(row)
        self._f.flush()

    def __exit__(self, *exc) -> None:
        self._f.close()


def pct(v: float) -> str:
    return "–" if not math.isfinite(v) else f"{100 * v:+.0f} %"


def report_markdown(prob: Problem, result: dict, resid: list[dict], sens: list[dict], claim_rows: list[dict],
                    timings: dict, constraints: str | None = None, numerics: dict | None = None) -> str:
    """The calibration report. ``constraints``: what the target's own numbers pin down (the
    paper's: :func:`paper_targets.constraints_markdown`), shown before the residuals;
    ``numerics``: :func:`sprayswarm.numerics.numeric_platform` of the run, which the report's
    numbers need to be reproduced bit for bit."""
    L = ["# Calibration", "", f"Fitted to: {', '.join(c.row.name for c in prob.fit_cases)}; "
         f"held out: {', '.join(c.row.name for c in prob.cases if c.role == 'held-out') or 'none'}.",
         f"Fields fitted: {', '.join(prob.fields)}. Fixed: {', '.join(prob.fixed) or 'none'}. "
         f"Ties: {', '.join(f'{a} = {b}' for a, b in prob.ties) or 'none'}.", "",
         "| parameter | bounds | calibrated |", "|---|---|---|"]
    for s in prob.specs:
        L.append(f"| {s.name} | {'log ' if s.log else ''}[{s.lo:g}, {s.hi:g}] | {result['point'][s.name]:.6g} |")
    for dest, src in prob.ties:
        L.append(f"| {dest} | = {src} | {result['point'][dest]:.6g} |")
    se, rf = result["search"], result["refine"]
    L += ["", f"Search: {se['generations']} generations, {se['missions']} missions on the coarse grid, "
          f"cost {se['cost_coarse']:.4f}, {se['wall_s']:.0f} s. Refine: {rf['evaluations']} evaluations, "
          f"{rf['missions']} missions on the full grid, cost {rf['cost_full_at_search_best']:.4f} → {rf['cost_full']:.4f}, "
          f"{rf['wall_s']:.0f} s. Report and sensitivity: {timings['report_s']:.0f} s. Total {timings['total_s']:.0f} s "
          f"wall and {timings['cpu_s']:.0f} s CPU ({timings['missions']} missions) on {timings['executor']} "
          f"(load average at the start {timings['load_start']}, at the end {timings['load_end']}).",
          *(["", numerics_line(numerics)] if numerics else []),
          *(["", "## What the target's own numbers pin down (README 'Paper fidelity')", "", constraints.rstrip("\n")]
            if constraints else []),
          "", "## Residuals (full grid)", "",
          "| row | role | P_max | t_max | P_final | S1 | S2 | S3 | S4 |", "|---|---|---|---|---|---|---|---|---|"]
    for c in prob.cases:
        cells = {r["field"]: r for r in resid if r["row"] == c.row.name}
        fmt = lambda r: f"{r['model']:.3g} / {r['paper']:.3g} ({pct(r['rel_error'])}){'' if r['within_15pct'] else ' ✗'}"  # noqa: E731
        L.append(f"| {c.row.name} | {c.role} | " + " | ".join(fmt(cells[f]) for f in
                                                                ("P_max", "t_max", "P_final", "S1", "S2", "S3", "S4")) + " |")
    key = ["P_max", "P_final", "S1", "S2", "S3", "S4"]
    fit_ok = [r for r in resid if r["role"] == "fit" and r["field"] in key]
    L += ["", "Each cell: ours / paper (relative error); ✗ marks an error beyond ±15 %.", "",
          f"Fitted rows: {sum(r['within_15pct'] for r in fit_ok)} of {len(fit_ok)} of P_max, P_final, S_i within ±15 %; "
          f"RMS relative error {_rms(resid, 'fit'):.3f} (all fields). Held-out rows: RMS relative error "
          f"{_rms(resid, 'held-out'):.3f}.", "", "## The paper's claims under the calibrated parameters", "",
          "| claim | holds? | evidence |", "|---|---|---|"]
    for cl in claim_rows:
        v = "not tested" if cl["holds"] is None else ("**yes**" if cl["holds"] else "**no**")
        L.append(f"| {cl['claim']} | {v} | {cl['evidence']} |")
    L += ["", "## Sensitivity (full grid): relative change of each number for a parameter ×0.8 / ×1.2", ""]
    for c in prob.cases:
        L += [f"**{c.row.name}** ({c.role})", "", "| parameter | factor | P_max | t_max | P_final | S1 | S2 | S3 | S4 |",
              "|---|---|---|---|---|---|---|---|---|"]
        for s in prob.specs:
            for f in (0.8, 1.2):
                cells = {r["field"]: r for r in sens if r["row"] == c.row.name and r["param"] == s.name and r["factor"] == f}
                if cells:
                    L.append(f"| {s.name} | ×{f} | " + " | ".join(pct(cells[k]["rel_change"]) for k in
                                                                  ("P_max", "t_max", "P_final", "S1", "S2", "S3", "S4")) + " |")
        L.append("")
    return "\n".join(L) + "\n"


def config_targets(prob: Problem, dest: Path) -> list[Path]:
    """Where :func:`write_configs` puts each case's calibrated config (``dest``/its file name).
    Raises :class:`SweepError` where one would overwrite a file a case is read from (its config
    or a file it extends: ``--configs-out`` at the configs' own folder) or two cases would
    write the same file, so that ``calibrate`` refuses before it runs anything."""
    from sprayswarm.config import config_files

    targets = [Path(dest) / Path(c.config).name for c in prob.cases]
    read = {f: c.config for c in prob.cases for f in config_files(c.config)}
    seen: dict[Path, str] = {}
    for c, t in zip(prob.cases, targets):
        r = t.resolve()
        if r in read:
            raise SweepError(f"calibrated configs in {dest} (--configs-out): {t} would overwrite {read[r]}'s "
                             f"{'own file' if Path(read[r]).resolve() == r else 'base'}; expected another folder")
        if r in seen:
            raise SweepError(f"calibrated configs in {dest} (--configs-out): {c.config} and {seen[r]} would both "
                             f"be written to {t}; expected configs with different file names")
        seen[r] = c.config
    return targets


def write_configs(prob: Problem, point: dict[str, float], dest: Path, header: str) -> list[Path]:
    """One TOML per case: ``extends`` its original (by a relative path) with the calibrated values."""
    import tomli_w

    dest = Path(dest)
    targets = config_targets(prob, dest)
    dest.mkdir(parents=True, exist_ok=True)
    out = []
    values = apply_overrides({}, prob.fixed + [f"{k}={v!r}" for k, v in point.items()])
    for c, p in zip(prob.cases, targets):
        m = load_mission(c.config)
        data = {"extends": os.path.relpath(Path(c.config).resolve(), dest.resolve()),
                "name": f"{m.name}{pt.CALIBRATED_SUFFIX}",
                "description": f"{m.description} (calibrated: README 'Paper fidelity')"[:200], **values}
        p.write_text(header + tomli_w.dumps(data))
        load_mission(p)  # it must load
        out.append(p)
    return out


# -- the command ---------------------------------------------------------------------------------
def _cpu_s() -> float:
    import resource

    return sum(resource.getrusage(w).ru_utime + resource.getrusage(w).ru_stime
               for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))


def _load_avg() -> str:
    try:
        return " ".join(f"{x:.1f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def build_problem(a) -> Problem:
    try:
        rows = pt.load_targets(a.target)
        fields = pt.expand_fields(a.fit.split(","))
    except ValueError as e:
        raise SweepError(str(e)) from None
    cases = []
    for role, cfgs in (("fit", a.configs), ("held-out", a.predict or [])):
        for cfg in cfgs:
            m = load_mission(cfg)
            key = pt.row_key(m.name)
            if key not in rows:
                raise SweepError(f"{cfg}: mission {m.name!r} has no row in the targets ({', '.join(rows)})")
            cases.append(Case(str(cfg), rows[key], role))
    specs = [parse_param(p, need_count=False) for p in (a.param or DEFAULT_PARAMS)]
    check_distinct(specs)
    check_workers(a.workers)
    for flag, v, lo in (("--popsize", a.popsize, 1), ("--maxiter", a.maxiter, 1), ("--local-maxfev", a.local_maxfev, 0)):
        if v < lo:
            raise SweepError(f"{flag}: expected a count >= {lo}, got {v}")
    if not (math.isfinite(a.search_budget_s) and a.search_budget_s > 0):
        raise SweepError(f"--search-budget-s: expected seconds > 0, got {a.search_budget_s:g}")
    fitted = {s.name for s in specs}
    clash = next((f for f in (a.set or []) if f.split("=", 1)[0].strip() in fitted), None)
    if clash is not None:  # the fit sets it in every mission, so the --set would be ignored
        raise SweepError(f"--set {clash}: {clash.split('=', 1)[0].strip()} is fitted (--param); "
                         "expected --set of a field that is not")
    paper = a.target == "paper"
    fixed = ([f"run.duration_s={pt.implied_final_time()['T_s']!r}"] if paper else []) + list(a.set or [])
    fixed = list({f.split("=", 1)[0].strip(): f for f in fixed}.values())  # a later --set wins
    tie_args = a.tie if a.tie is not None else (PAPER_TIES if paper else [])
    ties = []
    for t in tie_args:
        if t == "none":
            continue
        dest, _, src = t.partition("=")
        if src not in [s.name for s in specs]:
            raise SweepError(f"--tie {t}: expected DEST=SRC with SRC one of the fitted parameters")
        ties.append((dest.strip(), src.strip()))
    prob = Problem(cases, specs, fields, fixed, ties, list(a.coarse) if a.coarse else list(COARSE))
    # every mission must validate at both grids, at the bounds, before anything runs
    for u in (np.zeros(len(specs)), np.ones(len(specs))):
        prob.tasks([prob.point(u)], cases, coarse=True)
        prob.tasks([prob.point(u)], cases, coarse=False)
    return prob


def cmd_calibrate(a) -> int:
    from .executors import open_executor

    t0 = time.perf_counter()
    cpu0 = _cpu_s()
    load_start = _load_avg()
    try:
        prob = build_problem(a)
        config_targets(prob, Path(a.configs_out) if a.configs_out else Path(a.out) / "configs")  # refused first
        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        base = load_mission(prob.fit_cases[0].config) if prob.fit_cases else None
        x0 = None
        if base is not None:  # the scales-chosen values start the search (clipped into the bounds)
            dump = base.model_dump()
            x0 = {s.name: min(max(_get(dump, s.name), s.lo), s.hi) for s in prob.specs}
        history: list[dict] = []
        evaluations: list[dict] = []
        with open_executor(a.scheduler, a.workers, a.connect_timeout_s) as ex, \
                _CsvLog(out / "evaluations.csv", EVALUATION_COLUMNS + [s_.name for s_ in prob.specs]) as eval_log:
            def evaluated(row: dict) -> None:
                evaluations.append(row)
                eval_log.write(row)

            try:
                res = calibrate(prob, ex, seed=a.seed, popsize=a.popsize, maxiter=a.maxiter,
                                local_maxfev=a.local_maxfev, search_budget_s=a.search_budget_s, quiet=a.quiet,
                                x0=x0, history=history, on_evaluation=evaluated)
            except KeyboardInterrupt:
                _write_interrupted(out, a, prob, history, evaluations, time.perf_counter() - t0)
                raise
            t2 = time.perf_counter()
            final = prob.run(ex, [res["point"]], prob.cases, coarse=False, desc="report", quiet=a.quiet)[0]
            sens = [] if a.no_sensitivity else sensitivity(prob, ex, res["point"], final, quiet=a.quiet)
            executor = ex.describe()
    except SweepError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    cpu = _cpu_s()  # this process and every finished pool worker (a Dask cluster's CPU is not counted)
    resid = residual_rows(prob, final)
    by_row = {c.row.name: r for c, r in zip(prob.cases, final)}
    claim_rows = pt.claims(by_row)
    timings = {"total_s": time.perf_counter() - t0, "report_s": time.perf_counter() - t2, "executor": executor,
               "load_start": load_start, "load_end": _load_avg(), "cpu_count": os.cpu_count(),
               "cpu_s": cpu - cpu0, "missions": prob.missions_run}
    _write_csv(resid, out / "residuals.csv")
    _write_csv(sens, out / "sensitivity.csv")
    _write_csv(res["history"], out / "history.csv")
    numerics = numeric_platform()
    md = report_markdown(prob, res, resid, sens, claim_rows, timings,
                         constraints=pt.constraints_markdown() if a.target == "paper" else None,
                         numerics=numerics)
    (out / "calibration.md").write_text(md)
    cmdline = _command_line(a)
    meta = {"command": cmdline, "fit": [c.config for c in prob.fit_cases],
            "held_out": [c.config for c in prob.cases if c.role == "held-out"], "fields": prob.fields,
            "fixed": prob.fixed, "ties": prob.ties, "coarse": prob.coarse, "seed": a.seed,
            "params": [{"name": s.name, "lo": s.lo, "hi": s.hi, "log": s.log} for s in prob.specs],
            **{k: v for k, v in res.items() if k != "history"}, "timings": timings,
            "rms_fit": _rms(resid, "fit"), "rms_held_out": _rms(resid, "held-out"), "claims": claim_rows,
            "summaries": {c.row.name: r for c, r in zip(prob.cases, final)}, "numerics": numerics}
    (out / "calibration.json").write_text(json.dumps(meta, indent=2, default=float) + "\n")
    header = calibrated_header(cmdline, prob, res)
    configs = write_configs(prob, res["point"], Path(a.configs_out) if a.configs_out else out / "configs", header)
    if a.configs_out:  # the record beside the configs, whole: the report and the tables it was made from
        beside = Path(a.configs_out)
        (beside / "calibration.json").write_text(json.dumps(meta, indent=2, default=float) + "\n")
        (beside / "calibration.md").write_text(md)
        for name in ("residuals.csv", "sensitivity.csv", "history.csv"):
            shutil.copyfile(out / name, beside / name)
    print(md)
    print(f"calibrate: {timings['total_s']:.0f} s; wrote {out}/calibration.md, calibration.json, residuals.csv, "
          f"sensitivity.csv, history.csv, evaluations.csv and {len(configs)} configs in {configs[0].parent}")
    return 0


def _write_interrupted(out: Path, a, prob: Problem, history: list[dict], evaluations: list[dict], wall_s: float) -> None:
    """What an interrupted calibration had done: ``history.csv``, ``evaluations.csv`` and a
    ``calibration.json`` marked ``"interrupted": true`` with the best point of the last stage
    reached (the refinement's on the full grid, else the search's on the coarse one). No
    calibrated configs: an unfinished fit is not a calibration."""
    stage = "refine" if any(e["stage"] == "refine" for e in evaluations) else "search"
    done = [e for e in evaluations if e["stage"] == stage]
    best = min(done, key=lambda e: e["cost"]) if done else None
    names = [s_.name for s_ in prob.specs]
    _write_csv(history, out / "history.csv")  # (evaluations.csv: written as they came)
    meta = {"command": _command_line(a), "interrupted": True, "stage": stage, "evaluations": len(evaluations),
            "missions": prob.missions_run, "wall_s": wall_s, "fields": prob.fields,
            "best_so_far": None if best is None else {"grid": best["grid"], "cost": best["cost"],
                                                      "point": {n: best[n] for n in names}}}
    (out / "calibration.json").write_text(json.dumps(meta, indent=2, default=float) + "\n")
    where = "the refinement" if stage == "refine" else "the search"
    print(f"calibrate: interrupted in {where} after {prob.missions_run} missions; wrote {out}/history.csv, "
          f"evaluations.csv and calibration.json (\"interrupted\": true, its best point so far; no configs)",
          file=sys.stderr)


def calibrated_header(cmdline: str, prob: Problem, res: dict) -> str:
    g = res["search"]["generations"]
    return (f"# Calibrated by: {cmdline}\n# {time.strftime('%Y-%m-%d')}: fitted to {', '.join(c.row.name for c in prob.fit_cases)} "
            f"(cost {res['refine']['cost_full']:.4f}); the search ran {g} generations (--maxiter {g} stops it at "
            f"the same point). See calibration.md and README 'Paper fidelity'.\n")


def _command_line(a) -> str:
    parts = ["python -m ground_station calibrate", *map(str, a.configs)]
    if a.predict:
        parts += ["--predict", *map(str, a.predict)]
    parts += ["--target", a.target, "--fit", a.fit, "--seed", str(a.seed), "--popsize", str(a.popsize),
              "--maxiter", str(a.maxiter), "--search-budget-s", f"{a.search_budget_s:g}", "--local-maxfev", str(a.local_maxfev)]
    for opt in ("param", "tie", "set", "coarse"):
        for v in getattr(a, opt) or []:
            parts += [f"--{opt}", v]
    return " ".join(parts)


def _get(d: dict, dotted: str) -> float:
    for part in dotted.split("."):
        d = d[part]
    return float(d)


def add_parser(sub) -> None:
    from .argtypes import out_path

    c = sub.add_parser("calibrate", help="fit open parameters to the paper's tables; predict held-out rows")
    c.add_argument("configs", nargs="+", help="the configs whose rows are fitted")
    c.add_argument("--target", default="paper", help="'paper' (Tables 1 and 2) or a JSON file {mission: {P_max, t_max, P_final, S}}")
    c.add_argument("--fit", default="P_final,P_max,t_max,S", help="the numbers fitted: some of P_final,P_max,t_max,S (or S1..S4)")
    c.add_argument("--predict", nargs="+", metavar="CONFIG", help="held-out configs: predicted with the fitted parameters, never fitted")
    c.add_argument("--param", action="append", metavar="SECTION.FIELD=[log:]LO:HI",
                   help=f"a fitted parameter and its bounds (default: {' '.join(DEFAULT_PARAMS)})")
    c.add_argument("--tie", action="append", metavar="DEST=SRC",
                   help="DEST takes the fitted SRC's value (default for --target paper: control.k_c=control.k_p; 'none' for no tie)")
    c.add_argument("--set", action="append", metavar="SECTION.FIELD=VALUE",
                   help="fixed for every mission (--target paper adds run.duration_s = the implied final time)")
    c.add_argument("--coarse", action="append", metavar="SECTION.FIELD=VALUE",
                   help=f"the search grid's overrides (default: {' '.join(COARSE)})")
    c.add_argument("--seed", type=int, default=0, help="seed of the search")
    c.add_argument("--popsize", type=int, default=8, help="differential evolution: population per parameter")
    c.add_argument("--maxiter", type=int, default=20, help="differential evolution: generations at most")
    c.add_argument("--search-budget-s", type=float, default=600.0, help="stop the search after this long")
    c.add_argument("--local-maxfev", type=int, default=60, help="Nelder–Mead: full-grid evaluations at most")
    c.add_argument("--no-sensitivity", action="store_true")
    c.add_argument("--configs-out", type=out_path, help="where the calibrated configs go (default: OUT/configs)")
    c.add_argument("--out", type=out_path, required=True)
    c.add_argument("--quiet", action="store_true")
    add_executor_args(c)
    c.set_defaults(func=cmd_calibrate)
