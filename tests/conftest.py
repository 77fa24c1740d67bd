import os

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")


@pytest.fixture
def rng():
    """A seeded generator: every random test is repeatable."""
    return np.random.default_rng(12345)


@pytest.fixture
def strict_numpy():
    old = np.seterr(all="raise")
    yield
    np.seterr(**old)
