"""PNG figures in the style of the paper's Figs 7–12.

- ``trajectories.png``: UAV trajectories over a concentration map (Figs 7, 10);
- ``pollutant.png``: total pollutant ∫ρ against time (Figs 8, 11);
- ``spray_rates.png``: each UAV's spray rate against time (Figs 4, 12);
- ``source_distance.png``: each UAV's distance to the nearest source (Fig 9).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


__all__ = ["write_figures", "overlay_pollutant"]


def _colors(n):
    cmap = plt.get_cmap("tab10" if n <= 10 else "tab20")
    return [cmap(i % cmap.N) for i in range(n)]


def write_figures(data, out: Path) -> list[Path]:
    out = Path(out)
    paths = []
    n = len(data.vehicle_ids)
    cols = _colors(n)
    w, h = data.domain
    title = data.summary.get("mission", "")

    fig, ax = plt.subplots(figsize=(6, 5.4))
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
    ax.set_title(f"{title}: trajectories (o start, □ end)\n{data.field_label}", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    paths.append(_save(fig, out / "trajectories.png"))

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(data.mass_t, data.mass, "k-")
    s = data.summary
    ax.plot([s["t_max"]], [s["P_max"]], "ro")
    ax.annotate(f"P_max={s['P_max']:.3f} at t={s['t_max']:.2f}", (s["t_max"], s["P_max"]), fontsize=8,
                xytext=(5, 5), textcoords="offset points")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("total pollutant P = ∫ρ")
    ax.set_title(f"{title}: total pollutant (P_final={s['P_final']:.3f})", fontsize=9)
    ax.grid(alpha=0.3)
    paths.append(_save(fig, out / "pollutant.png"))

    fig, ax = plt.subplots(figsize=(6, 4))
    for j, vid in enumerate(data.vehicle_ids):
        ax.step(data.t, data.spray_rate[:, j], where="post", color=cols[j], label=f"UAV {vid}")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("spray rate (units/s)")
    ax.set_title(f"{title}: spray rates", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    paths.append(_save(fig, out / "spray_rates.png"))

    fig, ax = plt.subplots(figsize=(6, 4))
    for j, vid in enumerate(data.vehicle_ids):
        ax.plot(data.t, data.source_distance[:, j], color=cols[j], label=f"UAV {vid}")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("distance to nearest source (m)")
    ax.set_title(f"{title}: distance to the source", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    paths.append(_save(fig, out / "source_distance.png"))
    return paths


def overlay_pollutant(runs: list, out: Path) -> Path:
    """P(t) of several runs on one axis (the compare command's overlay)."""
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for data in runs:
        ax.plot(data.mass_t, data.mass, label=data.summary.get("mission", "?"))
    ax.set_xlabel("t (s)")
    ax.set_ylabel("total pollutant P = ∫ρ")
    ax.set_title("total pollutant against time")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, Path(out))


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
