"""Child-process ownership for ``run``: every process started has an owner that ends it.

A child that exits early is reported with the tail of its stderr; ``close``
sends SIGTERM, waits, then SIGKILLs, so no run leaves orphans, also on Ctrl-C.

A child that holds vehicles (an agent process: one agent, or an agent host with several)
is started with their ids. Its exit, whenever it was not expected, is the loss of each of
those vehicles, and goes to one hook, ``on_lost(child, vehicles, reason)``, instead of
failing the run (``run`` hands them to :meth:`ground_station.lost.LostVehicles.lose`: the
mission goes on without them); a child without vehicles (the mock autopilots' bridge) that
exits raises :class:`ChildFailed`.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from sprayswarm.process import PARENT_ENV

log = logging.getLogger(__name__)

__all__ = ["Child", "Supervisor", "ChildFailed", "RunFailed", "child_env"]


def child_env(extra: dict | None = None) -> dict[str, str]:
    """The environment ``run`` starts every child with: this one's, MAVLink 2, unbuffered
    output, and this process's pid (the child stops if it is killed outright), then ``extra``."""
    env = dict(os.environ)
    env.setdefault("MAVLINK20", "1")  # (pymavlink reads it when it is imported)
    env["PYTHONUNBUFFERED"] = "1"
    env[PARENT_ENV] = str(os.getpid())
    if extra:
        env.update(extra)
    return env


class ChildFailed(RuntimeError):
    """A supervised child exited unexpectedly."""


class RunFailed(RuntimeError):
    """The distributed run could not complete (a child failed, a timeout). One line. (Here, with
    the children, rather than in ``mission_run``: the CLI catches it without importing Zenoh,
    numpy and the plume before ``run``'s warm children start.)"""


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log_path: Path
    expected_exit: bool = False
    tail: deque = field(default_factory=lambda: deque(maxlen=20))
    vehicles: tuple[int, ...] = ()
    """The vehicles whose agents this process holds (empty: it holds none)."""
    reported: bool = False
    alive_wall: float = field(default_factory=time.time)
    """The wall time (``time.time()``) :meth:`Supervisor.check` last saw it running: it died after."""

    def stderr_tail(self) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return " | ".join(lines[-3:])


def _terminate(children) -> None:
    """SIGTERM to each child's process group (one that has gone already is passed over)."""
    for c in children:
        try:
            os.killpg(c.proc.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass


class Supervisor:
    def __init__(self, log_dir: Path, on_lost=None, warm=None):
        self.log_dir = Path(log_dir)
        self.warm = warm
        """A :class:`~ground_station.warm.WarmPool` whose processes :meth:`start` hands out
        first (None: every child starts cold)."""
        self.on_lost = on_lost
        """``on_lost(child, vehicles, reason)``: the vehicles of ``child`` were lost (it exited);
        None: such an exit fails the run like any other. It may raise :class:`ChildFailed`."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.children: list[Child] = []
        self._lock = threading.Lock()

    def start(self, name: str, argv: list[str], env: dict | None = None, vehicles: tuple[int, ...] = ()) -> Child:
        log_path = self.log_dir / f"{name}.log"
        full_env = child_env(env)
        proc = None
        how = "handed to a warm process"
        # (a warm child imported with this process's environment: one asked for with its own
        # variables starts cold, as they may be read at import time)
        if self.warm is not None and not env:
            log_path.open("wb").close()  # there from the start (the warm child opens it itself)
            proc = self.warm.take(argv, full_env, log_path)
        if proc is None:
            how = "started"
            with log_path.open("wb") as f:
                proc = subprocess.Popen(
                    [sys.executable, *argv],
                    stdout=f,
                    stderr=subprocess.STDOUT,
                    stdin=subprocess.DEVNULL,
                    env=full_env,
                    start_new_session=True,  # Ctrl-C reaches us; we end the children ourselves
                )
        child = Child(name, proc, log_path, vehicles=tuple(vehicles))
        with self._lock:
            self.children.append(child)
        log.info("%s %s (pid %d): %s", how, name, proc.pid, " ".join(argv))
        return child

    def dump_stacks(self, vehicles, settle_s: float = 0.5) -> list[str]:
        """Ask the live children holding any of ``vehicles`` to write their threads' stacks to
        their logs (``SIGUSR1``: ``onboard`` registers :mod:`faulthandler` on it and goes on);
        returns their names. For a start-up that timed out: what each agent was waiting on."""
        want = set(vehicles)
        names = []
        for c in self.children:
            if want & set(c.vehicles) and c.proc.poll() is None:
                try:
                    os.kill(c.proc.pid, signal.SIGUSR1)
                    names.append(c.name)
                except OSError:  # gone meanwhile
                    pass
        if names:
            time.sleep(settle_s)  # (faulthandler writes at once; the log file is the child's stderr)
        return names

    def check(self) -> None:
        """Report every child that exited and was not expected to: the loss of its vehicles
        (``on_lost``), or :class:`ChildFailed` for one without vehicles."""
        now = time.time()
        for c in self.children:
            rc = c.proc.poll()
            if rc is None:
                c.alive_wall = now
            elif not (c.expected_exit and rc == 0) and not c.reported:
                self.lost(c)

    def lost(self, c: Child) -> None:
        """``c`` has ended with a failure: hand its vehicles to ``on_lost`` (once). The reason
        carries the tail of its stderr unless a signal ended it (then the tail is not why)."""
        rc = c.proc.returncode
        tail = c.stderr_tail()
        if not (c.vehicles and self.on_lost):
            raise ChildFailed(f"{c.name} exited with code {rc}: {tail or '(no output)'}")
        c.reported = True
        self.on_lost(c, c.vehicles, f"exited with code {rc}" + (f": {tail}" if tail and rc > 0 else ""))

    def wait_exit(self, children: list[Child], timeout_s: float) -> list[Child]:
        """Wait for ``children`` to exit by themselves; return those still running."""
        for c in children:
            c.expected_exit = True
        from sprayswarm.process import check_stop

        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if all(c.proc.poll() is not None for c in children):
                break
            check_stop()
            time.sleep(0.05)
        return [c for c in children if c.proc.poll() is None]

    def close(self, grace_s: float = 5.0) -> None:
        """Stop every child still running: SIGTERM, then SIGKILL after ``grace_s``. The children
        that hold vehicles (agents) go first, and the others (the mock autopilots) once they are
        gone or their time is half up: an agent's last act is its pump's stop, which waits for
        its autopilot's acknowledgement. Stopped together, an interrupted take-off's agents
        retried it against mocks already gone and were killed at the deadline."""
        alive = [c for c in self.children if c.proc.poll() is None]
        deadline = time.monotonic() + grace_s
        agents = [c for c in alive if c.vehicles]
        _terminate(agents)
        half = time.monotonic() + grace_s / 2
        while agents and time.monotonic() < half and any(c.proc.poll() is None for c in agents):
            time.sleep(0.02)
        _terminate([c for c in alive if not c.vehicles])
        for c in alive:
            try:
                c.proc.wait(timeout=max(0.05, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop on SIGTERM; killing", c.name)
                try:
                    os.killpg(c.proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                c.proc.wait(timeout=5)

    def __enter__(self) -> "Supervisor":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
