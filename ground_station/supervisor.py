"""Child-process ownership for ``run``: every process started has an owner that ends it.

A child that exits early is reported with the tail of its stderr; ``close``
sends SIGTERM, waits, then SIGKILLs, so no run leaves orphans, also on Ctrl-C.

A child that flies vehicles (an agent, started with ``vehicle_ids``) is different: when it
dies, :meth:`Supervisor.check` hands its vehicle ids to the one hook ``on_lost(ids, reason)``
instead of failing the run, and the mission goes on without them. Any process that hosts
agents (one per process today, several later) reports its vehicles the same way.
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

log = logging.getLogger(__name__)

__all__ = ["Child", "Supervisor", "ChildFailed"]


class ChildFailed(RuntimeError):
    """A supervised child exited unexpectedly."""


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log_path: Path
    expected_exit: bool = False
    tail: deque = field(default_factory=lambda: deque(maxlen=20))
    vehicle_ids: tuple[int, ...] = ()
    """The vehicles this child flies: its death is a lost vehicle, not a failed run."""
    lost_reported: bool = False

    def stderr_tail(self) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return " | ".join(lines[-3:])


class Supervisor:
    def __init__(self, log_dir: Path, on_lost=None):
        self.log_dir = Path(log_dir)
        self.on_lost = on_lost
        """``on_lost(vehicle_ids, reason)``: the hook for a dead child that flies vehicles
        (None: such a death fails the run like any other). It may raise :class:`ChildFailed`."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.children: list[Child] = []
        self._lock = threading.Lock()

    def start(self, name: str, argv: list[str], env: dict | None = None, vehicle_ids=()) -> Child:
        log_path = self.log_dir / f"{name}.log"
        f = log_path.open("wb")
        full_env = dict(os.environ)
        full_env.setdefault("MAVLINK20", "1")
        full_env["PYTHONUNBUFFERED"] = "1"
        if env:
            full_env.update(env)
        proc = subprocess.Popen(
            [sys.executable, *argv],
            stdout=f,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=full_env,
            start_new_session=True,  # Ctrl-C reaches us; we end the children ourselves
        )
        f.close()
        child = Child(name, proc, log_path, vehicle_ids=tuple(vehicle_ids))
        with self._lock:
            self.children.append(child)
        log.info("started %s (pid %d): %s", name, proc.pid, " ".join(argv))
        return child

    def check(self) -> None:
        """Raise :class:`ChildFailed` if a child exited that was not expected to; a child that
        flies vehicles goes to ``on_lost`` instead (once)."""
        for c in self.children:
            rc = c.proc.poll()
            if rc is not None and not (c.expected_exit and rc == 0):
                if c.vehicle_ids and self.on_lost is not None and not c.expected_exit:
                    if not c.lost_reported:
                        c.lost_reported = True
                        tail = c.stderr_tail()
                        self.on_lost(list(c.vehicle_ids), f"{c.name} exited with code {rc}"
                                     + (f": {tail}" if tail and rc > 0 else ""))
                    continue
                raise ChildFailed(f"{c.name} exited with code {rc}: {c.stderr_tail() or '(no output)'}")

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
        alive = [c for c in self.children if c.proc.poll() is None]
        for c in alive:
            try:
                os.killpg(c.proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + grace_s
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
