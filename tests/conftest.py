import os
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import settings

os.environ.setdefault("MAVLINK20", "1")

# Property tests: `make test` (and so CI) draws the same examples on every run, so a commit's
# result does not depend on the run; `make explore` (HYPOTHESIS_PROFILE=explore) draws fresh
# random ones on each run (1000 for a test that names no count) to look for cases the fixed draw
# misses. A case it finds is kept with `@example` in the test.
settings.register_profile("default", derandomize=True, print_blob=True)
settings.register_profile("explore", derandomize=False, print_blob=True, max_examples=1000)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))

# The SITL tests fly real autopilot binaries and must run in a loopback-only network namespace:
# `make sitl-test` runs them, `make test` does not collect them.
collect_ignore = [] if os.environ.get("SPRAYSWARM_SITL") else ["sitl"]

CHROMIUM = "/usr/bin/chromium"
"""Debian's chromium (``apt-get install chromium``; ``.ci/run`` installs it): Playwright drives
it, and downloads no browser of its own."""
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


@pytest.fixture
def page():
    """A page of a fresh headless chromium profile (1500 × 820). ``page.js_errors`` collects
    the page's uncaught errors. Skips when chromium or Playwright is not installed."""
    if not Path(CHROMIUM).exists():
        pytest.skip(f"{CHROMIUM} not installed (apt-get install -y chromium)")
    sync_api = pytest.importorskip("playwright.sync_api", reason="pip install 'playwright>=1.40,<2'")
    with tempfile.TemporaryDirectory(prefix="sw-chromium-") as profile, sync_api.sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(profile, executable_path=CHROMIUM, args=CHROMIUM_ARGS,
                                                   headless=True, viewport={"width": 1500, "height": 820})
        try:
            pg = ctx.new_page()
            errors = []
            pg.on("pageerror", lambda e: errors.append(str(e)))
            pg.js_errors = errors
            yield pg
        finally:
            ctx.close()


@pytest.fixture
def rng():
    """A seeded generator: every random test is repeatable."""
    return np.random.default_rng(12345)


@pytest.fixture
def strict_numpy():
    old = np.seterr(all="raise")
    yield
    np.seterr(**old)


@pytest.fixture
def netns():
    """A :class:`tests.netns.Net` (namespaces, veth links, processes inside them), removed at
    the end even when the test fails; skipped, with the reason, where namespaces cannot be made."""
    from tests.netns import Net, unavailable

    reason = unavailable()
    if reason:
        pytest.skip(reason)
    net = Net()
    try:
        yield net
    finally:
        net.close()
