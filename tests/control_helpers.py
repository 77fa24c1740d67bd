"""Shared by the controller tests: strict floating point and the paper's sensor mesh."""

import numpy as np
import pytest


@pytest.fixture(autouse=True)
def _strict_fp():
    """Overflow, division by zero and invalid operations raise (underflow is harmless here)."""
    with np.errstate(all="raise", under="ignore"):
        yield


def paper_sensors(m: int = 29) -> np.ndarray:
    """The paper's m x m sensors evenly spaced in (0, 1)², at k/(m+1)."""
    g = np.arange(1, m + 1) / (m + 1)
    x, y = np.meshgrid(g, g)
    return np.column_stack([x.ravel(), y.ravel()])
