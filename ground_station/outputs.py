"""Run outputs shared by ``sim`` and ``run``: summary.json, the time series, figures.

Both commands produce a :class:`RunData` (plain arrays) and hand it to
:func:`write_run`, so their output directories have the same shape and the
report/replay tools read either.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["RunData", "RUN_ONLY", "clear_earlier_run", "write_run", "read_timeseries", "from_sim_result", "figure_frame", "TIMESERIES", "SUMMARY", "MASS_SERIES",
           "timeseries_header", "timeseries_row", "summary_json"]

RUN_ONLY = ("logs", "tlogs", "zenoh_traffic.csv", "ticks.bin")
"""What only ``run`` writes into its output directory (``sim`` writes none of these)."""
REPORT_PAGE = "report.html"


def clear_earlier_run(out: Path, names) -> list[str]:
    """Remove what an earlier run left in ``out`` among ``names`` (files or folders this
    command would not write again), so that a run into the directory of another is not mixed
    with it: ``logs/host2.log`` and the tlogs of vehicles the new run lacked stayed beside its
    files, and ``report``/``replay`` read them. Returns what was removed, and says so."""
    import shutil
    import sys

    gone = []
    for name in names:
        p = Path(out) / name
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
            gone.append(f"{name}/")
        elif p.exists() or p.is_symlink():
            p.unlink()
            gone.append(name)
    if gone:
        print(f"note: {out} held an earlier run's {', '.join(gone)}: removed", file=sys.stderr, flush=True)
    return gone


TIMESERIES = "timeseries.csv"
SUMMARY = "summary.json"
MASS_SERIES = "mass.csv"


@dataclass
class RunData:
    """A finished run, as arrays indexed [tick, uav]."""

    summary: dict
    vehicle_ids: list[int]
    t: np.ndarray  # (T,)
    P: np.ndarray  # (T,) ∫ρ at t
    east_m: np.ndarray  # (T, n)
    north_m: np.ndarray  # (T, n)
    spray_rate: np.ndarray  # (T, n) actual over [t, t+dt]
    spray_cum: np.ndarray  # (T, n) cumulative at t+dt
    in_area: np.ndarray  # (T, n) bool
    mass_t: np.ndarray  # fine ∫ρ samples
    mass: np.ndarray
    domain: tuple[float, float]
    sources_xy: np.ndarray  # (m, 2) source positions at t=0 (for maps)
    source_distance: np.ndarray  # (T, n) distance to the nearest source
    concentration_map: np.ndarray | None = None  # a concentration map for the figure
    field_label: str = ""
    extra_series: dict = field(default_factory=dict)


def _sources_at_start(sources) -> np.ndarray:
    """(m, 2) positions of the sources at t = 0 (what the maps mark)."""
    return np.array([s.position(0.0) for s in sources]).reshape(-1, 2)


def figure_frame(m):
    """The :class:`~ground_station.figures.Frame` of a mission not yet flown, the very frame
    :func:`from_sim_result`'s data will have: its figure renderers can build before the run ends."""
    from .figures import Frame
    from .scenario import build_sources

    src0 = _sources_at_start(build_sources(m))
    return Frame(m.name, tuple(v.id for v in m.vehicles), (float(m.domain.width_m), float(m.domain.height_m)),
                 tuple((float(x), float(y)) for x, y in src0), True)


def from_sim_result(res) -> RunData:
    from .simulate import tick_columns

    m = res.mission
    cols = tick_columns(res.ticks, len(m.vehicles))
    t, pos = cols["t_s"], cols["pos"]
    src0 = _sources_at_start(res.source_track.sources)
    dist = np.array([res.source_track.nearest_distance(tk, p) for tk, p in zip(t, pos)]).reshape(len(t), len(m.vehicles))
    summary = res.summary()
    summary["domain"] = [m.domain.width_m, m.domain.height_m]
    # paper Fig 9: when each UAV first comes within 20 % of the domain's size of a source
    near = 0.2 * min(m.domain.width_m, m.domain.height_m)
    summary["source_approach_m"] = near
    summary["source_approach_time_s"] = {
        str(vid): (float(t[np.flatnonzero(dist[:, j] < near)[0]]) if np.any(dist[:, j] < near) else None)
        for j, vid in enumerate(m.vehicle_ids)}
    summary["sources_xy"] = src0.tolist()
    return RunData(
        summary=summary,
        vehicle_ids=[v.id for v in m.vehicles],
        t=t,
        P=cols["mass_start"],
        east_m=pos[:, :, 0],
        north_m=pos[:, :, 1],
        spray_rate=cols["spray_rate"],
        spray_cum=cols["sprayed"],
        in_area=cols["in_area"],
        mass_t=res.mass_t,
        mass=res.mass,
        domain=(m.domain.width_m, m.domain.height_m),
        sources_xy=src0,
        source_distance=dist,
        concentration_map=res.peak_rho,
        field_label=_peak_label(summary),
    )


def _peak_label(summary: dict) -> str:
    """The trajectory map's second title line: which field it shows."""
    return f"ρ at the peak of ∫ρ (t = {summary['t_max']:.2f} s)"


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))


def _clean(o):
    """JSON has no inf/nan: write them as strings so the file stays valid JSON."""
    if isinstance(o, float) and not math.isfinite(o):
        return str(o)
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    return o


def timeseries_header(vehicle_ids) -> list[str]:
    head = ["t_s", "P_total"]
    for vid in vehicle_ids:
        head += [f"uav{vid}_east_m", f"uav{vid}_north_m", f"uav{vid}_spray_rate", f"uav{vid}_spray_cum",
                 f"uav{vid}_in_area", f"uav{vid}_source_dist_m"]
    return head


def timeseries_row(t, P, east, north, rate, cum, in_area, dist) -> list:
    """One tick of ``timeseries.csv`` (per-UAV arrays of one tick)."""
    row = [repr(float(t)), repr(float(P))]
    for j in range(len(east)):
        row += [repr(float(east[j])), repr(float(north[j])), repr(float(rate[j])), repr(float(cum[j])),
                int(bool(in_area[j])), repr(float(dist[j]))]
    return row


def summary_json(summary: dict) -> str:
    return json.dumps(_clean(summary), indent=2, default=_json_default) + "\n"


def write_run(data: RunData, out: Path, figures: bool = True, worker=None) -> list[Path]:
    """Write a run directory. ``worker`` (a :class:`~ground_station.figure_worker.FigureWorker`
    made when the command started) draws the figures, from ``data`` unless it was handed its
    data already (``run``, at the last tick); without one they are drawn here."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if figures and worker is not None and not worker.submitted:
        worker.submit(data, out)  # the renderers draw while the files below are written
    written = []
    p = out / SUMMARY
    p.write_text(summary_json(data.summary))
    written.append(p)
    p = out / TIMESERIES
    with p.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(timeseries_header(data.vehicle_ids))
        for k in range(len(data.t)):
            w.writerow(timeseries_row(data.t[k], data.P[k], data.east_m[k], data.north_m[k], data.spray_rate[k],
                                      data.spray_cum[k], data.in_area[k], data.source_distance[k]))
    written.append(p)
    p = out / MASS_SERIES
    np.savetxt(p, np.column_stack([data.mass_t, data.mass]), delimiter=",", header="t_s,P_total", comments="")
    written.append(p)
    if data.concentration_map is not None:
        np.save(out / "field.npy", data.concentration_map)
    if figures and worker is not None:
        written += worker.collect()
    elif figures:
        from .figures import write_figures

        written += write_figures(data, out)
    elif worker is not None:
        worker.close()
    return written


def read_timeseries(path: Path) -> dict[str, np.ndarray]:
    """Read ``timeseries.csv`` back into columns (used by compare, report, replay)."""
    rows = []
    with Path(path).open() as f:
        r = csv.reader(f)
        head = next(r, None)
        if not head:
            raise ValueError(f"{path}: empty, expected a header line")
        for row in r:
            try:
                if len(row) != len(head):
                    raise ValueError(f"{len(row)} values for {len(head)} columns")
                rows.append([float(x) for x in row])
            except ValueError as e:
                raise ValueError(f"{path}: line {r.line_num}: {e}") from None
    arr = np.array(rows, dtype=float).reshape(-1, len(head))
    return {h: arr[:, i] for i, h in enumerate(head)}


def load_run(out: Path) -> RunData:
    """Read a run directory written by :func:`write_run` (sim or run)."""
    out = Path(out)
    try:
        summary = json.loads((out / SUMMARY).read_text())
        ids = [int(v) for v in summary["vehicle_ids"]]
    except json.JSONDecodeError as e:
        raise ValueError(f"{out / SUMMARY}: invalid JSON: {e}") from None
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{out / SUMMARY}: expected 'vehicle_ids', a list of vehicle ids ({type(e).__name__}: {e})") from None
    cols = read_timeseries(out / TIMESERIES)

    def col(name):
        if name not in cols:
            raise ValueError(f"{out / TIMESERIES}: header lacks column {name!r}")
        return cols[name]

    def stack(suffix):
        return np.column_stack([col(f"uav{vid}_{suffix}") for vid in ids])
    mass = np.loadtxt(out / MASS_SERIES, delimiter=",", skiprows=1).reshape(-1, 2)
    field_path = out / "field.npy"
    return RunData(
        summary=summary,
        vehicle_ids=ids,
        t=col("t_s"),
        P=col("P_total"),
        east_m=stack("east_m"),
        north_m=stack("north_m"),
        spray_rate=stack("spray_rate"),
        spray_cum=stack("spray_cum"),
        in_area=stack("in_area").astype(bool),
        mass_t=mass[:, 0],
        mass=mass[:, 1],
        domain=tuple(summary.get("domain", (1.0, 1.0))),
        sources_xy=np.asarray(summary.get("sources_xy", []), float).reshape(-1, 2),
        source_distance=stack("source_dist_m"),
        concentration_map=np.load(field_path) if field_path.exists() else None,
        field_label=_peak_label(summary) if field_path.exists() and "t_max" in summary else "",
    )
