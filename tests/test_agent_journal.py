"""The spray journal: one appended line a tick, read back after a restart (a real agent
object, real files; no session is opened)."""

import json
import os
from pathlib import Path

import pytest

import onboard.agent_journal as journal
from onboard.agent import Agent, AgentOptions
from onboard.agent_journal import last_record
from sprayswarm.config import load_mission

CONSENSUS = Path(__file__).resolve().parents[1] / "config/paper/consensus.toml"


def _agent(path: Path, vid: int = 2) -> Agent:
    return Agent(load_mission(CONSENSUS), vid, AgentOptions(router=["tcp/127.0.0.1:1"], journal_path=str(path)))


def test_every_tick_appends_one_line_and_a_restarted_agent_reads_the_last(tmp_path):
    path = tmp_path / "uav2.journal"
    a = _agent(path)
    for k in range(5):
        a.sprayed = 0.1 * k
        a._write_journal(k, 0.1 * k, 0.5 + k)
    a.close_journal()
    lines = path.read_text().splitlines()
    assert len(lines) == 5 and [json.loads(x)["tick"] for x in lines] == list(range(5))
    b = _agent(path)
    b.read_journal()
    assert b._journal_resume == (4, pytest.approx(0.4), pytest.approx(0.4), 4.5)


def test_a_line_cut_short_by_a_crash_gives_way_to_the_one_before(tmp_path):
    path = tmp_path / "uav2.journal"
    a = _agent(path)
    a.sprayed = 1.25
    a._write_journal(7, 0.7, 0.3)
    a.close_journal()
    with open(path, "ab") as f:
        f.write(b'{"vehicle_id": 2, "mission": "paper-consensus", "tick": 8, "t_s": 0.8, "spr')  # power lost
    assert last_record(str(path))["tick"] == 7
    b = _agent(path)
    b.read_journal()
    assert b._journal_resume[:3] == (7, 0.7, 1.25)


def test_a_journal_with_no_whole_record_counts_the_tank_as_spent(tmp_path, caplog):
    path = tmp_path / "uav2.journal"
    path.write_bytes(b'{"vehicle_id": 2, "tic')
    b = _agent(path)
    b.read_journal()
    assert "unreadable" in caplog.text and str(path) in caplog.text
    assert b._journal_resume[2] == (b.veh.tank_capacity if b.veh.tank_capacity != float("inf") else 0.0)


def test_another_missions_journal_is_not_applied(tmp_path):
    path = tmp_path / "uav2.journal"
    path.write_text(json.dumps({"vehicle_id": 2, "mission": "another", "tick": 3, "t_s": 0.3, "sprayed": 9.0,
                                "rate": 1.0}) + "\n")
    b = _agent(path)
    b.read_journal()
    assert b._journal_resume is None


def test_a_long_journal_is_replaced_by_its_last_record(tmp_path, monkeypatch):
    monkeypatch.setattr(journal, "COMPACT_BYTES", 1000)
    path = tmp_path / "uav2.journal"
    a = _agent(path)
    for k in range(40):
        a.sprayed = float(k)
        a._write_journal(k, 0.1 * k, 0.0)
        assert os.path.getsize(path) <= 1000
    a.close_journal()
    assert last_record(str(path))["tick"] == 39 and last_record(str(path))["sprayed"] == 39.0
    assert len(path.read_text().splitlines()) < 40
    assert not (tmp_path / "uav2.journal.tmp").exists()


def test_an_unwritable_journal_is_reported_once_and_the_agent_goes_on(tmp_path, caplog):
    a = _agent(tmp_path / "no-such-dir" / "uav2.journal")
    for k in range(3):
        a._write_journal(k, 0.1 * k, 0.0)
    assert caplog.text.count("not written") == 1
