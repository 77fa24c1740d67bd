"""Several hosts on one machine, for tests: Linux network namespaces joined by veth pairs.

A :class:`Net` owns everything it makes: its namespaces (each with loopback up), the veth
pairs between them, and every process started inside one. :meth:`Net.close` (also on
``with`` exit, and from a pytest finaliser) ends those processes and deletes the
namespaces, which removes their veth pairs with them, even when the test failed.

Names carry a tag unique to the ``Net`` (process id and a counter), so tests running in
parallel never collide. Addresses come from 198.18.0.0/15, the range set aside for network
benchmark tests (RFC 2544), and exist only on interfaces inside these namespaces: traffic
to them never leaves the namespaces a test made.

Creating namespaces needs root (``CAP_SYS_ADMIN``) and ``ip``; :func:`unavailable` says
why not, for ``pytest.skip``. Issue 11's cut-network tests reuse :meth:`Net.link_down` and
:meth:`Net.link_up` (``ip link set DEV down`` on one end, which takes the pair's carrier down; this kernel has
no netem).

    with Net() as net:
        gs, a1 = net.host("gs"), net.host("a1")
        link = net.link(gs, a1)          # gs.addr(link), a1.addr(link): 198.18.x.1 / .2
        p = net.popen(a1, [sys.executable, "-m", "onboard", ...])
        net.link_down(link.name); net.link_up(link.name)
"""

from __future__ import annotations

import itertools
import os
import secrets
import shutil
import signal
import subprocess
import time
from dataclasses import dataclass, field

__all__ = ["Net", "Host", "Link", "unavailable"]

_COUNTER = itertools.count()


def unavailable() -> str | None:
    """Why namespaces cannot be made here (for ``pytest.skip``), or None."""
    if os.geteuid() != 0:
        return "network namespaces need root (ip netns add); not root here"
    if shutil.which("ip") is None:
        return "network namespaces need the ip command (iproute2), which is not installed"
    return None


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if check and r.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {r.stderr.strip() or r.returncode}")
    return r


@dataclass
class Host:
    """One network namespace: ``name`` is the namespace, ``label`` the test's name for it."""

    label: str
    name: str
    addrs: dict[str, str] = field(default_factory=dict)  # link name -> this host's address on it

    def addr(self, link: "Link | str") -> str:
        return self.addrs[link.name if isinstance(link, Link) else link]


@dataclass
class Link:
    """A veth pair between two hosts: ``name`` is the link, ``ends`` (host, device) pairs."""

    name: str
    ends: tuple[tuple[Host, str], tuple[Host, str]]
    subnet: str


class Net:
    """Namespaces, veth links and processes, all removed by :meth:`close`."""

    def __init__(self, tag: str | None = None):
        reason = unavailable()
        if reason:
            raise RuntimeError(reason)
        n = next(_COUNTER)
        # random, not the pid: pid % 100000 repeats across parallel workers, and device names are
        # made in the root namespace, where a clash fails the link ("File exists")
        self.tag = tag or f"s{secrets.token_hex(3)}{n}"
        self.hosts: dict[str, Host] = {}
        self.links: dict[str, Link] = {}
        self.procs: list[subprocess.Popen] = []
        # a /24 per link in 198.18.0.0/15, picked by tag so parallel tests rarely share one
        # (and a shared one would still be harmless: every namespace is its own network)
        self._subnets = ((198, 18 + (i // 256) % 2, i % 256) for i in itertools.count((os.getpid() * 7 + n * 31) % 512))
        self._closed = False

    # ------------------------------------------------------------------ topology
    def host(self, label: str) -> Host:
        """A new namespace with loopback up."""
        name = f"{self.tag}-{label}"
        _ip("netns", "add", name)
        h = Host(label, name)
        self.hosts[label] = h
        _ip("-n", name, "link", "set", "lo", "up")
        return h

    def link(self, a: Host, b: Host, name: str | None = None) -> Link:
        """A veth pair between ``a`` (address .1) and ``b`` (.2) on a /24 of their own."""
        name = name or f"{a.label}{b.label}"
        dev_a, dev_b = self._dev(name, "a"), self._dev(name, "b")
        _ip("link", "add", dev_a, "type", "veth", "peer", "name", dev_b)
        o = next(self._subnets)
        subnet = f"{o[0]}.{o[1]}.{o[2]}"
        try:
            for host, dev, last in ((a, dev_a, 1), (b, dev_b, 2)):
                _ip("link", "set", dev, "netns", host.name)
                _ip("-n", host.name, "addr", "add", f"{subnet}.{last}/24", "dev", dev)
                _ip("-n", host.name, "link", "set", dev, "up")
                host.addrs[name] = f"{subnet}.{last}"
        except RuntimeError:
            _ip("link", "del", dev_a, check=False)  # a pair still in the root namespace
            raise
        link = Link(name, ((a, dev_a), (b, dev_b)), f"{subnet}.0/24")
        self.links[name] = link
        return link

    def route(self, host: Host, via: Host, link: Link, dest: Link) -> None:
        """On ``host``, reach ``dest``'s subnet through ``via``'s address on ``link`` (the
        hosts in between must forward: :meth:`forward`)."""
        _ip("-n", host.name, "route", "add", dest.subnet, "via", via.addr(link))

    def forward(self, host: Host) -> None:
        """Let ``host`` route between its links (IPv4 forwarding in its namespace only)."""
        self.run(host, ["sysctl", "-q", "-w", "net.ipv4.ip_forward=1"], check=True)

    def _dev(self, name: str, side: str) -> str:
        dev = f"{self.tag}{name}{side}"
        if len(dev) > 15:  # IFNAMSIZ - 1
            dev = f"{self.tag[-8:]}{abs(hash(name)) % 10000}{side}"[-15:]
        return dev

    # ------------------------------------------------------------------ links up and down
    def link_down(self, name: str) -> None:
        """Cut link ``name``: one ``ip`` command sets its first veth end down, and the peer
        loses its carrier with it, so nothing passes either way from that moment."""
        host, dev = self.links[name].ends[0]
        _ip("-n", host.name, "link", "set", dev, "down")

    def link_up(self, name: str) -> None:
        """Restore link ``name`` (its addresses stay; routes through it come back with it): the
        end :meth:`link_down` set down comes up, and the pair's carrier with it."""
        host, dev = self.links[name].ends[0]
        _ip("-n", host.name, "link", "set", dev, "up")

    # ------------------------------------------------------------------ processes
    def _argv(self, host: Host, argv: list[str]) -> list[str]:
        return ["ip", "netns", "exec", host.name, *argv]

    def popen(self, host: Host, argv: list[str], **kw) -> subprocess.Popen:
        """Start ``argv`` inside ``host``; :meth:`close` ends it (its whole process group)."""
        kw.setdefault("start_new_session", True)
        p = subprocess.Popen(self._argv(host, argv), **kw)
        self.procs.append(p)
        return p

    def run(self, host: Host, argv: list[str], timeout: float = 60, check: bool = False,
            **kw) -> subprocess.CompletedProcess:
        """Run ``argv`` inside ``host`` to completion."""
        kw.setdefault("capture_output", True)
        kw.setdefault("text", True)
        r = subprocess.run(self._argv(host, argv), timeout=timeout, **kw)
        if check and r.returncode != 0:
            raise RuntimeError(f"{' '.join(argv)} in {host.label}: exit {r.returncode}: {r.stderr}")
        return r

    # ------------------------------------------------------------------ cleanup
    def close(self, grace_s: float = 5.0) -> None:
        if self._closed:
            return
        self._closed = True
        alive = [p for p in self.procs if p.poll() is None]
        for p in alive:
            _signal_group(p, signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for p in alive:
            try:
                p.wait(timeout=max(0.05, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                _signal_group(p, signal.SIGKILL)
                p.wait(timeout=5)
        for h in self.hosts.values():
            # anything still inside (a grandchild that left its group) goes with the namespace
            pids = _ip("netns", "pids", h.name, check=False).stdout.split()
            for pid in pids:
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except (ProcessLookupError, ValueError):
                    pass
            _ip("netns", "del", h.name, check=False)  # removes its ends of every veth pair

    def __enter__(self) -> "Net":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def exists(self) -> list[str]:
        """The namespaces of this Net still present (empty after :meth:`close`)."""
        listed = _ip("netns", "list", check=False).stdout.split()
        return [h.name for h in self.hosts.values() if h.name in listed]


def _signal_group(p: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(p.pid, sig)
    except ProcessLookupError:
        pass
