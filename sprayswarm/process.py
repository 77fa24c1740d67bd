"""Process exit for entry points that ran Zenoh or MAVSDK.

Their native threads may still try to call into Python while the interpreter
finalizes, which aborts the process ("FATAL: exception not rethrown") after all
the real work is done and every session has been closed. Entry points therefore
flush and leave with ``os._exit`` once they have closed everything themselves.
"""

from __future__ import annotations

import logging
import os
import sys

__all__ = ["hard_exit"]


def hard_exit(code: int) -> None:
    """Flush logs and standard streams, then exit with ``code`` without finalization."""
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:  # noqa: BLE001 - a closed pipe must not change the exit code
            pass
    os._exit(code)
