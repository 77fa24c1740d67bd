"""``fidelity.md`` for ``make demo``: the paper, ``config/paper`` and the committed
``config/paper_calibrated`` side by side, and the paper's four claims under each set."""

from __future__ import annotations

import json
from pathlib import Path

from sprayswarm.config import load_mission
from sprayswarm.numerics import mismatch, numeric_platform, numerics_line, reproduce_env

from . import paper_targets as pt
from .calibrate import CALIBRATED_DIR, REPO, pct

__all__ = ["write_fidelity"]


def write_fidelity(out: Path, scales_dir: Path, calibrated_dir: Path) -> Path:
    """``fidelity.md``: the paper, the scales-chosen configs and the calibrated ones, side by side,
    with the held-out rows marked, and the four claims under each parameter set."""
    rows = pt.paper_rows()
    meta_p = CALIBRATED_DIR / "calibration.json"
    held, meta = set(), {}
    if meta_p.exists():
        meta = json.loads(meta_p.read_text())
        held = {pt.row_key(load_mission(REPO / c).name) for c in meta.get("held_out", [])}  # paths from the repo

    def summaries(d: Path) -> dict[str, dict]:
        out = {}
        for p in sorted(Path(d).glob("*/summary.json")):
            s = json.loads(p.read_text())
            out[pt.row_key(s["mission"])] = s
        return out

    a, b = summaries(scales_dir), summaries(calibrated_dir)
    L = ["# The paper, the scales-chosen parameters and the calibrated ones", "",
         "Each cell: value (relative error against the paper). `config/paper/` runs to 10 s with the "
         "parameters chosen from scales; `config/paper_calibrated/` runs to the final time the tables imply, "
         "with the parameters fitted to the rows marked *fit* (README 'Paper fidelity').", "",
         "| row | number | paper | config/paper | config/paper_calibrated |", "|---|---|---|---|---|"]
    fields = ["P_max", "t_max", "P_final", "S1", "S2", "S3", "S4"]
    for k, r in rows.items():
        role = "held out" if k in held else "fit"
        tgt = pt.target_values(r, fields)
        for f in fields:
            cells = []
            for src in (a, b):
                if k in src:
                    v = pt.model_values(src[k], [f])[f]
                    cells.append(f"{v:.3f} ({pct((v - tgt[f]) / abs(tgt[f]))})")
                else:
                    cells.append("–")
            L.append(f"| {k} ({role}) | {f} | {tgt[f]:.4g} | " + " | ".join(cells) + " |")
    L += ["", "## Spray per unit of pollutant before the peak", "",
          "The constant ratio c (1/s) of a swarm spraying c·P from the start that would peak at the row's t_max, "
          "and the one that would peak at its P_max (README 'Paper fidelity', constraint 12). The two agree "
          "when the swarm sprayed in proportion to the pollutant up to its peak.", "",
          "| row | paper | config/paper | config/paper_calibrated |", "|---|---|---|---|"]
    for k, r in rows.items():
        cells = [f"{pt.ratio_from_t_max(r.t_max):.2f} / {pt.ratio_from_P_max(r.P_max):.2f}"]
        cells += [f"{pt.ratio_from_t_max(src[k]['t_max']):.2f} / {pt.ratio_from_P_max(src[k]['P_max']):.2f}"
                  if k in src else "–" for src in (a, b)]
        L.append(f"| {k} | " + " | ".join(cells) + " |")
    if meta.get("numerics"):
        L += ["", "## Numerics", "", _numerics_note(meta["numerics"])]
    for title, src in (("config/paper", a), ("config/paper_calibrated", b)):
        L += ["", f"## The paper's claims under {title}", "", "| claim | holds? | evidence |", "|---|---|---|"]
        for cl in pt.claims(src):
            v = "not tested" if cl["holds"] is None else ("yes" if cl["holds"] else "no")
            L.append(f"| {cl['claim']} | {v} | {cl['evidence']} |")
    p = Path(out) / "fidelity.md"
    p.write_text("\n".join(L) + "\n")
    return p


def _numerics_note(record: dict) -> str:
    """Whether these runs took the calibration's numpy and BLAS code paths, and if not, how to."""
    here = numeric_platform()
    env, why = reproduce_env(record, here), mismatch(record, here)
    if not env and not why:
        return f"These runs took the calibration's numerics, so they repeat its report bit for bit. {numerics_line(here)}"
    how = (f"A process started with {' '.join(f'{k}={v!r}' for k, v in env.items())} takes its code paths "
           "and repeats its numbers bit for bit." if not why else f"This machine cannot take its code paths: {why}.")
    return (f"These runs did not take the calibration's numerics, so their numbers may differ from calibration.md "
            f"in the last digits (README 'Paper fidelity', *Results*). "
            f"Here: {numerics_line(here)} The calibration: {numerics_line(record)} {how}")
