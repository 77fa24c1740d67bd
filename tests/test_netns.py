"""The namespace harness itself (tests/netns.py): hosts reach each other only over the veth
links it made, a link taken down carries nothing until it is up again, and closing removes
every namespace and process, also after a failure inside the ``with``."""

import subprocess
import sys

import pytest

from tests.netns import Net

SERVER = """
import socket, sys
s = socket.socket(); s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
s.bind((sys.argv[1], 9000)); s.listen()
print("listening", flush=True)
while True:
    c, _ = s.accept(); c.sendall(c.recv(64).upper()); c.close()
"""

CLIENT = """
import socket, sys
try:
    c = socket.create_connection((sys.argv[1], 9000), timeout=float(sys.argv[2]))
    c.sendall(b"ping"); print(c.recv(64).decode())
except OSError as e:
    print(f"failed: {type(e).__name__}")
"""


def _ask(net, host, addr, timeout_s=2.0) -> str:
    return net.run(host, [sys.executable, "-c", CLIENT, addr, str(timeout_s)], timeout=30).stdout.strip()


def test_hosts_talk_over_their_link_and_a_cut_link_carries_nothing(netns):
    gs, a1 = netns.host("gs"), netns.host("a1")
    link = netns.link(gs, a1)
    server = netns.popen(gs, [sys.executable, "-c", SERVER, gs.addr(link)], stdout=subprocess.PIPE, text=True)
    assert server.stdout.readline().strip() == "listening"
    assert _ask(netns, a1, gs.addr(link)) == "PING"
    # the address exists only inside the namespaces: no interface of the root namespace has it, and
    # a host that is not on the link (loopback only) cannot reach it (asked from a namespace: from
    # the root one, a default route would send the probe out to the real network)
    root = subprocess.run(["ip", "-o", "addr", "show"], capture_output=True, text=True, timeout=30, check=True)
    assert f" {gs.addr(link)}/" not in root.stdout
    outside = netns.host("out")
    assert _ask(netns, outside, gs.addr(link), 1.0).startswith("failed")
    netns.link_down(link.name)
    assert _ask(netns, a1, gs.addr(link), 1.0).startswith("failed")
    netns.link_up(link.name)
    assert _ask(netns, a1, gs.addr(link), 5.0) == "PING"


def test_close_removes_namespaces_and_processes_even_after_a_failure():
    from tests.netns import unavailable

    if unavailable():
        pytest.skip(unavailable())
    with pytest.raises(ZeroDivisionError):
        with Net() as net:
            a, b = net.host("a"), net.host("b")
            net.link(a, b)
            p = net.popen(a, [sys.executable, "-c", "import time; time.sleep(600)"])
            assert sorted(net.exists()) == sorted([a.name, b.name])
            1 / 0
    assert net.exists() == []
    assert p.poll() is not None
    links = subprocess.run(["ip", "-o", "link"], capture_output=True, text=True).stdout
    assert net.tag not in links
