"""What the paper's own numbers pin down, as pure functions of Tables 1 and 2.

The Section 5 source releases ``20·e^{−t}`` (``SOURCE_TOTAL·e^{−SOURCE_DECAY·t}``). With 1:1
neutralisation the pollutant ledger is ``P(t) = 20(1 − e^{−t}) − N(t)``, where ``N`` is what the
spray removed and ``N = ΣS − W`` with ``W ≥ 0`` the spray that found no pollutant. Each function
below reads one consequence of that ledger off a table row; README "What the paper's numbers pin
down" derives each one. Table 2 gives S_i to two decimals, so ΣS is known to ±0.02; Table 1 gives
four decimals.

Also here: the fit targets of a row (``target_values``), and the four claims of the paper as
verdicts on a set of run summaries (``claims``). Nothing here runs a simulation.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from .compare import PAPER_TABLE1, PAPER_TABLE2

__all__ = [
    "SOURCE_TOTAL", "SOURCE_DECAY", "S_ROUNDING", "PaperRow", "paper_rows", "row_key",
    "final_time_bounds", "implied_final_time", "neutralized_by_peak", "spray_rate_at_peak",
    "ratio_peak", "ratio_from_t_max", "ratio_from_P_max",
    "FIT_FIELDS", "expand_fields", "target_values", "model_values", "load_targets",
    "constraints_markdown", "claims", "CLAIMS",
]

SOURCE_TOTAL = 20.0  # ∫ f_d dt over all time: 20·e^{−t}
SOURCE_DECAY = 1.0  # 1/s
S_ROUNDING = 0.005  # Table 2 prints S_i to two decimals
CALIBRATED_SUFFIX = "-calibrated"


@dataclass(frozen=True)
class PaperRow:
    """One row of Tables 1 and 2."""

    name: str
    P_max: float
    t_max: float
    P_final: float
    S: tuple[float, ...]

    @property
    def S_sum(self) -> float:
        return float(sum(self.S))

    @property
    def residual(self) -> float:
        """``20 − ΣS − P_final``: the source mass not yet released at the end, plus the waste."""
        return SOURCE_TOTAL - self.S_sum - self.P_final


def paper_rows() -> dict[str, PaperRow]:
    """The paper's four rows, keyed by the mission names of ``config/paper/*.toml``."""
    return {k: PaperRow(k, *PAPER_TABLE1[k], tuple(PAPER_TABLE2[k])) for k in PAPER_TABLE1}


def row_key(mission_name: str) -> str:
    """The paper row a mission stands for: ``paper-cvt-calibrated`` is the row ``paper-cvt``."""
    return mission_name.removesuffix(CALIBRATED_SUFFIX)


def released_after(t_s: float) -> float:
    """Source mass still to come after ``t_s``: ``20·e^{−t}``."""
    return SOURCE_TOTAL * math.exp(-SOURCE_DECAY * t_s)


def final_time_bounds(row: PaperRow, waste: float = 0.0) -> tuple[float, float, float]:
    """``(T, T_lo, T_hi)`` from ``20·e^{−T} = 20 − ΣS − P_final + W``.

    ``20 − P_final − N = 20·e^{−T}`` with ``N = ΣS − W``, so ``20·e^{−T} = residual + W``. The
    interval comes from ΣS's rounding (four values, ±0.005 each). A larger waste means an
    earlier end, so with ``waste = 0`` the upper bound holds for any waste ≥ 0."""
    d = S_ROUNDING * len(row.S)

    def t_of(r: float) -> float:
        return math.inf if r <= 0 else math.log(SOURCE_TOTAL / r) / SOURCE_DECAY

    r = row.residual + waste
    return t_of(r), t_of(r + d), t_of(r - d)


def implied_final_time(rows: dict[str, PaperRow] | None = None, period_s: float = 0.1) -> dict:
    """The final time every row allows (no waste): the intersection of the rows' intervals,
    and its centre rounded to a whole number of control periods."""
    rows = rows or paper_rows()
    b = {k: final_time_bounds(r) for k, r in rows.items()}
    lo = max(v[1] for v in b.values())
    hi = min(v[2] for v in b.values())
    mid = 0.5 * (lo + hi)
    return {"per_row": b, "lo": lo, "hi": hi, "T_s": round(mid / period_s) * period_s}


def neutralized_by_peak(row: PaperRow) -> float:
    """``N(t_max) = 20(1 − e^{−t_max}) − P_max``: removed before the peak (a lower bound on
    what had been sprayed by then)."""
    return SOURCE_TOTAL - released_after(row.t_max) - row.P_max


def spray_rate_at_peak(row: PaperRow) -> float:
    """``dP/dt = 0`` at the peak: the swarm's spray rate equals the release rate ``20·e^{−t_max}``
    there (if none of it is wasted at that moment)."""
    return SOURCE_DECAY * released_after(row.t_max)


def ratio_peak(c: float) -> tuple[float, float]:
    """``(t_max, P_max)`` of a swarm that removes ``c·P`` per second from the start.

    ``dP/dt = 20λe^{−λt} − cP`` gives ``P = 20λ (e^{−λt} − e^{−ct}) / (c − λ)``, which peaks where
    ``c·P = 20λe^{−λt}`` (the release rate, constraint 4): at ``t* = ln(c/λ) / (c − λ)`` (``1/λ`` at
    ``c = λ``), with ``P_max = 20λ e^{−λt*} / c``."""
    if not (c > 0 and math.isfinite(c)):
        raise ValueError(f"spray ratio: expected a finite c > 0 (1/s), got {c!r}")
    lam = SOURCE_DECAY
    t = 1.0 / lam if abs(c - lam) <= 1e-12 * lam else math.log(c / lam) / (c - lam)
    return t, SOURCE_TOTAL * lam * math.exp(-lam * t) / c


def _solve_ratio(f, target: float) -> float:
    """The c in [1e-6, 1e3] /s with ``f(c) = target`` (``f`` decreasing in c); NaN outside its range."""
    from scipy.optimize import brentq

    lo, hi = 1e-6, 1e3
    if not (f(hi) < target < f(lo)):
        return math.nan
    return math.exp(brentq(lambda u: f(math.exp(u)) - target, math.log(lo), math.log(hi), xtol=1e-12))


def ratio_from_t_max(t_max: float) -> float:
    """The constant spray ratio c (1/s) whose peak comes at ``t_max`` (:func:`ratio_peak`)."""
    return _solve_ratio(lambda c: ratio_peak(c)[0], t_max)


def ratio_from_P_max(P_max: float) -> float:
    """The constant spray ratio c (1/s) whose peak is ``P_max`` (:func:`ratio_peak`). A swarm that
    sprayed in proportion to the pollutant throughout gives the same c from both numbers."""
    return _solve_ratio(lambda c: ratio_peak(c)[1], P_max)


# -- fit targets --------------------------------------------------------------------------
FIT_FIELDS = ("P_final", "P_max", "t_max", "S")


def expand_fields(fields: list[str], n_uav: int = 4) -> list[str]:
    """``["P_max", "S"]`` → ``["P_max", "S1", .., "S4"]``; raises ValueError on an unknown one."""
    out = []
    for f in fields:
        f = f.strip()
        if f == "S":
            out += [f"S{i + 1}" for i in range(n_uav)]
        elif f in FIT_FIELDS or (f.startswith("S") and f[1:].isdigit() and 1 <= int(f[1:]) <= n_uav):
            out.append(f)
        else:
            raise ValueError(f"--fit: unknown field {f!r}; expected some of {', '.join(FIT_FIELDS)} (or S1..S{n_uav})")
    return out


def target_values(row: PaperRow, fields: list[str]) -> dict[str, float]:
    vals = {"P_max": row.P_max, "t_max": row.t_max, "P_final": row.P_final}
    vals.update({f"S{i + 1}": s for i, s in enumerate(row.S)})
    return {f: float(vals[f]) for f in fields}


def model_values(summary: dict, fields: list[str]) -> dict[str, float]:
    """The same numbers from a run summary (``sim``'s ``summary.json``, or a sweep row)."""
    vals = {k: summary[k] for k in ("P_max", "t_max", "P_final")}
    spray = summary.get("spray_total")
    if spray is None:  # a flat sweep row
        spray = [summary[f"S{i + 1}"] for i in range(sum(1 for k in summary if k[:1] == "S" and k[1:].isdigit()))]
    vals.update({f"S{i + 1}": s for i, s in enumerate(spray)})
    return {f: float(vals[f]) for f in fields}


def load_targets(target: str) -> dict[str, PaperRow]:
    """``"paper"``: the paper's rows; otherwise a JSON file ``{mission: {P_max, t_max, P_final,
    S: [..]}}`` (for instance numbers made by ``sim`` itself). Raises ValueError, one line."""
    if target == "paper":
        return paper_rows()
    p = Path(target)
    try:
        data = json.loads(p.read_text())
    except FileNotFoundError:
        raise ValueError(f"--target {target}: file not found (expected 'paper' or a JSON file)") from None
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"--target {target}: cannot read JSON: {e}") from None
    rows = {}
    if not isinstance(data, dict):
        raise ValueError(f"{p}: expected an object {{mission: {{P_max, t_max, P_final, S}}}}")
    for name, r in data.items():
        try:
            rows[name] = PaperRow(name, float(r["P_max"]), float(r["t_max"]), float(r["P_final"]),
                                  tuple(float(x) for x in r["S"]))
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{p}: {name}: expected numbers P_max, t_max, P_final and a list S ({e})") from None
    return rows


# -- the derived constraints, for calibrate's report (calibration.md) -----------------------
def constraints_markdown(rows: dict[str, PaperRow] | None = None) -> str:
    rows = rows or paper_rows()
    ft = implied_final_time(rows)
    lines = ["| row | ΣS | 20 − ΣS − P_final | T (no waste) | N(t_max) removed before the peak | "
             "swarm spray rate at the peak | constant spray ratio c from t_max / from P_max |", "|---|---|---|---|---|---|---|"]
    for k, r in rows.items():
        t, lo, hi = ft["per_row"][k]
        lines.append(f"| {k} | {r.S_sum:.2f} | {r.residual:.4f} | {t:.2f} s ({lo:.2f}–{hi:.2f}) | "
                     f"{neutralized_by_peak(r):.2f} | {spray_rate_at_peak(r):.2f} /s | "
                     f"{ratio_from_t_max(r.t_max):.3f} / {ratio_from_P_max(r.P_max):.3f} /s |")
    lines += ["", f"Every row allows T in [{ft['lo']:.2f}, {ft['hi']:.2f}] s; the calibration uses "
              f"T = {ft['T_s']:.1f} s (a whole number of 0.1 s periods)."]
    return "\n".join(lines) + "\n"


# -- the paper's four claims ------------------------------------------------------------------
CLAIMS = (
    "consensus lowers P_final",
    "under a spray limit, consensus leaves much less pollutant than CVT (at least 20 % less)",
    "consensus balances spraying better across UAVs (lower CV of S_i, both pairs)",
    "UAVs far from the source (#1, #2, #4) come near it sooner with consensus (both pairs)",
)
MUCH_LESS = 0.20  # "much less": the paper's own gap is 37 %


def _approach(summary: dict) -> list[float]:
    """Each UAV's time to come near the source (inf: never), from a summary or a flat sweep row."""
    if "source_approach_time_s" in summary:
        arr = list(summary["source_approach_time_s"].values())
    else:
        arr = [summary[k] for k in summary if k.startswith("source_approach_") and k[16:].isdigit()]
    return [math.inf if a is None or (isinstance(a, float) and math.isnan(a)) else float(a) for a in arr]


def claims(by_row: dict[str, dict]) -> list[dict]:
    """Verdicts on the four claims from the summaries of the four rows (keyed by paper row).
    A claim whose rows are missing is reported as not tested."""
    need = ("paper-cvt", "paper-consensus", "paper-cvt-spray-limit", "paper-consensus-spray-limit")
    if any(k not in by_row for k in need):
        return [{"claim": c, "holds": None, "evidence": "not all four rows were run"} for c in CLAIMS]
    cvt, con, cvl, col = (by_row[k] for k in need)
    out = []
    out.append({"claim": CLAIMS[0], "holds": con["P_final"] < cvt["P_final"],
                "evidence": f"P_final consensus {con['P_final']:.3f} vs CVT {cvt['P_final']:.3f}"})
    drop = 1.0 - col["P_final"] / cvl["P_final"] if cvl["P_final"] > 0 else float("nan")
    out.append({"claim": CLAIMS[1], "holds": bool(drop >= MUCH_LESS),
                "evidence": f"limited P_final consensus {col['P_final']:.3f} vs CVT {cvl['P_final']:.3f} "
                            f"({100 * drop:.0f} % less; the paper: 37 %)"})
    out.append({"claim": CLAIMS[2],
                "holds": con["spray_balance_cv"] < cvt["spray_balance_cv"] and col["spray_balance_cv"] < cvl["spray_balance_cv"],
                "evidence": f"CV of S_i: {cvt['spray_balance_cv']:.2f} → {con['spray_balance_cv']:.2f} unlimited, "
                            f"{cvl['spray_balance_cv']:.2f} → {col['spray_balance_cv']:.2f} limited"})
    far = [0, 1, 3]
    ok, ev = True, []
    for a, b, label in ((cvt, con, "unlimited"), (cvl, col, "limited")):
        ta, tb = _approach(a), _approach(b)
        if len(ta) < 4 or len(tb) < 4:
            ok = False
            ev.append(f"{label}: no approach times")
            continue
        ok &= all(tb[j] < ta[j] for j in far)
        fmt = lambda v: "never" if math.isinf(v) else f"{v:.1f}"  # noqa: E731
        ev.append(f"{label}: CVT {'/'.join(fmt(ta[j]) for j in far)} s, consensus {'/'.join(fmt(tb[j]) for j in far)} s")
    out.append({"claim": CLAIMS[3], "holds": bool(ok), "evidence": "; ".join(ev)})
    return out
