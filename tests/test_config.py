"""Mission config: validation, layering, and the one-line errors of the CLI."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from sprayswarm.config import ConfigError, json_schema, load_mission, load_mission_text

REPO = Path(__file__).resolve().parent.parent
MIN = """
[[vehicles]]
id = 1
start_east_m = 0.3
start_north_m = 0.3
"""


def test_defaults_and_vehicle_port():
    m = load_mission_text(MIN)
    assert m.vehicles[0].port == 14541 and m.vehicles[0].sysid == 1
    assert m.sensors.nx == 29 and m.plume.k == 0.01


@pytest.mark.parametrize(
    "text, field, problem",
    [
        ("foo = 1\n" + MIN, "foo", "unknown key"),
        ("[plume]\nk = -1\n" + MIN, "plume.k", "greater than or equal to 0"),
        ("[[vehicles]]\nid = 1\nstart_east_m = 3.0\nstart_north_m = 0.3\n", "vehicles.0.start_east_m", "outside the domain"),
        ("[[vehicles]]\nid = 1\nstart_east_m = 0.3\n", "vehicles.0.start_north_m", "missing"),
        ("[spray]\nbudget = 'swarm'\n" + MIN, "spray.k_s", "finite k_s"),
        ("[plume]\nsolver = 'dct'\nwind_east_mps = 1.0\n" + MIN, "plume.solver", "cannot model wind"),
        (MIN + MIN, "vehicles", "unique"),
        # a union field names the field, not pydantic's union member ("run.speedup.constrained-float")
        ("[run]\nspeedup = 0\n" + MIN, "run.speedup", 'expected "auto" or a factor from 1 to 100, got 0'),
        ("[run]\nspeedup = 'fast'\n" + MIN, "run.speedup", "from 1 to 100, got 'fast'"),
        # a moving source whose waypoints go back in time passed, then failed the plume with a traceback
        ("[[plume.sources]]\neast_m = 0.5\nnorth_m = 0.5\npath = [[5, 0.5, 0.5], [1, 0.2, 0.2]]\n" + MIN,
         "plume.sources.0.path", "expected strictly increasing times t_s, got [5.0, 1.0]"),
        ("[[plume.sources]]\neast_m = 0.5\nnorth_m = 0.5\npath = [[1, 0.5, 0.5], [1, 0.2, 0.2]]\n" + MIN,
         "plume.sources.0.path", "strictly increasing"),
        # shorter than a period: a mission of no tick "succeeded" with an empty time series
        ("[run]\nduration_s = 0.05\n" + MIN, "run.duration_s", "shorter than one control period"),
        # a port past 65535 failed inside pymavlink with a traceback, when the agent opened it
        (MIN + "connection = 'udpin:127.0.0.1:99999'\n", "vehicles.0.connection",
         "'udpin:127.0.0.1:99999': expected a port in 1..65535, got '99999'"),
        (MIN + "connection = 'tcp:127.0.0.1'\n", "vehicles.0.connection", "expected tcp:HOST:PORT"),
        # an empty list was read as "no list": the 29 × 29 mesh
        ("[sensors]\npositions = []\n" + MIN, "sensors.positions", "at least 1 item"),
    ],
)
def test_bad_fields_name_file_field_and_problem(text, field, problem):
    with pytest.raises(ConfigError) as e:
        load_mission_text(text, "m.toml")
    msg = str(e.value)
    assert "\n" not in msg
    assert msg.startswith(f"m.toml: {field}:"), msg
    assert problem in msg


def test_bad_toml_and_missing_file(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("x = \n")
    with pytest.raises(ConfigError, match=r"bad.toml: invalid TOML"):
        load_mission(p)
    with pytest.raises(ConfigError, match=r"nope.toml: file not found"):
        load_mission(tmp_path / "nope.toml")


def test_extends_merges_tables_and_overrides(tmp_path):
    (tmp_path / "base.toml").write_text("name = 'base'\n[plume]\nk = 0.5\ngrid_nx = 11\n" + MIN)
    (tmp_path / "child.toml").write_text("extends = 'base.toml'\nname = 'child'\n[plume]\nk = 0.2\n")
    m = load_mission(tmp_path / "child.toml")
    assert (m.name, m.plume.k, m.plume.grid_nx, len(m.vehicles)) == ("child", 0.2, 11, 1)
    m2 = load_mission(tmp_path / "child.toml", ["plume.k=0.3", "control.algorithm=cvt"])
    assert m2.plume.k == 0.3 and m2.control.algorithm == "cvt"
    (tmp_path / "loop.toml").write_text("extends = 'loop.toml'\n")
    with pytest.raises(ConfigError, match="circular"):
        load_mission(tmp_path / "loop.toml")


def test_every_shipped_config_is_valid():
    files = sorted((REPO / "config").rglob("*.toml"))
    assert len(files) >= 12
    for f in files:
        load_mission(f)


def test_every_field_has_a_description_and_paper_symbols_appear():
    schema = json_schema()
    missing = []
    for name, d in schema["$defs"].items():
        for fname, prop in d.get("properties", {}).items():
            if not prop.get("description"):
                missing.append(f"{name}.{fname}")
    assert not missing, missing
    text = json.dumps(schema)
    for sym in ("k_p:", "k_pr:", "k_a:", "r_s:", "k_s:", "k_v:", "k_ij:"):
        assert sym in text


def test_schema_file_is_current():
    on_disk = json.loads((REPO / "config" / "schema.json").read_text())
    assert on_disk == json_schema(), "run: python -m ground_station schema > config/schema.json"


@pytest.mark.parametrize(
    "content, expect",
    [
        ("foo = 1\n" + MIN, "foo: unknown key"),
        ("[plume]\nk = -1\n" + MIN, "plume.k:"),
        ("[[vehicles]]\nid = 1\nstart_east_m = 3.0\nstart_north_m = 0.3\n", "outside the domain"),
        ("x = \n", "invalid TOML"),
        (None, "file not found"),
    ],
)
def test_cli_bad_config_exits_2_with_one_line(tmp_path, content, expect):
    p = tmp_path / "m.toml"
    if content is not None:
        p.write_text(content)
    r = subprocess.run([sys.executable, "-m", "ground_station", "sim", str(p), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, cwd=REPO, timeout=60)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert "Traceback" not in r.stderr
    assert str(p) in lines[0] and expect in lines[0]


def test_a_swarm_beyond_250_vehicles_takes_repeated_system_ids_only_for_mocks():
    """Mock vehicles each own a link, so ids above 250 may reuse MAVLink system ids; real
    autopilots may share a radio network, so theirs stay unique."""
    m = load_mission(REPO / "config/examples/uavs_256.toml")
    assert len(m.vehicles) == 256 and m.vehicle(251).sysid == 1 and m.vehicle(256).port == 14540 + 256
    vehicles = [v.model_copy(update={"connection": "udpin:0.0.0.0:14550"}) if v.id in (1, 251) else v
                for v in m.vehicles]
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="system ids of real vehicles must be unique"):
        type(m).model_validate({**m.model_dump(), "vehicles": [v.model_dump() for v in vehicles]})


@pytest.mark.parametrize("n, hosts, clock, want", [
    (4, "auto", "lockstep", 5.0),
    (64, "auto", "lockstep", 5.0),         # hosts: one loop thread each, 5x keeps the take-off quick
    (65, "auto", "lockstep", 1.0),         # a larger swarm's start-up is bound by the CPU
    (16, "per_vehicle", "lockstep", 5.0),
    (17, "per_vehicle", "lockstep", 1.0),  # 17 agent processes: PX4's offboard-loss 1 s would be 0.2 s of wall
    (64, "per_vehicle", "lockstep", 1.0),
    (64, 16, "lockstep", 5.0),
    (64, 17, "lockstep", 1.0),
    (4, "auto", "realtime", 1.0),
])
def test_auto_speedup_depends_on_the_swarm_and_its_agent_processes(n, hosts, clock, want):
    vehicles = "".join(f"[[vehicles]]\nid = {i}\nstart_east_m = 0.5\nstart_north_m = 0.5\n" for i in range(1, n + 1))
    hosts_toml = f'"{hosts}"' if isinstance(hosts, str) else str(hosts)
    m = load_mission_text(f'[run]\nclock = "{clock}"\nagent_hosts = {hosts_toml}\n' + vehicles)
    assert m.run.speedup == "auto" and m.speedup == want
    fixed = load_mission_text(f'[run]\nclock = "{clock}"\nagent_hosts = {hosts_toml}\nspeedup = 3\n' + vehicles)
    assert fixed.speedup == 3.0  # a number is taken as it is


def test_a_mission_of_one_period_is_one_tick():
    """The shortest mission accepted has one tick (`layout.tick_count`'s rule, round-off included)."""
    from sprayswarm.layout import tick_count

    for duration in (0.1, 0.3 * (1 / 3), 0.09999999999):
        m = load_mission_text(f"[run]\nduration_s = {duration!r}\n" + MIN)
        assert tick_count(m) == 1


def test_a_missing_base_names_the_file_that_extends_it(tmp_path):
    (tmp_path / "m.toml").write_text('extends = "base.toml"\n' + MIN)
    with pytest.raises(ConfigError) as e:
        load_mission(tmp_path / "m.toml")
    assert str(e.value) == f"{tmp_path / 'm.toml'}: extends: {tmp_path / 'base.toml'}: file not found"


def test_config_files_are_a_mission_and_every_file_it_extends(tmp_path):
    from sprayswarm.config import config_files

    (tmp_path / "a").mkdir()
    (tmp_path / "base.toml").write_text(MIN)
    (tmp_path / "a" / "mid.toml").write_text('extends = "../base.toml"\n[plume]\nk = 0.02\n')
    (tmp_path / "top.toml").write_text('extends = "a/mid.toml"\n')
    assert config_files(tmp_path / "top.toml") == [(tmp_path / p).resolve() for p in
                                                   ("top.toml", "a/mid.toml", "base.toml")]
    assert config_files(tmp_path / "base.toml") == [(tmp_path / "base.toml").resolve()]
    (tmp_path / "loop.toml").write_text('extends = "loop.toml"\n')
    with pytest.raises(ConfigError, match="circular"):
        config_files(tmp_path / "loop.toml")


def test_an_override_into_an_array_says_the_array_is_set_whole():
    with pytest.raises(ConfigError) as e:
        load_mission_text(MIN, overrides=["vehicles.0.start_east_m=0.5"])
    assert str(e.value) == ("--set vehicles.0.start_east_m=0.5: vehicles is an array; expected a table "
                            "(an array is set whole: vehicles=[...])")
