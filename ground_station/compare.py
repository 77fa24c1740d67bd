"""``compare``: run several missions and tabulate them like the paper's Tables 1 and 2."""

from __future__ import annotations

import statistics
from pathlib import Path

__all__ = ["PAPER_TABLE1", "PAPER_TABLE2", "comparison_markdown", "label_of", "run_dirs", "vehicle_ids_of"]

# Section 5 of the paper, keyed by the mission names of config/paper/*.toml.
PAPER_TABLE1 = {
    "paper-cvt": (12.9186, 1.7980, 1.9330),
    "paper-consensus": (12.7850, 1.7420, 1.5743),
    "paper-cvt-spray-limit": (10.3318, 2.3080, 4.6901),
    "paper-consensus-spray-limit": (12.7850, 1.7420, 2.9365),
}
PAPER_TABLE2 = {
    "paper-cvt": (4.25, 0.53, 9.01, 4.18),
    "paper-consensus": (4.47, 0.69, 8.75, 4.42),
    "paper-cvt-spray-limit": (3.89, 0.31, 7.01, 4.02),
    "paper-consensus-spray-limit": (4.67, 0.70, 7.00, 4.61),
}


PER_UAV_COLUMNS_MAX = 16
"""Up to this many UAVs (over all the missions compared) the tables have a column per UAV;
above, each row gives the swarm's spread (the smallest, median and largest spray, and how many
UAVs got there when). A 256-UAV mission made tables 256 columns wide."""


def vehicle_ids_of(s: dict) -> list[int]:
    """A summary's vehicle ids, in its order (older summaries without them: 1, 2, …)."""
    return [int(v) for v in s.get("vehicle_ids") or range(1, len(s["spray_total"]) + 1)]


def run_dirs(configs: list, names: list[str]) -> list[str]:
    """A folder name for each mission ``compare`` runs, all different: its mission name where
    that is unique, else its config's file stem, else that stem numbered in order (two
    configs named alike, or one config given twice, overwrote one run with the other and
    tabulated it twice)."""
    dirs = [n if names.count(n) == 1 else Path(c).stem for c, n in zip(configs, names)]
    if len(set(dirs)) < len(dirs):
        dirs = [d if dirs.count(d) == 1 else f"{d}-{dirs[:i].count(d) + 1}" for i, d in enumerate(dirs)]
    if len(set(dirs)) < len(dirs):  # a numbered one met another's name: number them all
        dirs = [f"{i + 1:02d}-{d}" for i, d in enumerate(dirs)]
    return dirs


def label_of(s: dict) -> str:
    """A summary's row label in the tables and the overlay: ``compare`` sets ``label`` (its
    folder's name) on missions of the same name, so that their rows can be told apart."""
    return s.get("label") or s["mission"]


def _cell(x, fmt: str) -> str:
    return "–" if x is None else format(x, fmt)


def comparison_markdown(summaries: list[dict], overlay: Path | None = None) -> str:
    lines = ["# Comparison", ""]
    lines += ["## Table 1: total pollutant P = ∫ρ", ""]
    lines += ["| mission | algorithm | P_max | t_max | P_final | paper P_max | paper t_max | paper P_final |",
              "|---|---|---|---|---|---|---|---|"]
    for s in summaries:
        ref = PAPER_TABLE1.get(s["mission"].removesuffix("-calibrated"))
        refs = [f"{x:.4f}" for x in ref] if ref else ["–"] * 3
        lines.append(
            f"| {label_of(s)} | {s['algorithm']} | {s['P_max']:.4f} | {s['t_max']:.4f} | {s['P_final']:.4f} | "
            + " | ".join(refs) + " |"
        )
    # the columns: every vehicle of any of the missions, by id (a mission without one shows "–");
    # a larger swarm gets its spread instead, a column each for so many UAVs would not be read
    vids = sorted({int(v) for s in summaries for v in vehicle_ids_of(s)})
    per_uav = len(vids) <= PER_UAV_COLUMNS_MAX
    n = len(vids)
    lines += ["", "## Table 2: total neutralizer sprayed per UAV", ""]
    head = " | ".join(f"S{v}" for v in vids) if per_uav else "UAVs | S min | S median | S max (vehicle)"
    width = n if per_uav else 4
    lines += [f"| mission | {head} | ΣS | wasted | spray CV | paper |", "|---|" + "---|" * (width + 4)]
    for s in summaries:
        sp = dict(zip(vehicle_ids_of(s), s["spray_total"]))
        ref = PAPER_TABLE2.get(s["mission"].removesuffix("-calibrated"))
        refs = " / ".join(f"{x:.2f}" for x in ref) if ref else "–"
        if per_uav:
            cells = " | ".join(_cell(sp.get(v), ".2f") for v in vids)
        else:
            top = max(sp, key=sp.get)
            cells = (f"{len(sp)} | {min(sp.values()):.2f} | {statistics.median(sp.values()):.2f} | "
                     f"{sp[top]:.2f} (#{top})")
        lines.append(f"| {label_of(s)} | {cells} | {s['spray_sum']:.2f} | {sum(s['spray_wasted']):.3f} | "
                     f"{s['spray_balance_cv']:.3f} | {refs} |")
    lines += ["", "ΣS + P_final ≈ 20 when all the source has been released and one unit of spray",
              "neutralizes one unit of pollutant; `wasted` is spray that found no pollutant (overdose).",
              "`spray CV` is the coefficient of variation of S_i (lower is more balanced). A dash: the",
              "mission has no such UAV, or (below) it never got there."
              + ("" if per_uav else f" Above {PER_UAV_COLUMNS_MAX} UAVs the tables give the spread; "
                 "each mission's summary.json has every UAV's number."), ""]
    for title, key in (("Arrival in the affected area (s)", "arrival_time_s"),
                       ("Time to come near the source (s; within `source_approach_m`, paper Fig 9)",
                        "source_approach_time_s")):
        if per_uav:
            lines += [f"## {title}", "", "| mission | " + " | ".join(f"UAV {v}" for v in vids) + " |",
                      "|---|" + "---|" * n]
        else:
            lines += [f"## {title}", "", "| mission | UAVs there | first | median | last |", "|---|---|---|---|---|"]
        for s in summaries:
            times = {int(v): t for v, t in s.get(key, {}).items()}
            if per_uav:
                lines.append(f"| {label_of(s)} | " + " | ".join(_cell(times.get(v), ".1f") for v in vids) + " |")
                continue
            got = sorted(t for t in times.values() if t is not None)
            spread = [_cell(got[0], ".1f"), _cell(statistics.median(got), ".1f"), _cell(got[-1], ".1f")] if got \
                else ["–"] * 3
            lines.append(f"| {label_of(s)} | {len(got)} of {len(times)} | " + " | ".join(spread) + " |")
        lines.append("")
    lines.pop()
    lines += ["", "## Mass balance", "", "| mission | max relative ledger error |", "|---|---|"]
    for s in summaries:
        lines.append(f"| {label_of(s)} | {s['mass_balance_error']:.2e} |")
    if overlay is not None:
        lines += ["", f"![P(t) overlay]({overlay.name})", ""]
    return "\n".join(lines) + "\n"
