"""Argument types shared by the ground station's sub-commands."""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["out_path", "port_number"]


def out_path(text: str) -> Path:
    """An output path (``--out``, ``--configs-out``): not empty. ``Path("")`` is the current
    directory, so an unset shell variable (``--out "$DIR"``) used to write a run, or a key
    bundle with its private keys, into wherever the command was started."""
    if not text.strip():
        raise argparse.ArgumentTypeError("expected a path, got an empty string")
    return Path(text)


def port_number(text: str) -> int:
    """A TCP port, 0 (any free one) to 65535 (``run --dashboard-port 70000`` was a traceback
    after the whole start-up)."""
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number 0..65535, got {text!r}") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port number 0..65535, got {port}")
    return port
