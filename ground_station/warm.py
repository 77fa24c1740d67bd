"""Warm child processes: ``run``'s agent host and mock-autopilot bridge, started before ``run``
knows their arguments, so that their imports overlap its own.

A lockstep paper case spends about a second of its start-up on the imports of three
interpreters: the ground station's (the config schema, Zenoh, the plume), then, once it has
read the config and started its router, the agent host's and the bridge's (pydantic, numpy,
Zenoh and pymavlink, about 0.5 s of CPU each). :class:`WarmPool` starts ``python -m onboard
--warm`` and ``python -m sim_bridge --warm`` first of all: each imports what it will need and
waits on its stdin (:func:`sprayswarm.process.warm_argv`). The supervisor hands a warm process
its arguments, environment and log file when it would have started a cold one
(:meth:`ground_station.supervisor.Supervisor.start`), and starts a cold one where none is left.
A warm process that nobody needed reads the end of its stdin and exits.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Mapping

from sprayswarm.process import WARM_FLAG

from .supervisor import child_env

__all__ = ["WarmPool", "RUN_WARM", "start_early", "take_early", "discard_early"]

RUN_WARM = {"onboard": 1, "sim_bridge": 1}
"""What ``run`` starts warm before it reads its config: a paper case needs one agent host and one
bridge (once it has read the config it tops up: ``cli._top_up_warm``)."""

_early: "WarmPool | None" = None  # the pool start_early made, until take_early hands it out


def run_label(out) -> tuple[str, str]:
    """What ``ps`` shows after a warm process's flag in a ``run`` into ``out``."""
    from pathlib import Path

    return ("for", str(Path(out).absolute()))


def _out_of(argv: list[str]) -> str | None:
    """``--out``'s value in ``argv`` (``--out X`` or ``--out=X``), or None."""
    for i, a in enumerate(argv):
        if a == "--out" and i + 1 < len(argv):
            return argv[i + 1]
        if a.startswith("--out="):
            return a[len("--out="):]
    return None


def start_early(argv: list[str]) -> None:
    """Start ``run``'s warm children now, if ``argv`` is a ``run`` command with an ``--out``
    (``python -m ground_station``'s first steps, after :func:`~.figure_worker.fork_early`):
    before this process imports the schema, Zenoh and numpy, which took a fifth of a second
    first. :func:`take_early` hands the pool to ``run``; one a spelling here missed (an
    abbreviated ``--ou``) is simply not started early."""
    global _early
    if argv[:1] != ["run"] or any(a in ("-h", "--help") for a in argv):
        return
    out = _out_of(argv)
    if out is not None:
        _early = WarmPool(RUN_WARM, label=run_label(out))


def take_early(label: tuple[str, ...]) -> "WarmPool | None":
    """The pool :func:`start_early` made, if its label is ``label`` (once); else None."""
    global _early
    w, _early = _early, None
    if w is not None and w._label != tuple(label):
        w.close()
        return None
    return w


def discard_early() -> None:
    """End the pool :func:`start_early` made if nothing took it (a usage error)."""
    global _early
    w, _early = _early, None
    if w is not None:
        w.close()


class WarmPool:
    """``counts[module]`` warm ``python -m module --warm *label`` processes (``onboard``,
    ``sim_bridge``); ``label``: what ``ps`` shows after the flag (``run``: ``for OUT_DIR``)."""

    def __init__(self, counts: Mapping[str, int], label: tuple[str, ...] = ()):
        self._idle: dict[str, list[subprocess.Popen]] = {}
        self._label = tuple(label)
        self._started: dict[str, int] = {}
        for module, n in counts.items():
            self.top_up(module, n)

    def top_up(self, module: str, n: int) -> None:
        """Start warm ``module`` processes until ``n`` have been started in all (a run that has
        read its config and needs more agent hosts than it guessed)."""
        env = child_env()
        while self._started.get(module, 0) < n:
            proc = subprocess.Popen([sys.executable, "-m", module, WARM_FLAG, *self._label], stdin=subprocess.PIPE,
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
                                    start_new_session=True)
            self._idle.setdefault(module, []).append(proc)
            self._started[module] = self._started.get(module, 0) + 1

    def take(self, argv: list[str], env: Mapping[str, str], log_path) -> subprocess.Popen | None:
        """A warm process running ``python *argv`` (``argv`` starts ``-m MODULE``) with ``env``,
        its output to ``log_path``; None if none of that module is left alive (start a cold one)."""
        if len(argv) < 2 or argv[0] != "-m":
            return None
        idle = self._idle.get(argv[1], [])
        while idle:
            proc = idle.pop(0)
            if proc.poll() is not None:  # it died while it waited: its imports failed, or it was killed
                continue
            job = json.dumps({"argv": list(argv[2:]), "env": dict(env), "log": str(log_path)})
            try:
                proc.stdin.write(job.encode() + b"\n")
                proc.stdin.close()
            except OSError:
                proc.wait()
                continue
            return proc
        return None

    def close(self) -> None:
        """End the warm processes nobody took: one still importing is stopped (SIGTERM: it holds
        nothing yet, and a run that failed early need not wait for it), one waiting reads the
        end of its stdin and exits."""
        procs = [p for idle in self._idle.values() for p in idle]
        self._idle = {}
        for proc in procs:
            try:
                proc.stdin.close()
            except OSError:
                pass
            if proc.poll() is None:
                proc.terminate()
        for proc in procs:
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()

    def __enter__(self) -> "WarmPool":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
