"""Figures rendered in forked children, so matplotlib's import overlaps the mission.

``sim`` and ``run`` spend as much time on their four PNG figures as on a 10 s paper case:
importing matplotlib takes about 0.3 s and drawing about 0.1 s a figure. A
:class:`FigureWorker` made at the start of a command forks ``n`` children at once; each imports
:mod:`ground_station.figures` while the parent simulates, then waits for the run's data on a
pipe and draws its share of the figures, so on two cores the figures cost about a
figure's drawing after the mission ends.

Forking is safe only in a process with one thread: where ``os.fork`` is missing, or other
threads are running (a test runner, an embedding application), or a child died, the
figures are drawn in this process as before. A child that fails reports its one-line error
and the parent raises it; a parent that dies closes the pipe and its children exit.
"""

from __future__ import annotations

import os
import pickle
import signal
import struct
import threading
from pathlib import Path

__all__ = ["FigureWorker"]

_LEN = struct.Struct("!Q")


def _read_exact(fd: int, n: int) -> bytes:
    chunks, left = [], n
    while left:
        b = os.read(fd, min(left, 1 << 20))
        if not b:
            raise EOFError
        chunks.append(b)
        left -= len(b)
    return b"".join(chunks)


def _send(fd: int, obj) -> None:
    payload = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    view = memoryview(_LEN.pack(len(payload)) + payload)
    while view:
        view = view[os.write(fd, view):]


def _recv(fd: int):
    (n,) = _LEN.unpack(_read_exact(fd, _LEN.size))
    return pickle.loads(_read_exact(fd, n))


def _child(job_r: int, done_w: int) -> None:
    """A child's life: import matplotlib, wait for (data, out, names), draw, report."""
    code = 0
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
        from . import figures

        try:
            data, out, names = _recv(job_r)
        except EOFError:  # the parent finished without figures, or died
            return
        try:
            _send(done_w, ("ok", [str(p) for p in figures.write_figures(data, out, names)]))
        except Exception as e:  # noqa: BLE001 - reported to the parent as one line
            _send(done_w, ("error", f"{type(e).__name__}: {e}"))
    except BaseException:  # noqa: BLE001 - nothing may escape into the parent's code
        code = 1
    finally:
        os._exit(code)


class FigureWorker:
    """``n`` forked figure renderers (see the module docstring). Use :meth:`render` once, or
    :meth:`close` to let them go without figures."""

    def __init__(self, n: int = 2):
        self._kids: list[tuple[int, int, int]] = []  # (pid, job_w, done_r)
        if not hasattr(os, "fork") or threading.active_count() > 1 or n < 1:
            return
        for _ in range(n):
            job_r, job_w = os.pipe()
            done_r, done_w = os.pipe()
            pid = os.fork()
            if pid == 0:  # pragma: no cover - the child (measured by the end-to-end tests)
                os.close(job_w)
                os.close(done_r)
                for _, w, r in self._kids:
                    os.close(w)
                    os.close(r)
                _child(job_r, done_w)
            os.close(job_r)
            os.close(done_w)
            self._kids.append((pid, job_w, done_r))

    @property
    def forked(self) -> int:
        """How many children are rendering (0: figures are drawn in this process)."""
        return len(self._kids)

    def render(self, data, out: Path) -> list[Path]:
        """Draw every figure of ``data`` into ``out``; returns their paths in
        :data:`ground_station.figures.FIGURES` order."""
        from .figures import FIGURES, write_figures

        out = Path(out)
        names = list(FIGURES)
        if not self._kids:
            return write_figures(data, out)
        shares = [names[i::len(self._kids)] for i in range(len(self._kids))]
        lost: list[str] = []
        try:
            sent = []
            for (_, job_w, done_r), share in zip(self._kids, shares):
                try:
                    _send(job_w, (data, out, share))
                    sent.append((done_r, share))
                except OSError:  # the child is gone: its share is drawn here
                    lost += share
                finally:
                    os.close(job_w)
            for done_r, share in sent:
                try:
                    status, detail = _recv(done_r)
                except (EOFError, OSError):
                    lost += share
                    continue
                if status != "ok":
                    raise RuntimeError(f"figures {', '.join(share)} in {out}: {detail}")
        finally:
            self._reap()
        if lost:  # a child died (killed, out of memory): draw its share here
            write_figures(data, out, lost)
        return [out / n for n in names]

    def close(self) -> None:
        """Let the children go without figures (they exit on the closed pipe)."""
        for _, job_w, _ in self._kids:
            os.close(job_w)
        self._reap()

    def _reap(self) -> None:
        for pid, _, done_r in self._kids:
            try:
                os.close(done_r)
            except OSError:
                pass
            try:
                os.waitpid(pid, 0)
            except ChildProcessError:
                pass
        self._kids = []
