"""The record of lost vehicles (ground_station.lost) and the supervisor's news of dead agents.

A vehicle's agent is reported gone twice for one death: by its Zenoh liveliness token, often
first, and by the supervisor when it next polls the process. If a restarted agent rejoined in
between, the supervisor's late news of the old process must not lose the vehicle again (a
full run showed it: lost at 1.6 s, rejoined at 1.7 s, lost again at 1.8 s)."""

import signal
import time

import pytest

from ground_station.lost import LostVehicles
from ground_station.mission_run import vehicles_lost
from ground_station.supervisor import ChildFailed, Supervisor


def _lost(now=lambda: 1.0):
    events = []
    lost = LostVehicles([1, 2, 3], publish=lambda ev: None, record=events.append, mission_t=now)
    lost.state = "flying"
    return lost, events


def test_a_death_counted_by_liveliness_is_not_counted_again_after_a_rejoin():
    lost, events = _lost()
    died_after = time.time()
    assert lost.lose([2], "its liveliness token went away") == [2]
    lost.back(2, "rejoined")
    assert lost.summary()["lost_vehicles"] == []
    # the supervisor notices the old process now: it was last seen alive before that loss
    assert lost.lose([2], "agent2 exited with code -9", dead_since_wall=died_after) == []
    assert lost.summary()["lost_vehicles"] == []
    assert [e.kind for e in events] == ["vehicle_lost", "vehicle_rejoined"]
    # a death after the last loss (the restarted agent's process dies too) is a new one
    assert lost.lose([2], "agent2 exited with code 1", dead_since_wall=time.time()) == [2]
    assert lost.summary()["lost_vehicles"] == [2]
    assert [e.kind for e in events] == ["vehicle_lost", "vehicle_rejoined", "vehicle_lost"]


def test_without_a_time_of_death_every_report_of_a_vehicle_not_lost_counts():
    lost, events = _lost()
    assert lost.lose([1, 3], "host1 (vehicles 1,3) exited with code -9") == [1, 3]
    assert lost.lose([1], "its liveliness token went away") == []  # already lost
    lost.back(1, "rejoined")
    assert lost.lose([1], "its liveliness token went away") == [1]
    assert lost.summary()["lost_vehicles"] == [1, 3]


def test_before_the_mission_a_lost_agent_fails_the_start_up():
    lost, _ = _lost()
    lost.state = "starting"
    with pytest.raises(ChildFailed, match="agent2 exited"):
        lost.lose([2], "agent2 exited with code 1")


def test_the_supervisor_passes_when_it_last_saw_a_dead_agent_alive(tmp_path):
    """A real child process: each check notes it running; once SIGKILLed, the next check hands
    the loss on with the last time it was seen alive, which the record uses as above."""
    lost, events = _lost()
    sup = Supervisor(tmp_path / "logs", on_lost=lambda child, vehicles, reason: vehicles_lost(lost, child, vehicles,
                                                                                               reason))
    child = sup.start("agent2", ["-c", "import time; time.sleep(60)"], vehicles=(2,))
    try:
        t0 = time.time()
        sup.check()
        seen = child.alive_wall
        assert seen >= t0
        lost.lose([2], "its liveliness token went away")  # the token goes first
        lost.back(2, "rejoined")  # and a restarted agent is back before the supervisor looks
        child.proc.send_signal(signal.SIGKILL)
        child.proc.wait(10)
        sup.check()
        assert child.reported and child.alive_wall == seen
        assert lost.summary()["lost_vehicles"] == []
        assert [e.kind for e in events] == ["vehicle_lost", "vehicle_rejoined"]
    finally:
        sup.close(grace_s=1.0)
