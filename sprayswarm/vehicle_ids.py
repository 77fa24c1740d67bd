"""Vehicle id lists on command lines: ``1-16``, ``1,3,5-8``."""

from __future__ import annotations

import re

__all__ = ["MAX_VEHICLE_ID", "parse_ids", "format_ids"]

MAX_VEHICLE_ID = 50000
"""The largest vehicle id a mission may have (``vehicles.id``)."""


def parse_ids(text: str) -> list[int]:
    """``"1-4,7"`` → ``[1, 2, 3, 4, 7]`` (sorted); ``ValueError`` naming the bad part
    otherwise, an id above :data:`MAX_VEHICLE_ID` included (``1-99999999999`` was expanded, for
    seconds and gigabytes, before anything checked it), and an id listed twice (``1,1``,
    ``1-4,3``: a typo for another id, more likely than a wish to name one twice)."""
    out: set[int] = set()
    for part in (p.strip() for p in str(text).split(",")):
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
        if not m or (m.group(2) is not None and int(m.group(2)) < int(m.group(1))):
            raise ValueError(f"vehicle ids: expected a list like 1-16 or 1,3,5-8, got {text!r} (bad part {part!r})")
        lo, hi = int(m.group(1)), int(m.group(2) or m.group(1))
        if hi > MAX_VEHICLE_ID:
            raise ValueError(f"vehicle ids: expected ids up to {MAX_VEHICLE_ID}, got {text!r} (bad part {part!r})")
        twice = out.intersection(range(lo, hi + 1))
        if twice:
            raise ValueError(f"vehicle ids: vehicle {min(twice)} is listed twice in {text!r} (part {part!r})")
        out.update(range(lo, hi + 1))
    return sorted(out)


def format_ids(ids) -> str:
    """The inverse of :func:`parse_ids`: ``[1, 2, 3, 7]`` → ``"1-3,7"``."""
    ids = sorted(ids)
    runs: list[list[int]] = []
    for v in ids:
        if runs and v == runs[-1][1] + 1:
            runs[-1][1] = v
        else:
            runs.append([v, v])
    return ",".join(str(a) if a == b else f"{a}-{b}" for a, b in runs)
