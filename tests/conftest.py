import os
import socket
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

REPO = Path(__file__).resolve().parent.parent
PY = sys.executable


@pytest.fixture
def rng():
    """A seeded generator: every random test is repeatable."""
    return np.random.default_rng(12345)


@pytest.fixture
def strict_numpy():
    old = np.seterr(all="raise")
    yield
    np.seterr(**old)


def free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
