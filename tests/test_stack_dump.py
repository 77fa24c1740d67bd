"""A start-up that hangs can be looked into without stopping it: an agent writes every thread's
stack to its log on SIGUSR1 (``faulthandler``), and the ground station asks for that from the
agents that did not get airborne in time (``Supervisor.dump_stacks``). A real agent process
waiting for an autopilot that never answers, started by the real supervisor."""

from __future__ import annotations

import signal
from pathlib import Path

import pytest

from ground_station.supervisor import Supervisor
from sprayswarm.zenoh_conf import free_tcp_port
from tests.helpers import free_udp_port, wait_until

REPO = Path(__file__).resolve().parent.parent

pytestmark = pytest.mark.skipif(not hasattr(signal, "SIGUSR1"), reason="SIGUSR1 is POSIX only")


def test_a_waiting_agent_writes_its_stacks_on_sigusr1_and_goes_on(tmp_path):
    sup = Supervisor(tmp_path / "logs")
    # its autopilot never answers (nothing on that port) and no router listens: it waits
    # for the heartbeat, for up to run.autopilot_timeout_s (15 s)
    child = sup.start("agent1", ["-m", "onboard", "--config", str(REPO / "config/paper/cvt.toml"), "--vehicle", "1",
                                 "--mavlink", f"udpin:127.0.0.1:{free_udp_port()}",
                                 "--router", f"tcp/127.0.0.1:{free_tcp_port()}"], vehicles=(1,))
    try:
        log = child.log_path
        assert wait_until(lambda: "start-up of the process" in log.read_text(errors="replace"), 30.0), log.read_text()
        assert sup.dump_stacks([2]) == []  # it holds vehicle 1 only
        assert sup.dump_stacks([1, 3]) == ["agent1"]
        assert wait_until(lambda: "most recent call first" in log.read_text(errors="replace"), 5.0), log.read_text()
        text = log.read_text(errors="replace")
        assert "Thread 0x" in text and "onboard" in text.split("most recent call first", 1)[1], text[-3000:]
        assert child.proc.poll() is None  # it goes on waiting
    finally:
        sup.close(grace_s=5.0)
    assert child.proc.poll() is not None
