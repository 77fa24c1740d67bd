"""``pip install sprayswarm`` (no extras) is enough for a vehicle: in a fresh venv holding only
the project and its base dependencies, every module of ``sprayswarm``, ``onboard`` and
``sim_bridge`` imports, and ``python -m sim_bridge`` plus ``python -m onboard`` fly an agent's
start against a mock: it connects, passes its pre-flight checks, takes off and reports
``Ready(stage="airborne")`` over Zenoh.

The wheels come from a wheelhouse beside the test venv (``<sys.prefix>/wheelhouse``), filled
once with ``pip download`` (from PyPI, or pip's cache); after that the test installs with
``--no-index`` and needs no network. It takes about a minute on 2 cores, most of it
installing numpy, scipy, Zenoh and MAVSDK into the fresh venv."""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import threading
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
PROBE = REPO / "tests" / "layering_probe.py"
BUILD_REQUIRES = ("setuptools>=77", "wheel")
GROUND_ONLY = ("matplotlib", "tqdm", "cryptography", "tomli_w", "jinja2", "markdown_it")

pytestmark = [pytest.mark.lean, pytest.mark.timeout(600)]


def base_requirements() -> list[str]:
    return list(tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"])


def pip(python: Path | str, *args: str, timeout: float = 480) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
    r = subprocess.run([str(python), "-m", "pip", "--disable-pip-version-check", "--quiet", *args],
                       capture_output=True, text=True, timeout=timeout, env=env)
    assert r.returncode == 0, f"pip {' '.join(args[:3])}...: {r.stderr[-2000:]}"


def wheelhouse() -> Path:
    """The base requirements' wheels and the build backend, downloaded once per requirement list."""
    reqs = base_requirements() + list(BUILD_REQUIRES)
    house = Path(sys.prefix) / "wheelhouse"
    stamp = house / f".complete-{hashlib.sha256(chr(10).join(reqs).encode()).hexdigest()[:16]}"
    if not stamp.exists():
        house.mkdir(exist_ok=True)
        pip(sys.executable, "download", "--only-binary=:all:", "--dest", str(house), *reqs)
        stamp.touch()
    return house


def copy_project(dst: Path) -> Path:
    """The project's sources only (no .venv, out/, caches), so the build writes nothing into the repo."""
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info", "build")
    for name in ("sprayswarm", "onboard", "sim_bridge", "ground_station", "benchmarks"):
        shutil.copytree(REPO / name, dst / name, ignore=ignore)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, dst / name)
    return dst


@pytest.fixture(scope="module")
def lean_python(tmp_path_factory) -> Path:
    base = tmp_path_factory.mktemp("lean")
    house = wheelhouse()
    venv = base / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    offline = ("--no-index", "--find-links", str(house), "--no-compile")
    pip(py, "install", *offline, *base_requirements())
    pip(py, "install", *offline, "--no-deps", str(copy_project(base / "src")))
    return py


def run_in(py: Path, *args: str, cwd: Path, timeout: float = 120) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
    return subprocess.run([str(py), *args], capture_output=True, text=True, timeout=timeout, cwd=cwd, env=env)


def test_lean_venv_has_no_ground_extras_and_every_vehicle_module_imports(lean_python, tmp_path):
    r = run_in(lean_python, "-c", "import importlib.util as u, sys; "
               f"print([m for m in {GROUND_ONLY!r} if u.find_spec(m)])", cwd=tmp_path)
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stdout + r.stderr
    config = REPO / "config" / "paper" / "consensus.toml"
    for package in ("sprayswarm", "onboard", "sim_bridge"):
        r = run_in(lean_python, str(PROBE), package, str(config), cwd=tmp_path)
        assert r.returncode == 0 and r.stdout.startswith(f"ok {package}:"), r.stdout + r.stderr
    # the ground station needs its extras, and says which one is missing
    r = run_in(lean_python, "-m", "ground_station", "sim", str(config), "--out", str(tmp_path / "o"), cwd=tmp_path)
    assert r.returncode != 0 and "No module named" in r.stderr


def test_lean_agent_connects_to_a_lean_mock_and_takes_off(lean_python, tmp_path):
    from ground_station.mission_run import with_free_ports
    from ground_station.router import Router
    from sprayswarm import keys, wire
    from sprayswarm.config import load_mission, mission_to_toml
    from sprayswarm.zenoh_conf import client_config, open_session

    m = with_free_ports(load_mission(REPO / "config" / "paper" / "consensus.toml"))
    cfg = tmp_path / "mission.toml"
    cfg.write_text(mission_to_toml(m))
    endpoint = m.run.router_listen[0]
    vid = m.vehicle_ids[0]
    stages: list[str] = []
    airborne = threading.Event()

    def on_ready(sample):
        msg = wire.decode(sample.payload.to_bytes(), expected=wire.Ready)
        stages.append(msg.stage)
        if msg.stage == "airborne":
            airborne.set()

    procs = []
    with Router([endpoint]), open_session(client_config([endpoint])) as scope:
        scope.subscriber(keys.ready(m.name, vid), on_ready)
        try:
            env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
            for args in (["-m", "sim_bridge", "--config", str(cfg), "--vehicles", str(vid)],
                         ["-m", "onboard", "--config", str(cfg), "--vehicle", str(vid)]):
                procs.append(subprocess.Popen([str(lean_python), *args], cwd=tmp_path, env=env, text=True,
                                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT))
            ok = airborne.wait(90)
            for p in procs:
                assert p.poll() is None, f"{p.args[1:3]} exited with {p.returncode}: {p.stdout.read()[-2000:]}"
        finally:
            out = []
            for p in reversed(procs):
                p.terminate()
                try:
                    out.append(p.communicate(timeout=20)[0])
                except subprocess.TimeoutExpired:
                    p.kill()
                    out.append(p.communicate()[0])
        assert ok, f"no airborne report; stages {stages}; output: {''.join(out)[-3000:]}"
    assert stages[:2] == ["connected", "airborne"], stages
    agent_out = out[0]
    assert f"pre-flight checklist, vehicle {vid}:" in agent_out and "[ ]" not in agent_out, agent_out[-2000:]
