"""PNG figures in the style of the paper's Figs 7–12.

- ``trajectories.png``: UAV trajectories over a concentration map (Figs 7, 10);
- ``pollutant.png``: total pollutant ∫ρ against time (Figs 8, 11);
- ``spray_rates.png``: each UAV's spray rate against time (Figs 4, 12);
- ``source_distance.png``: each UAV's distance to the nearest source (Fig 9).

Drawn with matplotlib's object API (``Figure`` on the Agg canvas, no ``pyplot`` state) and
fixed margins instead of ``tight_layout``, which draws every figure once more to measure it:
together about half the cost of a figure. matplotlib is imported only when a figure is drawn,
so :data:`FIGURES` is cheap to read; :mod:`ground_station.figure_worker` renders the figures
in forked children that import matplotlib while the mission runs.
"""

from __future__ import annotations

from pathlib import Path

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["FIGURES", "write_figures", "overlay_pollutant", "warm_up"]

DPI = 110
_MARGINS = dict(left=0.12, right=0.97, bottom=0.12, top=0.91)
"""Fixed subplot margins (fractions of the figure) with room for the tick labels, the axis
labels and a one-line title at these sizes; the trajectory map has its own (two-line title,
colour bar)."""


def _colors(n):
    from matplotlib import colormaps

    cmap = colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(i % cmap.N) for i in range(n)]


def _trajectories(data, fig: Figure) -> None:
    ax = fig.add_subplot()
    cols = _colors(len(data.vehicle_ids))
    w, h = data.domain
    if data.concentration_map is not None:
        im = ax.imshow(data.concentration_map, origin="lower", extent=(0, w, 0, h), cmap="viridis", aspect="equal")
        fig.colorbar(im, ax=ax, label="concentration ρ")
    for j, vid in enumerate(data.vehicle_ids):
        ax.plot(data.east_m[:, j], data.north_m[:, j], "-", color=cols[j], lw=1.5, label=f"UAV {vid}")
        ax.plot(data.east_m[0, j], data.north_m[0, j], "o", color=cols[j], mec="k")
        ax.plot(data.east_m[-1, j], data.north_m[-1, j], "s", color=cols[j], mec="k")
    if len(data.sources_xy):
        ax.plot(data.sources_xy[:, 0], data.sources_xy[:, 1], "r*", ms=12, label="source (t=0)")
    ax.set_xlim(0, w)
    ax.set_ylim(0, h)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(f"{data.summary.get('mission', '')}: trajectories (o start, □ end)\n{data.field_label}", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")


def _pollutant(data, fig: Figure) -> None:
    ax = fig.add_subplot()
    s = data.summary
    ax.plot(data.mass_t, data.mass, "k-")
    ax.plot([s["t_max"]], [s["P_max"]], "ro")
    ax.annotate(f"P_max={s['P_max']:.3f} at t={s['t_max']:.2f}", (s["t_max"], s["P_max"]), fontsize=8,
                xytext=(5, 5), textcoords="offset points")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("total pollutant P = ∫ρ")
    ax.set_title(f"{s.get('mission', '')}: total pollutant (P_final={s['P_final']:.3f})", fontsize=9)
    ax.grid(alpha=0.3)


def _per_uav(series: str, ylabel: str, what: str, step: bool = False):
    def draw(data, fig: Figure) -> None:
        ax = fig.add_subplot()
        cols = _colors(len(data.vehicle_ids))
        y = getattr(data, series)
        for j, vid in enumerate(data.vehicle_ids):
            if step:
                ax.step(data.t, y[:, j], where="post", color=cols[j], label=f"UAV {vid}")
            else:
                ax.plot(data.t, y[:, j], color=cols[j], label=f"UAV {vid}")
        ax.set_xlabel("t (s)")
        ax.set_ylabel(ylabel)
        ax.set_title(f"{data.summary.get('mission', '')}: {what}", fontsize=9)
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    return draw


FIGURES = {
    # name: (draw(data, fig), figure size in inches, margins)
    "trajectories.png": (_trajectories, (6, 5.4), dict(left=0.11, right=0.98, bottom=0.1, top=0.9)),
    "pollutant.png": (_pollutant, (6, 4), _MARGINS),
    "spray_rates.png": (_per_uav("spray_rate", "spray rate (units/s)", "spray rates", step=True), (6, 4), _MARGINS),
    "source_distance.png": (_per_uav("source_distance", "distance to nearest source (m)", "distance to the source"),
                            (6, 4), _MARGINS),
}


def write_figures(data, out: Path, names=None) -> list[Path]:
    """Write ``names`` (default: every one of :data:`FIGURES`, in that order) into ``out``."""
    from matplotlib.figure import Figure

    out = Path(out)
    paths = []
    for name in FIGURES if names is None else names:
        draw, size, margins = FIGURES[name]
        fig = Figure(figsize=size)
        draw(data, fig)
        paths.append(_save(fig, out / name, margins))
    return paths


def warm_up() -> None:
    """Draw a small throw-away figure: the first figure of a process also loads the font, the
    text layout caches and the PNG writer (about 25 ms), which a renderer waiting for its data
    can do before the data comes."""
    import io

    from matplotlib.figure import Figure

    fig = Figure(figsize=(2, 1.5))
    ax = fig.add_subplot()
    ax.plot([0, 1], [0, 1], label="UAV 1")
    ax.set_title("ρ (m)", fontsize=9)
    ax.legend(fontsize=7)
    fig.savefig(io.BytesIO(), dpi=DPI, format="png")


def overlay_pollutant(runs: list, out: Path) -> Path:
    """P(t) of several runs on one axis (the compare command's overlay)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 4.5))
    ax = fig.add_subplot()
    for data in runs:
        ax.plot(data.mass_t, data.mass, label=data.summary.get("mission", "?"))
    ax.set_xlabel("t (s)")
    ax.set_ylabel("total pollutant P = ∫ρ")
    ax.set_title("total pollutant against time")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, Path(out), dict(left=0.11, right=0.97, bottom=0.11, top=0.92))


def _save(fig: Figure, path: Path, margins: dict) -> Path:
    fig.subplots_adjust(**margins)
    fig.savefig(path, dpi=DPI)  # a bare Figure draws on the Agg canvas: no backend to select
    return path
