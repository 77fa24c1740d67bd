"""The packages' layering (docs/architecture.md, "Dependencies between the packages"):
``sprayswarm`` depends on none of ours, ``onboard`` and ``sim_bridge`` only on ``sprayswarm``,
and the vehicle side needs none of the ground station's extras.

Each package is imported, every module of it, in a fresh interpreter with the others
blocked, and then does real work (``tests/layering_probe.py``)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
PROBE = REPO / "tests" / "layering_probe.py"
CONFIG = REPO / "config" / "paper" / "consensus.toml"


def probe(package: str, config: Path = CONFIG, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(PROBE), package, str(config)], capture_output=True, text=True,
                          timeout=120, cwd=cwd)


@pytest.mark.parametrize("package", ["sprayswarm", "onboard", "sim_bridge", "ground_station"])
def test_each_package_imports_and_works_with_the_others_blocked(package, tmp_path):
    r = probe(package, cwd=tmp_path)  # not the repo, so only the installed packages are found
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.startswith(f"ok {package}:"), r.stdout


def test_the_blocker_catches_an_import_across_layers(tmp_path):
    """The negative control: the plume server needs the controllers, so ground_station's
    ``simulate`` cannot import with ``onboard`` blocked, and the probe's finder says so."""
    code = (f"import sys; sys.path.insert(0, {str(PROBE.parent)!r}); import layering_probe as p; "
            "b = p.Blocker({'onboard'}); sys.meta_path.insert(0, b)\n"
            "try:\n    import ground_station.simulate\nexcept ImportError as e:\n    print('refused', b.attempts)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("refused ['onboard"), r.stdout
