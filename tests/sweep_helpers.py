"""Small missions and table comparison for the sweep and calibration tests."""

from __future__ import annotations

import math
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def tiny_config(tmp_path: Path, name: str = "cvt", duration_s: float = 1.5, grid: int = 24, algorithm: str = "cvt") -> Path:
    """A paper case cut down to a small PDE grid and a short mission (a few hundredths of a second each)."""
    base = REPO / "config/paper" / f"{name}.toml"
    p = tmp_path / f"tiny_{name}.toml"
    p.write_text(f'extends = "{base}"\n[plume]\ngrid_nx = {grid}\ngrid_ny = {grid}\nsubsteps = 2\n'
                 f'[run]\nduration_s = {duration_s}\n[control]\nalgorithm = "{algorithm}"\n')
    return p


def same_rows(a: list[dict], b: list[dict]) -> bool:
    """Equal tables: same columns, same values (NaN equals NaN)."""
    if len(a) != len(b):
        return False
    for ra, rb in zip(a, b):
        if set(ra) != set(rb):
            return False
        for k in ra:
            x, y = ra[k], rb[k]
            if isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y):
                continue
            if x != y:
                return False
    return True
