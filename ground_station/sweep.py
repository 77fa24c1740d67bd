"""``sweep``: a design of missions (grid, seeded random or Latin hypercube) run with the fast
one-process ``simulate``, one mission per task, on a local process pool or a Dask cluster.

The core is pure: :func:`parse_param` and :func:`design` turn ``--param`` specs into points,
:func:`mission_tasks` turns points into validated missions, and :func:`run_task` (the one task
function, a pure function of its input) runs one mission and returns its summary as a flat row.
The executors (:mod:`ground_station.executors`) only move tasks and rows; the rows are gathered
by index, so the table does not depend on where or in which order the missions ran.

Outputs (``write_sweep``): ``sweep.csv`` and ``sweep.parquet`` (one row per mission: the run
index, the seed, each parameter, every summary field), ``sweep.json`` (the design and the
timings) and ``plots/`` (each output against each parameter).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sprayswarm.config import ConfigError, Mission, load_mission

__all__ = ["ParamSpec", "parse_param", "design", "mission_tasks", "run_task", "flatten_summary", "columns",
           "run_sweep", "write_table", "read_table", "add_parser", "SweepError"]


class SweepError(Exception):
    """A user error in a sweep or calibration (bad spec, unreachable scheduler): one line."""


# -- parameter specs -------------------------------------------------------------------------
@dataclass(frozen=True)
class ParamSpec:
    """One swept or fitted config field: ``name`` (``section.field``), bounds, count, scale."""

    name: str
    lo: float
    hi: float
    n: int | None = None  # grid points (None: bounds only, for sampling and fitting)
    log: bool = False
    values: tuple[float, ...] | None = None  # an explicit list instead of lo:hi:n

    def grid(self) -> np.ndarray:
        if self.values is not None:
            return np.asarray(self.values, float)
        if self.n is None:
            raise SweepError(f"--param {self.name}: a grid needs a count, {self.name}=lo:hi:N")
        if self.log:
            return np.geomspace(self.lo, self.hi, self.n)
        return np.linspace(self.lo, self.hi, self.n)

    def from_unit(self, u):
        """Map ``u`` in [0, 1] onto the bounds (log-uniformly for a log spec)."""
        u = np.asarray(u, float)
        if self.log:
            return np.exp(np.log(self.lo) + u * (np.log(self.hi) - np.log(self.lo)))
        return self.lo + u * (self.hi - self.lo)

    def to_unit(self, v):
        v = np.asarray(v, float)
        if self.log:
            return (np.log(v) - np.log(self.lo)) / (np.log(self.hi) - np.log(self.lo))
        return (v - self.lo) / (self.hi - self.lo)


def parse_param(text: str, need_count: bool = True) -> ParamSpec:
    """``control.k_p=0.5:4:8`` (linear), ``spray.k_pr=log:0.01:1:8`` (geometric), or
    ``control.r_s=0.2,0.25,0.3`` (a list). With ``need_count=False`` the count may be left out
    (``control.k_p=0.5:4``: bounds for sampling or fitting)."""
    if "=" not in text:
        raise SweepError(f"--param {text}: expected section.field=lo:hi:N, log:lo:hi:N or v1,v2,...")
    name, spec = (s.strip() for s in text.split("=", 1))
    if name.count(".") < 1 or not all(name.split(".")):
        raise SweepError(f"--param {text}: expected a config field as section.field, got {name!r}")
    try:
        if "," in spec:
            vals = tuple(float(v) for v in spec.split(","))
            return ParamSpec(name, min(vals), max(vals), len(vals), values=vals)
        log = spec.startswith("log:")
        parts = spec.removeprefix("log:").split(":")
        if len(parts) not in ((2, 3) if not need_count else (3,)):
            raise ValueError("wrong number of fields")
        lo, hi = float(parts[0]), float(parts[1])
        n = int(parts[2]) if len(parts) == 3 else None
    except ValueError:
        form = "lo:hi:N" if need_count else "lo:hi[:N]"
        raise SweepError(f"--param {text}: expected {form}, log:{form} or v1,v2,... with numbers") from None
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        raise SweepError(f"--param {text}: expected finite bounds lo < hi, got {lo} and {hi}")
    if n is not None and n < 1:
        raise SweepError(f"--param {text}: expected a count N >= 1, got {n}")
    if log and lo <= 0:
        raise SweepError(f"--param {text}: a log scale needs lo > 0, got {lo}")
    return ParamSpec(name, lo, hi, n, log)


def check_distinct(specs: list[ParamSpec]) -> None:
    """Each field once: a second ``--param`` of one field used to replace the first silently."""
    names = [s.name for s in specs]
    twice = next((n for n in names if names.count(n) > 1), None)
    if twice is not None:
        raise SweepError(f"--param {twice}: given {names.count(twice)} times; expected each field once "
                         "(a list of values: --param FIELD=v1,v2,...)")


def check_workers(workers: int | None) -> None:
    """``--workers``: a pool size of at least 1 (or not given: the usable cores)."""
    if workers is not None and workers < 1:
        raise SweepError(f"--workers: expected a pool size >= 1, got {workers}")


def design(specs: list[ParamSpec], method: str = "grid", n: int | None = None, seed: int = 0) -> list[dict[str, float]]:
    """The points of the sweep: the full grid (the product of every spec's values, the first
    spec slowest), or ``n`` points of a seeded uniform random or Latin-hypercube sample."""
    if not specs:
        return [{}]
    if method == "grid":
        axes = [s.grid() for s in specs]
        mesh = np.meshgrid(*axes, indexing="ij")
        flat = [m.ravel() for m in mesh]
        return [{s.name: float(f[i]) for s, f in zip(specs, flat)} for i in range(flat[0].size)]
    if n is None or n < 1:
        raise SweepError(f"--sample {method}: give the number of points with --n N (N >= 1)")
    if method == "random":
        u = np.random.default_rng(seed).random((n, len(specs)))
    elif method == "lhs":
        from scipy.stats import qmc

        u = qmc.LatinHypercube(d=len(specs), seed=np.random.default_rng(seed)).random(n)
    else:
        raise SweepError(f"--sample {method}: expected grid, random or lhs")
    return [{s.name: float(s.from_unit(u[i, j])) for j, s in enumerate(specs)} for i in range(n)]


def overrides_for(point: dict[str, float]) -> list[str]:
    """``--set`` strings for a point (``repr`` of a float is valid TOML)."""
    return [f"{k}={v!r}" for k, v in point.items()]


def mission_tasks(config: str | Path, points: list[dict[str, float]], seeds: list[int | None],
                  base_overrides: list[str] | None = None, start_index: int = 0) -> list[dict]:
    """One validated mission per (point, seed), as plain task inputs. A bad value fails here,
    before anything runs, with the config's one-line error."""
    tasks = []
    i = start_index
    for point in points:
        for seed in seeds:  # None: the config's own seed
            ov = list(base_overrides or []) + overrides_for(point) + ([] if seed is None else [f"run.seed={int(seed)}"])
            try:
                m = load_mission(config, ov)
            except ConfigError as e:  # a swept field's error is named by the --param that set it
                bad = next((o for o in overrides_for(point) if str(e).startswith(f"--set {o}:")), None)
                if bad is None:
                    raise
                raise ConfigError(f"--param {str(e).removeprefix('--set ')}") from None
            tasks.append({"index": i, "seed": m.run.seed, "params": dict(point), "config": str(config),
                          "mission": m.model_dump(mode="python")})
            i += 1
    return tasks


# -- the task ----------------------------------------------------------------------------------
_RENAME = {"spray_total": "S", "spray_wasted": "W", "neutralized": "N"}
_SKIP = {"vehicle_ids", "domain", "sources_xy", "config"}


def flatten_summary(summary: dict) -> dict:
    """A run summary as one flat row: lists become ``S1..Sn`` (spray), ``W1..`` (wasted),
    ``N1..`` (neutralized); per-UAV dicts ``arrival_<id>``; missing times are NaN."""
    row: dict = {}
    for k, v in summary.items():
        if k in _SKIP:
            continue
        if isinstance(v, (list, tuple)):
            if all(isinstance(x, (int, float)) for x in v):
                pre = _RENAME.get(k, f"{k}_")
                row.update({f"{pre}{i + 1}": float(x) for i, x in enumerate(v)})
        elif isinstance(v, dict):
            stem = k.removesuffix("_time_s")
            row.update({f"{stem}_{kk}": (math.nan if x is None else float(x)) for kk, x in v.items()})
        elif isinstance(v, bool) or v is None:
            row[k] = v
        elif isinstance(v, (int, float)):
            row[k] = float(v)
        else:
            row[k] = v
    row["wasted_total"] = float(sum(summary.get("spray_wasted", [])))
    return row


def run_task(task: dict) -> dict:
    """Run one mission (``task["mission"]``, a validated mission's fields) with the one-process
    simulator, without figures, and return its flat summary row. Pure: the same task gives the
    same row on any worker. A mission that fails returns its error in the row (no row is lost)."""
    from .outputs import from_sim_result
    from .simulate import simulate

    head = {"run": task["index"], "seed": task["seed"], **task["params"]}
    try:
        m = Mission.model_validate(task["mission"])
        res = simulate(m)
        row = flatten_summary(from_sim_result(res).summary)
        return {**head, **row, "error": ""}
    except Exception as e:  # noqa: BLE001 - a failed mission is a row with its error, never a lost row
        return {**head, "error": f"{type(e).__name__}: {e}"}


# -- tables ------------------------------------------------------------------------------------
def columns(rows: list[dict]) -> list[str]:
    """Every key of every row, in first-seen order, ``error`` last."""
    cols = list(dict.fromkeys(k for r in rows for k in r))
    return [c for c in cols if c != "error"] + (["error"] if "error" in cols else [])


def write_table(rows: list[dict], out: Path, stem: str = "sweep") -> list[Path]:
    """``stem.csv`` and, when pyarrow is installed, ``stem.parquet``; rows in run order."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cols = columns(rows)
    written = []
    p = out / f"{stem}.csv"
    with p.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for r in rows:
            w.writerow(["" if r.get(c) is None else (repr(r[c]) if isinstance(r.get(c), float) else r[c]) for c in cols])
    written.append(p)
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        print(f"note: pyarrow is not installed, so no {stem}.parquet (pip install -e '.[sweep]')", file=sys.stderr)
        return written
    data = {}
    for c in cols:
        vals = [r.get(c) for r in rows]
        if all(v is None or isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
            data[c] = pa.array([math.nan if v is None else float(v) for v in vals], pa.float64())
        elif all(v is None or isinstance(v, bool) for v in vals):
            data[c] = pa.array(vals, pa.bool_())
        else:
            data[c] = pa.array(["" if v is None else str(v) for v in vals], pa.string())
    p = out / f"{stem}.parquet"
    pq.write_table(pa.table(data), p)
    written.append(p)
    return written


def read_table(path: Path) -> list[dict]:
    """A ``sweep.csv`` back as rows (numbers as floats, ``error`` and names as strings)."""
    with Path(path).open() as f:
        rows = list(csv.DictReader(f))

    def conv(k, v):
        if k in ("error", "mission", "algorithm", "mode"):
            return v
        if v in ("True", "False"):
            return v == "True"
        try:
            return float(v)
        except ValueError:
            return v
    return [{k: conv(k, v) for k, v in r.items()} for r in rows]


# -- plots -------------------------------------------------------------------------------------
def _numeric_outputs(rows: list[dict], params: list[str]) -> list[str]:
    skip = set(params) | {"run", "seed", "error"}
    out = []
    for c in columns(rows):
        if c in skip:
            continue
        v = np.array([r.get(c) if isinstance(r.get(c), (int, float)) and not isinstance(r.get(c), bool) else np.nan
                      for r in rows], float)
        if np.isfinite(v).any() and np.nanmax(v) != np.nanmin(v):
            out.append(c)
    return out


def write_plots(rows: list[dict], specs: list[ParamSpec], out: Path) -> list[Path]:
    """``plots/vs_<param>.png``, one per parameter, with a panel for every output that varies:
    each run a dot, and at each grid value the mean over the other parameters and seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out) / "plots"
    out.mkdir(parents=True, exist_ok=True)
    ok = [r for r in rows if not r.get("error")]
    names = _numeric_outputs(ok, [s.name for s in specs])
    if not names:
        return []
    ncol = min(5, len(names))
    nrow = -(-len(names) // ncol)
    written = []
    for s in specs:
        x = np.array([r[s.name] for r in ok], float)
        ux = np.unique(x)
        fig, axes = plt.subplots(nrow, ncol, figsize=(3.0 * ncol, 2.3 * nrow), squeeze=False)
        for ax, name in zip(axes.ravel(), names):
            y = np.array([r.get(name, np.nan) for r in ok], float)
            ax.plot(x, y, ".", ms=3, alpha=0.6)
            if ux.size <= 50:
                with np.errstate(all="ignore"), warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    ax.plot(ux, [np.nanmean(y[x == v]) for v in ux], "-", lw=1.2, color="C1")
            if s.log:
                ax.set_xscale("log")
            ax.set_title(name, fontsize=9)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
        for ax in axes.ravel()[len(names):]:
            ax.set_visible(False)
        fig.supxlabel(s.name)
        fig.subplots_adjust(left=0.05, right=0.98, bottom=0.6 / (2.3 * nrow), top=1 - 0.4 / (2.3 * nrow),
                            hspace=0.45, wspace=0.3)
        p = out / f"vs_{s.name.replace('.', '_')}.png"
        fig.savefig(p, dpi=70)
        plt.close(fig)
        written.append(p)
    return written


# -- the sweep ---------------------------------------------------------------------------------
def run_sweep(config: str | Path, specs: list[ParamSpec], seeds: list[int], out: Path, *, method: str = "grid",
              n: int | None = None, sample_seed: int = 0, overrides: list[str] | None = None,
              scheduler: str | None = None, workers: int | None = None, quiet: bool = False,
              figures: bool = True, on_row=None, connect_timeout_s: float = 10.0) -> list[dict]:
    """Run the sweep and write its table, design and plots into ``out``; return the rows."""
    from .executors import open_executor

    points = design(specs, method, n, sample_seed)
    tasks = mission_tasks(config, points, seeds, overrides)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)  # a bad --out fails before the missions, not after them
    done: list[dict] = []

    def got(row: dict) -> None:
        done.append(row)
        if on_row:
            on_row(row)

    def meta(rows: list[dict], where: str, retried: int, wall: float) -> dict:
        return {"config": str(config), "method": method, "n": len(tasks), "sample_seed": sample_seed,
                "seeds": seeds, "overrides": overrides or [],
                "params": [{"name": s.name, "lo": s.lo, "hi": s.hi, "n": s.n, "log": s.log} for s in specs],
                "executor": where, "wall_s": wall, "missions_per_s": len(rows) / wall if wall else None,
                "failed": sum(1 for r in rows if r.get("error")), "retried": retried}

    t0 = time.perf_counter()
    with open_executor(scheduler, workers, connect_timeout_s) as ex:
        try:
            rows = ex.map(run_task, tasks, desc=f"sweep {Path(config).stem}", quiet=quiet, on_result=got)
        except KeyboardInterrupt:  # the missions done are kept: a partial table, marked so in sweep.json
            rows = sorted(done, key=lambda r: r["run"])
            write_table(rows, out)
            (out / "sweep.json").write_text(json.dumps(
                {**meta(rows, ex.describe(), ex.retried, time.perf_counter() - t0), "interrupted": True,
                 "completed": len(rows)}, indent=2) + "\n")
            print(f"sweep: interrupted after {len(rows)} of {len(tasks)} missions; wrote them to "
                  f"{out}/sweep.csv (sweep.json: \"interrupted\": true)", file=sys.stderr)
            raise
        where, retried = ex.describe(), ex.retried
    wall = time.perf_counter() - t0
    rows = sorted(rows, key=lambda r: r["run"])
    write_table(rows, out)
    (out / "sweep.json").write_text(json.dumps(meta(rows, where, retried, wall), indent=2) + "\n")
    if figures:
        write_plots(rows, specs, out)
    return rows


def add_executor_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="run each mission as a task on this Dask scheduler (default: a local process pool)")
    p.add_argument("--workers", type=int, help="local pool size (default: the usable cores)")
    p.add_argument("--connect-timeout-s", type=float, default=10.0, metavar="S",
                   help="--scheduler: how long to keep trying to reach the scheduler (default: 10)")


def add_parser(sub) -> None:
    from .argtypes import out_path

    s = sub.add_parser("sweep", help="run a grid or sample of missions with `sim`; a table and plots")
    s.add_argument("config", type=Path)
    s.add_argument("--param", action="append", required=True, metavar="SECTION.FIELD=SPEC",
                   help="lo:hi:N (linear), log:lo:hi:N (geometric) or v1,v2,...; repeat for each parameter")
    s.add_argument("--seeds", type=int, default=1, help="seeds per point (run.seed = 0..N-1)")
    s.add_argument("--sample", choices=["grid", "random", "lhs"], default="grid",
                   help="the full grid, or N seeded uniform random or Latin-hypercube points within the bounds")
    s.add_argument("--n", type=int, help="number of points for --sample random/lhs")
    s.add_argument("--sample-seed", type=int, default=0, help="seed of the random/LHS sample")
    s.add_argument("--set", action="append", metavar="SECTION.FIELD=VALUE", help="override a config field for every run")
    s.add_argument("--no-plots", action="store_true")
    s.add_argument("--out", type=out_path, required=True)
    s.add_argument("--quiet", action="store_true")
    add_executor_args(s)
    s.set_defaults(func=cmd_sweep)


def cmd_sweep(a) -> int:
    try:
        specs = [parse_param(p, need_count=a.sample == "grid") for p in a.param]
        if a.seeds < 1:
            raise SweepError(f"--seeds: expected a count >= 1, got {a.seeds}")
        check_distinct(specs)
        check_workers(a.workers)
        rows = run_sweep(a.config, specs, list(range(a.seeds)), a.out, method=a.sample, n=a.n,
                         sample_seed=a.sample_seed, overrides=a.set, scheduler=a.scheduler, workers=a.workers,
                         quiet=a.quiet, figures=not a.no_plots, connect_timeout_s=a.connect_timeout_s)
    except SweepError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    failed = sum(1 for r in rows if r.get("error"))
    meta = json.loads((Path(a.out) / "sweep.json").read_text())
    print(f"sweep: {len(rows)} missions in {meta['wall_s']:.1f} s on {meta['executor']} "
          f"({failed} failed); wrote {a.out}/sweep.csv, sweep.parquet, sweep.json and plots/")
    return 1 if failed else 0

