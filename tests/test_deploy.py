"""The systemd unit that runs an agent on a companion computer (deploy/systemd/): systemd
accepts it, and the command it runs, expanded as systemd expands it from the example
environment file, is an agent invocation that a bad install stops with exit code 2 (the
code the unit does not restart on)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
UNIT = REPO / "deploy" / "systemd" / "sprayswarm-agent@.service"
ENV_EXAMPLE = REPO / "deploy" / "systemd" / "agent.env.example"
UNIT_PYTHON = "/opt/sprayswarm/venv/bin/python"


def unit_values(key: str) -> list[str]:
    return [ln.split("=", 1)[1] for ln in UNIT.read_text().splitlines() if ln.startswith(f"{key}=")]


def env_file(path: Path) -> dict[str, str]:
    out = {}
    for ln in path.read_text().splitlines():
        if ln.strip() and not ln.lstrip().startswith("#"):
            k, v = ln.split("=", 1)
            out[k.strip()] = v.strip()
    return out


def expand_exec(cmd: str, env: dict[str, str], instance: str) -> list[str]:
    """systemd's expansion of ExecStart: ``%i``; ``${VAR}`` is one word, ``$VAR`` splits on
    white space."""
    words = []
    for w in cmd.replace("%i", instance).split():
        if m := re.fullmatch(r"\$\{(\w+)\}", w):
            words.append(env.get(m.group(1), ""))
        elif m := re.fullmatch(r"\$(\w+)", w):
            words.extend(env.get(m.group(1), "").split())
        else:
            words.append(w)
    return words


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_accepts_the_unit(tmp_path):
    inst = tmp_path / "sprayswarm-agent@3.service"  # verify needs an instance of the template
    inst.write_text(UNIT.read_text().replace(UNIT_PYTHON, sys.executable))
    r = subprocess.run(["systemd-analyze", "verify", str(inst)], capture_output=True, text=True, timeout=60)
    # verify exits 0 on unknown keys and bad values too, but says so: nothing must be said
    assert r.returncode == 0 and not (r.stdout + r.stderr).strip(), r.stdout + r.stderr


def test_the_unit_restarts_on_failure_logs_to_journald_and_reads_its_paths_from_the_env_file():
    assert unit_values("Restart") == ["on-failure"]
    assert unit_values("RestartPreventExitStatus") == ["2"]
    assert unit_values("StandardOutput") == ["journal"] and unit_values("StandardError") == ["journal"]
    assert unit_values("EnvironmentFile") == ["/etc/sprayswarm/agent-%i.env"]
    env = env_file(ENV_EXAMPLE)
    assert {"SPRAYSWARM_CONFIG", "SPRAYSWARM_ROUTER", "SPRAYSWARM_SECURITY", "SPRAYSWARM_AGENT_ARGS"} <= set(env)
    (cmd,) = unit_values("ExecStart")
    argv = expand_exec(cmd, env, "3")
    assert argv[:3] == [UNIT_PYTHON, "-m", "onboard"]
    assert argv[argv.index("--config") + 1] == env["SPRAYSWARM_CONFIG"]
    assert argv[argv.index("--security") + 1] == env["SPRAYSWARM_SECURITY"]
    assert argv[argv.index("--router") + 1] == env["SPRAYSWARM_ROUTER"]
    assert argv[argv.index("--vehicle") + 1] == "3"


def test_the_units_command_is_an_agent_that_stops_with_code_2_on_a_bad_install(tmp_path):
    """The expanded command line parses (no usage error), and a missing security bundle is one
    line and exit code 2, so systemd does not restart it in a loop."""
    env = env_file(ENV_EXAMPLE)
    env["SPRAYSWARM_CONFIG"] = str(REPO / "config" / "paper" / "consensus.toml")
    env["SPRAYSWARM_SECURITY"] = str(tmp_path / "no-secrets-here")
    env["SPRAYSWARM_AGENT_ARGS"] = env["SPRAYSWARM_AGENT_ARGS"].replace("/var/lib/sprayswarm", str(tmp_path))
    (cmd,) = unit_values("ExecStart")
    argv = expand_exec(cmd, env, "3")
    argv[0] = sys.executable
    r = subprocess.run(argv, capture_output=True, text=True, timeout=60, cwd=tmp_path,
                       env=dict(os.environ, PYTHONUNBUFFERED="1"))
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert "usage:" not in r.stderr and "no-secrets-here" in lines[0], lines


def test_an_agent_of_a_real_vehicle_given_only_the_mission_file_refuses_its_wildcard_router(tmp_path):
    """The field mission's router_listen is tcp/0.0.0.0:7447, where the ground station listens:
    read as loopback on a companion computer, the agent dialled itself ("router did not answer",
    exit 3, restarted by systemd for ever). Without --router it says what it needs, exit 2,
    before it opens anything."""
    field = REPO / "config" / "field" / "example.toml"
    r = subprocess.run([sys.executable, "-m", "onboard", "--config", str(field), "--vehicle", "1", "--insecure"],
                       capture_output=True, text=True, timeout=60, cwd=tmp_path)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert "run.router_listen" in lines[0] and "tcp/0.0.0.0:7447" in lines[0] and "--router" in lines[0], lines
