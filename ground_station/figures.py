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

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["FIGURES", "Frame", "Prepared", "write_figures", "overlay_pollutant", "warm_up"]

DPI = 110
_MARGINS = dict(left=0.12, right=0.97, bottom=0.12, top=0.91)
"""Fixed subplot margins (fractions of the figure) with room for the tick labels, the axis
labels and a one-line title at these sizes; the trajectory map has its own (two-line title,
colour bar)."""
_PNG = {"compress_level": 3}
"""zlib's level for the PNGs: 3 encodes a figure in 9-14 ms against 14-21 ms at Pillow's
default 6, for files 5-10 % larger (27-68 kB)."""


@dataclass(frozen=True)
class Frame:
    """What a run's figures show before any of it has flown: enough to build every axis, line
    and legend (:class:`Prepared`) while the mission is still running. From the mission
    (:func:`ground_station.outputs.figure_frame`) or from a finished run (:meth:`of`)."""

    mission: str
    vehicle_ids: tuple[int, ...]
    domain: tuple[float, float]
    sources_xy: tuple[tuple[float, float], ...]
    has_map: bool

    @classmethod
    def of(cls, data) -> "Frame":
        """The frame of a finished run (a :class:`~ground_station.outputs.RunData`)."""
        return cls(str(data.summary.get("mission", "")), tuple(int(v) for v in data.vehicle_ids),
                   (float(data.domain[0]), float(data.domain[1])),
                   tuple((float(x), float(y)) for x, y in np.asarray(data.sources_xy, float).reshape(-1, 2)),
                   data.concentration_map is not None)


LEGEND_MAX_UAVS = 16
"""Above this many UAVs the figures name no UAV: a legend of 256 entries ran off the figure
and over its axes, and its 20 colours repeat anyway. The lines are thinner, and the title says
how many UAVs there are (``timeseries.csv`` has each one's columns)."""


def _uav_label(frame: Frame, vid: int) -> str | None:
    return f"UAV {vid}" if len(frame.vehicle_ids) <= LEGEND_MAX_UAVS else None


def _swarm_note(frame: Frame) -> str:
    n = len(frame.vehicle_ids)
    return "" if n <= LEGEND_MAX_UAVS else f" ({n} UAVs)"


def _colors(n):
    from matplotlib import colormaps

    cmap = colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(i % cmap.N) for i in range(n)]


class _Trajectories:
    size, margins = (6, 5.4), dict(left=0.11, right=0.98, bottom=0.1, top=0.9)

    def __init__(self, frame: Frame, fig: Figure) -> None:
        self.ax = ax = fig.add_subplot()
        cols = _colors(len(frame.vehicle_ids))
        w, h = frame.domain
        self.im = None
        if frame.has_map:
            self.im = ax.imshow(np.zeros((1, 1)), origin="lower", extent=(0, w, 0, h), cmap="viridis", aspect="equal")
            fig.colorbar(self.im, ax=ax, label="concentration ρ")
        self.lines = []
        lw = 1.5 if len(frame.vehicle_ids) <= LEGEND_MAX_UAVS else 0.8
        for j, vid in enumerate(frame.vehicle_ids):
            self.lines.append((ax.plot([], [], "-", color=cols[j], lw=lw, label=_uav_label(frame, vid))[0],
                               ax.plot([], [], "o", color=cols[j], mec="k")[0],
                               ax.plot([], [], "s", color=cols[j], mec="k")[0]))
        if frame.sources_xy:
            src = np.asarray(frame.sources_xy)
            ax.plot(src[:, 0], src[:, 1], "r*", ms=12, label="source (t=0)")
        ax.set_xlim(0, w)
        ax.set_ylim(0, h)
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        self._title = f"{frame.mission}: trajectories{_swarm_note(frame)} (o start, □ end)\n"  # and the field's label
        self.title = ax.set_title(self._title, fontsize=9)
        if frame.sources_xy or len(frame.vehicle_ids) <= LEGEND_MAX_UAVS:
            ax.legend(fontsize=7, loc="upper left")

    def fill(self, data) -> None:
        if self.im is not None:
            self.im.set_data(data.concentration_map)
            self.im.autoscale()  # vmin, vmax: the map's range, as imshow's own
        for j, (track, start, end) in enumerate(self.lines):
            track.set_data(data.east_m[:, j], data.north_m[:, j])
            start.set_data(data.east_m[:1, j], data.north_m[:1, j])
            end.set_data(data.east_m[-1:, j], data.north_m[-1:, j])
        self.title.set_text(self._title + data.field_label)


def _autoscale(ax) -> None:
    """Limits from the data now set (as the first draw of a figure made with it)."""
    ax.relim()
    ax.autoscale_view()


class _Pollutant:
    size, margins = (6, 4), _MARGINS

    def __init__(self, frame: Frame, fig: Figure) -> None:
        self.ax = ax = fig.add_subplot()
        self.mission = frame.mission
        self.line = ax.plot([], [], "k-")[0]
        self.peak = ax.plot([], [], "ro")[0]
        ax.set_xlabel("t (s)")
        ax.set_ylabel("total pollutant P = ∫ρ")
        self.title = ax.set_title(f"{frame.mission}: total pollutant (P_final=0.000)", fontsize=9)
        ax.grid(alpha=0.3)

    def fill(self, data) -> None:
        s = data.summary
        self.line.set_data(data.mass_t, data.mass)
        self.peak.set_data([s["t_max"]], [s["P_max"]])
        self.ax.annotate(f"P_max={s['P_max']:.3f} at t={s['t_max']:.2f}", (s["t_max"], s["P_max"]), fontsize=8,
                         xytext=(5, 5), textcoords="offset points")
        self.title.set_text(f"{self.mission}: total pollutant (P_final={s['P_final']:.3f})")
        _autoscale(self.ax)


def _per_uav(series: str, ylabel: str, what: str, step: bool = False):
    class PerUav:
        size, margins = (6, 4), _MARGINS

        def __init__(self, frame: Frame, fig: Figure) -> None:
            self.ax = ax = fig.add_subplot()
            cols = _colors(len(frame.vehicle_ids))
            named = len(frame.vehicle_ids) <= LEGEND_MAX_UAVS
            kw = {} if named else {"lw": 0.8}
            if step:
                self.lines = [ax.step([], [], where="post", color=cols[j], label=_uav_label(frame, vid), **kw)[0]
                              for j, vid in enumerate(frame.vehicle_ids)]
            else:
                self.lines = [ax.plot([], [], color=cols[j], label=_uav_label(frame, vid), **kw)[0]
                              for j, vid in enumerate(frame.vehicle_ids)]
            ax.set_xlabel("t (s)")
            ax.set_ylabel(ylabel)
            ax.set_title(f"{frame.mission}: {what}{_swarm_note(frame)}", fontsize=9)
            if named:
                ax.legend(fontsize=7)
            ax.grid(alpha=0.3)

        def fill(self, data) -> None:
            y = getattr(data, series)
            for j, line in enumerate(self.lines):
                line.set_data(data.t, y[:, j])
            _autoscale(self.ax)

    return PerUav


FIGURES = {
    # name: the figure's class (built from a Frame onto a Figure, filled with the run's data)
    "trajectories.png": _Trajectories,
    "pollutant.png": _Pollutant,
    "spray_rates.png": _per_uav("spray_rate", "spray rate (units/s)", "spray rates", step=True),
    "source_distance.png": _per_uav("source_distance", "distance to nearest source (m)", "distance to the source"),
}


class Prepared:
    """The figures ``names`` (default: all of :data:`FIGURES`) of a run not yet finished, built
    from its :class:`Frame`. :meth:`draw` draws them once, data-less, which creates their
    ticks and lays out their text, so that :meth:`write` after the run costs only the last
    draw and the PNG. The bytes :meth:`write` gives do not depend on whether :meth:`draw` ran
    (a test checks it)."""

    def __init__(self, frame: Frame, names=None) -> None:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        self.frame = frame
        self.names = list(FIGURES if names is None else names)
        self._figs = []
        for name in self.names:
            cls = FIGURES[name]
            fig = Figure(figsize=cls.size, dpi=DPI)
            FigureCanvasAgg(fig)
            painter = cls(frame, fig)
            fig.subplots_adjust(**cls.margins)
            self._figs.append((fig, painter))

    def draw(self, until=None) -> int:
        """Draw the figures once, data-less; stop before the next one once ``until()`` is true.
        Returns how many were drawn."""
        for k, (fig, _) in enumerate(self._figs):
            if until is not None and until():
                return k
            fig.canvas.draw()
        return len(self._figs)

    def write(self, data, out: Path) -> list[Path]:
        """Fill the figures with ``data`` and write them into ``out``; figures built for another
        frame (a run that is not ``data``'s) are built again first."""
        if Frame.of(data) != self.frame:
            return Prepared(Frame.of(data), self.names).write(data, out)
        out = Path(out)
        paths = []
        for name, (fig, painter) in zip(self.names, self._figs):
            painter.fill(data)
            fig.savefig(out / name, dpi=DPI, pil_kwargs=_PNG)  # the figure's own Agg canvas
            paths.append(out / name)
        self._figs = []  # filled once
        return paths


def write_figures(data, out: Path, names=None) -> list[Path]:
    """Write ``names`` (default: every one of :data:`FIGURES`, in that order) into ``out``."""
    return Prepared(Frame.of(data), names).write(data, out)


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

    from .compare import label_of

    fig = Figure(figsize=(7, 4.5))
    ax = fig.add_subplot()
    for data in runs:
        ax.plot(data.mass_t, data.mass, label=label_of(data.summary))
    ax.set_xlabel("t (s)")
    ax.set_ylabel("total pollutant P = ∫ρ")
    ax.set_title("total pollutant against time")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, Path(out), dict(left=0.11, right=0.97, bottom=0.11, top=0.92))


def _save(fig: Figure, path: Path, margins: dict) -> Path:
    fig.subplots_adjust(**margins)
    fig.savefig(path, dpi=DPI, pil_kwargs=_PNG)  # a bare Figure draws on the Agg canvas: no backend to select
    return path
