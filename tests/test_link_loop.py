"""The two threads behind every pymavlink link of a process (onboard.autopilot.link_loop):
real sockets, real links to real mock autopilots."""

import contextlib
import socket
import threading
import time

import pytest

from onboard.autopilot import link_loop, open_autopilot
from onboard.autopilot.link_loop import BURST, Receiver, Timer
from sim_bridge import MockAutopilot
from sim_bridge.mock.group import MockGroup
from tests.helpers import free_udp_port, wait_until
from tests.test_autopilot_pymavlink import mission_for

pytestmark = pytest.mark.timeout(60)


def _names():
    return [t.name for t in threading.enumerate()]


def _udp_pair():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setblocking(False)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.connect(rx.getsockname())
    return rx, tx


def _stop_waits_for_the_run_under_way(stop, release, calls, meanwhile=lambda: None):
    """``stop()``, called from another thread while the one run in ``calls`` is held by
    ``release``, returns only after that run, and no run follows it."""
    done = threading.Event()
    t = threading.Thread(target=lambda: (stop(), done.set()))
    t.start()
    try:
        assert not done.wait(0.3)  # the run is still under way
        meanwhile()
        release.set()
        assert done.wait(3.0)
        time.sleep(0.1)
        assert len(calls) == 1
    finally:
        release.set()
        t.join()


class Reader:
    """A handler that reads at most ``budget`` datagrams, as a link does, and notes them."""

    def __init__(self, sock, name, seen):
        self.sock, self.name, self.seen = sock, name, seen

    def __call__(self, budget):
        for _ in range(budget):
            try:
                self.seen.append((self.name, self.sock.recv(64)))
            except BlockingIOError:
                break
        return 0.0


def test_eight_links_share_one_receiver_and_one_timer_thread_which_end_with_the_last_link():
    before = _names()
    assert "mavlink-rx" not in before and "mavlink-timer" not in before
    ports = [free_udp_port() for _ in range(8)]
    missions = [mission_for(p, fl) for p, fl in zip(ports, ["px4", "ardupilot"] * 4)]
    mocks = [MockAutopilot.from_mission(m, 2, clock="realtime") for m in missions]
    group = MockGroup(mocks, 50.0).start()
    links = []
    try:
        for m in missions:
            link = open_autopilot(m.vehicles[0], m, command_timeout_s=0.5)
            links.append(link)
            link.send_gcs_heartbeat(5.0)
            link.start_setpoint_stream(20.0)
        for link in links:
            link.connect(5.0)
        names = _names()
        assert names.count("mavlink-rx") == 1 and names.count("mavlink-timer") == 1
        assert not [n for n in names if n.startswith(("setpoint-stream", "gcs-heartbeat", "mavlink-rx-"))]
        for link in links:  # every link hears its own autopilot
            link.set_rates({"GLOBAL_POSITION_INT": 20.0})
        assert wait_until(lambda: all(link.counters.received > 20 for link in links), 5.0)
        for mock in mocks:  # and its GCS heartbeat, a timer task, keeps coming
            assert wait_until(lambda: mock.last_gcs_heartbeat is not None, 5.0), mock.vehicle_id
            first = mock.last_gcs_heartbeat
            assert wait_until(lambda: mock.last_gcs_heartbeat > first, 5.0), mock.vehicle_id
        for link in links[:-1]:
            link.close()
        assert "mavlink-rx" in _names()  # one link left: its threads stay
        received = links[-1].counters.received
        assert wait_until(lambda: links[-1].counters.received > received + 5, 5.0)
        links[-1].close()
        assert wait_until(lambda: "mavlink-rx" not in _names() and "mavlink-timer" not in _names(), 3.0)
    finally:
        for link in links:
            link.close()
        group.stop()


def test_a_flooded_link_does_not_starve_another():
    recv = Receiver()
    (a_rx, a_tx), (b_rx, b_tx), (g_rx, g_tx) = _udp_pair(), _udp_pair(), _udp_pair()
    seen = []
    held, go = threading.Event(), threading.Event()

    def gate(budget):  # holds the thread until both links are registered and full
        g_rx.recv(64)
        held.set()
        go.wait(5.0)

    g_tx.send(b"g")
    regs = [recv.register(g_rx.fileno, gate)]
    # both links are registered while the thread is held, so no poll between the two sees only
    # the first (which would read a whole round of "a" before it ever polls "b")
    assert held.wait(5.0)
    for _ in range(3 * BURST):  # (a small datagram takes about 1 kB of the socket's buffer)
        a_tx.send(b"a")
    b_tx.send(b"b")
    regs += [recv.register(a_rx.fileno, Reader(a_rx, "a", seen)), recv.register(b_rx.fileno, Reader(b_rx, "b", seen))]
    go.set()
    try:
        assert wait_until(lambda: len(seen) == 3 * BURST + 1, 5.0), len(seen)
        first_b = [n for n, _ in seen].index("b")
        assert first_b <= BURST  # read within the first round, not after every "a"
    finally:
        for r in regs:
            recv.unregister(r)
        for s in (a_rx, a_tx, b_rx, b_tx, g_rx, g_tx):
            s.close()


def test_a_link_whose_descriptor_changes_is_read_on_the_new_one():
    recv = Receiver()
    (one_rx, one_tx), (two_rx, two_tx) = _udp_pair(), _udp_pair()
    current = {"sock": one_rx}
    seen = []

    def handler(budget):
        return Reader(current["sock"], current["sock"].getsockname()[1], seen)(budget)

    reg = recv.register(lambda: current["sock"].fileno(), handler)
    try:
        one_tx.send(b"1")
        assert wait_until(lambda: len(seen) == 1, 3.0)
        current["sock"] = two_rx  # as a tcpin: link's accept or a reconnect does, inside recv
        two_tx.send(b"2")
        assert wait_until(lambda: len(seen) == 2, 3.0)  # picked up by the sweep
        assert seen[1][1] == b"2"
    finally:
        recv.unregister(reg)
        for s in (one_rx, one_tx, two_rx, two_tx):
            s.close()


def test_unregister_waits_for_a_read_under_way_and_no_read_follows():
    recv = Receiver()
    rx, tx = _udp_pair()
    started, release = threading.Event(), threading.Event()
    calls = []

    def handler(budget):
        calls.append(1)
        started.set()
        release.wait(5.0)
        rx.recv(64)
        return 0.0

    reg = recv.register(rx.fileno, handler)
    tx.send(b"x")
    assert started.wait(3.0)
    try:  # readable again meanwhile: must not be read once unregistered
        _stop_waits_for_the_run_under_way(lambda: recv.unregister(reg), release, calls, lambda: tx.send(b"y"))
    finally:
        rx.close()
        tx.close()


@pytest.mark.parametrize("selectable", [True, False])
def test_a_handler_that_asks_for_a_pause_is_not_read_during_it(selectable):
    """Selected or polled (a link with no descriptor, read every 10 ms), a paused link is
    left alone for its pause."""
    recv = Receiver()
    rx, tx = _udp_pair()
    calls = []

    def handler(budget):  # leaves the datagram unread: the descriptor stays readable
        calls.append(time.monotonic())
        return 0.3

    tx.send(b"x")
    reg = recv.register(rx.fileno if selectable else (lambda: None), handler)
    try:
        assert wait_until(lambda: len(calls) >= 3, 5.0)
        gaps = [b - a for a, b in zip(calls, calls[1:])]
        assert min(gaps) >= 0.25, gaps  # not a busy loop on a readable socket
    finally:
        recv.unregister(reg)
        rx.close()
        tx.close()


def test_a_raising_handler_does_not_stop_the_others():
    recv = Receiver()
    (a_rx, a_tx), (b_rx, b_tx) = _udp_pair(), _udp_pair()
    seen = []

    def broken(budget):
        a_rx.recv(64)
        raise RuntimeError("boom")

    regs = [recv.register(a_rx.fileno, broken), recv.register(b_rx.fileno, Reader(b_rx, "b", seen))]
    try:
        for i in range(5):
            a_tx.send(b"a")
            b_tx.send(b"b")
            assert wait_until(lambda: len(seen) == i + 1, 3.0)
    finally:
        for r in regs:
            recv.unregister(r)
        for s in (a_rx, a_tx, b_rx, b_tx):
            s.close()


def test_timer_runs_each_task_at_its_period_and_a_stopped_one_never_again():
    t = Timer()
    runs = {"fast": [], "slow": [], "bad": 0}

    def bad():
        runs["bad"] += 1
        raise RuntimeError("boom")

    fast = t.every("fast", 0.02, lambda: runs["fast"].append(time.monotonic()))
    slow = t.every("slow", 0.2, lambda: runs["slow"].append(time.monotonic()))
    broken = t.every("bad", 0.05, bad)
    try:
        time.sleep(1.0)
        assert 30 <= len(runs["fast"]) <= 55, len(runs["fast"])
        assert 4 <= len(runs["slow"]) <= 7, len(runs["slow"])
        assert runs["bad"] >= 10  # raising every time, and still run
        fast.stop()
        n = len(runs["fast"])
        time.sleep(0.2)
        assert len(runs["fast"]) == n
        assert len(runs["slow"]) >= 5
    finally:
        for task in (fast, slow, broken):
            task.stop()
    assert wait_until(lambda: t._thread is None, 3.0)  # the thread ends with the last task


def test_timer_stop_waits_for_a_run_under_way():
    t = Timer()
    started, release = threading.Event(), threading.Event()
    runs = []

    def slow():
        runs.append(1)
        started.set()
        release.wait(5.0)

    task = t.every("slow", 0.01, slow)
    assert started.wait(3.0)
    _stop_waits_for_the_run_under_way(task.stop, release, runs)


def test_a_forked_child_starts_with_fresh_threads():
    import os

    parent = (id(link_loop.receiver()), id(link_loop.timer()))
    pid = os.fork()
    if pid == 0:  # the child: none of the parent's threads came along, so neither may its loop
        fresh = id(link_loop.receiver()) not in parent and id(link_loop.timer()) not in parent
        os._exit(0 if fresh else 1)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0


def test_sending_while_new_peers_arrive_on_a_udpin_link_never_raises():
    """A udpin link sends to every peer it has heard from, and its receive adds each new one to
    that set: with the receive on the shared thread and the send on the agent's, the two must
    not overlap (pymavlink iterates the set while sending). Many one-datagram peers (a fuzzer,
    a scan) arrive while the agent sends setpoints as fast as it can."""
    port = free_udp_port()
    m = mission_for(port)
    link = open_autopilot(m.vehicles[0], m, command_timeout_s=0.5)
    stop = threading.Event()

    def peers():
        while not stop.is_set():
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                s.sendto(b"\xfd\x00junk", ("127.0.0.1", port))

    t = threading.Thread(target=peers, daemon=True)
    t.start()
    try:
        deadline = time.monotonic() + 3.0
        sent = 0
        while time.monotonic() < deadline:
            link.send_setpoint((0.5, 0.5), 4.0)
            sent += 1
        # (each send goes to every peer heard so far, so sends slow down as they pile up)
        assert sent >= 10 and len(link._conn.clients) > 100, (sent, len(link._conn.clients))
    finally:
        stop.set()
        t.join()
        link.close()


def _rmem_max() -> int:
    try:
        with open("/proc/sys/net/core/rmem_max") as f:
            return int(f.read())
    except OSError:
        return 0


@contextlib.contextmanager
def _busy_receiver(**link_kw):
    """A link on a fresh port, a pymavlink "autopilot" sending to it, and the process's shared
    receiver held busy by another descriptor's handler until ``go`` is set: a starved receiver."""
    from pymavlink import mavutil

    port = free_udp_port()
    m = mission_for(port)
    link = open_autopilot(m.vehicles[0], m, **link_kw)
    g_rx, g_tx = _udp_pair()
    held, go = threading.Event(), threading.Event()

    def gate(budget):
        g_rx.recv(64)
        held.set()
        go.wait(10.0)

    reg = link_loop.receiver().register(g_rx.fileno, gate)
    ap = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=2, source_component=1)
    try:
        g_tx.send(b"g")
        assert held.wait(5.0)
        yield link, ap, go
    finally:
        go.set()
        link_loop.receiver().unregister(reg)
        ap.close()
        link.close()
        g_rx.close()
        g_tx.close()


@pytest.mark.skipif(_rmem_max() < (1 << 20), reason="net.core.rmem_max is below 1 MiB: the kernel caps the buffer")
def test_a_udp_link_keeps_a_burst_that_arrives_while_its_receiver_is_busy():
    """The 256-UAV start-up: a host's receiver, starved, fell behind its links, and the kernel
    dropped what came meanwhile (COMMAND_ACKs too) from the default 208 kB socket buffer. A
    link's socket now holds about 2,000 small datagrams, not about 270."""
    from pymavlink import mavutil

    n = 1500
    with _busy_receiver() as (link, ap, go):
        for _ in range(n):
            ap.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_QUADROTOR, mavutil.mavlink.MAV_AUTOPILOT_PX4, 0, 0, 0)
        go.set()
        assert wait_until(lambda: link.counters.received >= n, 10.0), f"{link.counters.received} of {n} arrived"
        assert link.counters.received == n


def test_an_acknowledgement_that_arrived_unread_is_not_a_silent_autopilot():
    """A starved receiver: the COMMAND_ACK is in the link's socket, unread, when the command's
    timeout passes. The link waits for what has arrived to be read, then takes the ack; an
    autopilot that never answers still times out, after its one attempt."""
    from pymavlink import mavutil

    from onboard.autopilot import CommandTimeout

    cmd = mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
    out = {}
    with _busy_receiver(command_timeout_s=0.3, command_retries=0) as (link, ap, go):
        def ask():
            try:
                link.command_long(cmd, (33.0, 1e5), "SET_MESSAGE_INTERVAL GLOBAL_POSITION_INT")
                out["ok"] = True
            except CommandTimeout as e:
                out["ok"] = e

        th = threading.Thread(target=ask)
        th.start()
        time.sleep(0.05)
        ap.mav.command_ack_send(cmd, mavutil.mavlink.MAV_RESULT_ACCEPTED)  # in time, but unread
        time.sleep(1.0)  # the receiver stays busy well past the 0.3 s timeout
        go.set()
        th.join(5.0)
        assert out["ok"] is True, out["ok"]
        t0 = time.monotonic()  # nothing arrives now: silence is still silence
        with pytest.raises(CommandTimeout):
            link.command_long(cmd, (33.0, 1e5), "SET_MESSAGE_INTERVAL GLOBAL_POSITION_INT")
        assert time.monotonic() - t0 < 2.0


def test_a_tick_whose_spray_ack_arrived_unread_is_not_reported_missing():
    """The per-tick spray command's ack, like ``command_long``'s: past its timeout but in the
    socket, unread, it is not counted or logged as missing; once read it is taken. An ack that
    never comes is still counted at the next tick after its timeout."""
    from pymavlink import mavutil

    with _busy_receiver(command_timeout_s=0.3, command_retries=0) as (link, ap, go):
        link.send_tick(0.0, (0.5, 0.5), 10.0, 100)
        cmd = link._tick_ack[0]
        ap.mav.command_ack_send(cmd, mavutil.mavlink.MAV_RESULT_ACCEPTED)  # in time, but unread
        time.sleep(0.6)  # past the timeout, the receiver still busy
        link._check_tick_ack()
        assert link.counters.command_retries == 0 and link._tick_ack is not None
        go.set()
        assert wait_until(lambda: link.counters.received >= 1, 5.0)
        link._check_tick_ack()
        assert link._tick_ack is None and link.counters.command_retries == 0
        link.send_tick(0.0, (0.5, 0.5), 10.0, 200)  # never acknowledged: silence is still silence
        time.sleep(0.5)
        link._check_tick_ack()
        assert link.counters.command_retries == 1 and link._tick_ack is None


@pytest.mark.skipif(_rmem_max() < (1 << 20), reason="net.core.rmem_max is below 1 MiB: the kernel caps the buffer")
def test_the_mavsdk_tap_asks_its_autopilot_socket_for_the_same_wide_buffer(tmp_path):
    """The MAVSDK backend's tap reads the autopilot on a UDP socket of its own: it asks for the
    pymavlink link's buffer too (the kernel reports twice what was asked)."""
    import socket

    from onboard.autopilot.link_io import UDP_RCVBUF_BYTES
    from onboard.autopilot.tlog_tap import TlogTap

    tap = TlogTap(f"udpin:127.0.0.1:{free_udp_port()}", tmp_path / "t.tlog")
    try:
        assert tap._autopilot._sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) >= UDP_RCVBUF_BYTES
    finally:
        tap.close()


def test_the_last_unregister_ends_the_receiver_at_once_not_at_its_select_timeout(monkeypatch):
    """The receiver's select waits up to a sweep between reads of a quiet link; the last
    unregister wakes it through its pipe. With the sweep an hour long, the thread is gone when
    ``unregister`` returns (without the wake it would still be in select when the 2 s join gave
    up), and the pipe is closed."""
    import os

    monkeypatch.setattr(link_loop, "SWEEP_S", 3600.0)
    recv = Receiver()
    rx, tx = _udp_pair()
    try:
        reg = recv.register(rx.fileno, Reader(rx, "a", []))
        thread, wake_w = recv._thread, recv._wake_w
        tx.send(b"a")  # one read, then the select waits its sweep
        time.sleep(0.2)
        recv.unregister(reg)
        assert not thread.is_alive()
        with pytest.raises(OSError):
            os.fstat(wake_w)
    finally:
        rx.close()
        tx.close()
