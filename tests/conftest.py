import os

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

# The SITL tests fly real autopilot binaries and must run in a loopback-only network namespace:
# `make sitl-test` runs them, `make test` does not collect them.
collect_ignore = [] if os.environ.get("SPRAYSWARM_SITL") else ["sitl"]


@pytest.fixture
def rng():
    """A seeded generator: every random test is repeatable."""
    return np.random.default_rng(12345)


@pytest.fixture
def strict_numpy():
    old = np.seterr(all="raise")
    yield
    np.seterr(**old)
