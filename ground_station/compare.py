"""``compare``: run several missions and tabulate them like the paper's Tables 1 and 2."""

from __future__ import annotations

from pathlib import Path

__all__ = ["PAPER_TABLE1", "PAPER_TABLE2", "comparison_markdown"]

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


def _ids(s: dict) -> list[int]:
    """A summary's vehicle ids, in its order (older summaries without them: 1, 2, …)."""
    return [int(v) for v in s.get("vehicle_ids") or range(1, len(s["spray_total"]) + 1)]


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
            f"| {s['mission']} | {s['algorithm']} | {s['P_max']:.4f} | {s['t_max']:.4f} | {s['P_final']:.4f} | "
            + " | ".join(refs) + " |"
        )
    # the columns: every vehicle of any of the missions, by id (a mission without one shows "–")
    vids = sorted({int(v) for s in summaries for v in _ids(s)})
    n = len(vids)
    lines += ["", "## Table 2: total neutralizer sprayed per UAV", ""]
    head = " | ".join(f"S{v}" for v in vids)
    lines += [f"| mission | {head} | ΣS | wasted | spray CV | paper |", "|---|" + "---|" * (n + 4)]
    for s in summaries:
        sp = dict(zip(_ids(s), s["spray_total"]))
        ref = PAPER_TABLE2.get(s["mission"].removesuffix("-calibrated"))
        refs = " / ".join(f"{x:.2f}" for x in ref) if ref else "–"
        lines.append(
            f"| {s['mission']} | " + " | ".join(_cell(sp.get(v), ".2f") for v in vids)
            + f" | {s['spray_sum']:.2f} | {sum(s['spray_wasted']):.3f} | {s['spray_balance_cv']:.3f} | {refs} |"
        )
    lines += ["", "ΣS + P_final ≈ 20 when all the source has been released and one unit of spray",
              "neutralizes one unit of pollutant; `wasted` is spray that found no pollutant (overdose).",
              "`spray CV` is the coefficient of variation of S_i (lower is more balanced). A dash: the",
              "mission has no such UAV, or (below) it never got there.", ""]
    for title, key in (("Arrival in the affected area (s)", "arrival_time_s"),
                       ("Time to come near the source (s; within `source_approach_m`, paper Fig 9)",
                        "source_approach_time_s")):
        lines += [f"## {title}", "", "| mission | " + " | ".join(f"UAV {v}" for v in vids) + " |", "|---|" + "---|" * n]
        for s in summaries:
            times = {int(v): t for v, t in s.get(key, {}).items()}
            lines.append(f"| {s['mission']} | " + " | ".join(_cell(times.get(v), ".1f") for v in vids) + " |")
        lines.append("")
    lines.pop()
    lines += ["", "## Mass balance", "", "| mission | max relative ledger error |", "|---|---|"]
    for s in summaries:
        lines.append(f"| {s['mission']} | {s['mass_balance_error']:.2e} |")
    if overlay is not None:
        lines += ["", f"![P(t) overlay]({overlay.name})", ""]
    return "\n".join(lines) + "\n"
