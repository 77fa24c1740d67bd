"""Figures rendered in forked children, so matplotlib's import overlaps the mission.

``sim`` and ``run`` spend as much time on their four PNG figures as on a 10 s paper case:
importing matplotlib takes about 0.45 s and drawing 0.08-0.15 s a figure. A
:class:`FigureWorker` made at the start of a command forks one child at once. That child
imports :mod:`ground_station.figures` and draws a small figure that it throws away (fonts,
text layout and the PNG writer are then loaded), while the parent simulates; then it forks
the other renderers, which share its imported matplotlib and pay nothing for it. Every
renderer waits for the run's data on a pipe and draws its share of the figures, so on two
cores the figures cost about two figures' drawing after the mission ends, and one
matplotlib import in all. The parent hands the data over (:meth:`FigureWorker.submit`) before
it writes its other outputs, and collects the figures after.

The figures can be built ahead of the data: :meth:`FigureWorker.prepare` hands the first
renderer the run's :class:`~ground_station.figures.Frame` as soon as the mission is loaded, and
once it has matplotlib it builds its share and draws it once, data-less, while the mission runs
(stopping as soon as the data waits), so that after the mission only the last draw is left.
``python -m ground_station sim`` forks its renderers before it imports anything else
(:func:`fork_early`, :func:`take`), so that their import ends before the mission does.

``run`` makes its worker with ``hold=True``: the first renderer forks at once (before any
thread starts) but waits for :meth:`FigureWorker.release` to import matplotlib. ``run`` releases
it once every agent has connected, so the import (about 0.5 s of CPU) fills the take-off, when
the processes mostly wait on the vehicles' clock, instead of competing on two cores with the
agent hosts' and the mock autopilots' own imports (their start-up is ``run``'s critical path).

Forking is safe only in a process with one thread: where ``os.fork`` is missing, or other
threads are running (a test runner, an embedding application), or a renderer died, the
figures are drawn in this process as before. A renderer that fails reports its one-line error
and the parent raises it; a parent that dies closes the pipes and the renderers exit.
"""

from __future__ import annotations

import os
import pickle
import signal
import struct
import threading
from pathlib import Path

__all__ = ["FigureWorker", "discard_early", "fork_early", "take"]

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


_PIPE_BYTES = 1 << 20
"""The job pipes' capacity asked for (Linux's limit for an unprivileged process): a paper case's
data (about 120 kB) then goes in at once, and the parent writes its files while a renderer
finishes the figure it was drawing ahead, instead of waiting for it to read."""


def _widen(fd: int) -> None:
    import fcntl

    try:
        fcntl.fcntl(fd, getattr(fcntl, "F_SETPIPE_SZ", 1031), _PIPE_BYTES)
    except OSError:  # not Linux, or a lower limit: the parent's write waits for the reader, as before
        pass


def _pending(fd: int) -> bool:
    """Whether ``fd`` has bytes to read now."""
    import select

    return bool(select.select([fd], [], [], 0)[0])


def _serve(job_r: int, done_w: int) -> None:
    """A renderer's life once matplotlib is imported: say its pid, then serve messages until the
    pipe closes (the parent is done, went on without figures, or died). ("frame", frame,
    share): build that share of the next run's figures and draw them once, data-less, unless
    the data is already waiting. ("job", data, out, names): draw, report. ("overlay", runs,
    path): the compare command's overlay, report. A worker made ``reusable`` sends several runs
    down the same pipe; the others send one."""
    from . import figures

    _send(done_w, ("pid", os.getpid()))
    prepared = None
    while True:
        try:
            msg = _recv(job_r)
        except EOFError:  # the parent finished (or without figures), or died
            return
        try:
            if msg[0] == "frame":
                _, frame, share = msg
                prepared = figures.Prepared(frame, share)
                ahead = prepared.draw(until=lambda: _pending(job_r))  # only while the data is not there yet
                _send(done_w, ("ahead", ahead))
                continue
            if msg[0] == "overlay":
                _, runs, path = msg
                _send(done_w, ("ok", [str(figures.overlay_pollutant(runs, path))]))
                continue
            _, data, out, names = msg
            if prepared is None or prepared.names != list(names):  # (another frame: write builds anew)
                prepared = figures.Prepared(figures.Frame.of(data), names)
            paths = prepared.write(data, out)
            prepared = None
            _send(done_w, ("ok", [str(p) for p in paths]))
        except OSError:  # the parent's end is gone
            return
        except Exception as e:  # noqa: BLE001 - reported to the parent as one line
            prepared = None
            _send(done_w, ("error", f"{type(e).__name__}: {e}"))


STOPPED = 143
"""The first renderer's exit code when :meth:`FigureWorker.close` stopped it (128 + SIGTERM)."""


def _first_child(ends: list[tuple[int, int]], go_r: int | None = None) -> None:
    """The first renderer: (with ``go_r``: once a byte arrives on it; its end of file: exit) import
    and warm matplotlib, fork the others from here (they share the import), serve share 0,
    wait for the others, exit."""
    code = 0
    kids: list[int] = []

    def stop(signum, frame) -> None:  # close() without a job: no figures, and no waiting for an import
        for pid in kids:
            try:
                os.kill(pid, signal.SIGKILL)  # idle renderers: they hold nothing
                os.waitpid(pid, 0)
            except (ProcessLookupError, ChildProcessError):
                pass
        os._exit(STOPPED)

    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
        signal.signal(signal.SIGTERM, stop)
        if go_r is not None:
            go = os.read(go_r, 1)
            os.close(go_r)
            if not go:  # closed unreleased: the parent went on without figures, or died
                return
        from . import figures

        figures.warm_up()
        for i in range(1, len(ends)):
            # SIGTERM waits until the new renderer is in `kids`, so that stop() ends it too
            mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
            pid = os.fork()
            if pid == 0:  # pragma: no cover - a renderer (measured by the end-to-end tests)
                signal.signal(signal.SIGTERM, signal.SIG_DFL)
                signal.pthread_sigmask(signal.SIG_SETMASK, mask)
                mine = ends[i]
                for r, w in ends[i + 1:] + [ends[0]]:
                    os.close(r)
                    os.close(w)
                try:
                    _serve(*mine)
                finally:
                    os._exit(0)
            kids.append(pid)
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)
            os.close(ends[i][0])
            os.close(ends[i][1])
        _serve(*ends[0])
        for pid in kids:
            os.waitpid(pid, 0)
    except BaseException:  # noqa: BLE001 - nothing may escape into the parent's code
        code = 1
    finally:
        os._exit(code)


_early: "FigureWorker | None" = None  # the renderers fork_early made, until take() hands them out


def fork_early(argv: list[str]) -> None:
    """Fork the renderers now, before anything else is imported, if ``argv`` is a ``sim``
    command (``python -m ground_station``'s first step). Its matplotlib import (half a second
    of CPU) then starts at once, on the core the parent's own imports leave free, and ends
    before the mission does, so the first renderer has time to build and draw its figures ahead
    (:meth:`FigureWorker.prepare`). Forked a quarter of a second later, after the parent's imports,
    it finished its import only as the paper case's mission ended. ``run``'s are forked held
    (they import once its agents connect), and first, so that the warm children started right
    after them (:func:`ground_station.warm.start_early`) do not leave their pipes in a renderer.
    ``compare`` and ``demo`` fork one reusable worker, which draws every mission's figures
    while the next mission flies. Anything else (the other commands, ``--help``) forks
    nothing; :func:`take` hands the renderers out."""
    global _early
    if argv[:1] in (["sim"], ["run"], ["compare"], ["demo"]) and not any(a in ("-h", "--help") for a in argv):
        # run's are held until its agents connect (see run)
        _early = FigureWorker(hold=argv[0] == "run", reusable=argv[0] in ("compare", "demo"))


def take(hold: bool = False, reusable: bool = False) -> "FigureWorker":
    """The renderers :func:`fork_early` made (once) if they are ``hold``-ing and ``reusable`` as
    asked, else a new :class:`FigureWorker`."""
    global _early
    w, _early = _early, None
    if w is not None and w.held == hold and w.reusable == reusable:
        return w
    if w is not None:
        w.close()
    return FigureWorker(hold=hold, reusable=reusable)


def discard_early() -> None:
    """Stop the renderers :func:`fork_early` made if nothing took them (a usage error): the first
    is still importing or waiting, holds nothing, and is not left behind for half a second."""
    global _early
    w, _early = _early, None
    if w is not None:
        w.close()  # (never submitted: it stops them at once)


class FigureWorker:
    """``n`` forked figure renderers (see the module docstring). Use :meth:`render` (or
    :meth:`submit` then :meth:`collect`) once, or :meth:`close` to let them go without
    figures. A ``reusable`` worker draws one run after another (``compare``, ``demo``) and
    is closed at the end: :meth:`submit` first collects the run before it, if nobody did, so
    the caller may fly the next mission while the renderers draw the last one."""

    def __init__(self, n: int = 2, hold: bool = False, reusable: bool = False):
        """``hold``: the renderers import matplotlib only after :meth:`release` (or
        :meth:`submit`, or :meth:`close`)."""
        self._go: int | None = None  # the write end of the first renderer's go pipe (hold)
        self._kids: list[tuple[int, int]] = []  # (job_w, done_r) per renderer
        self._first: int | None = None  # the first renderer's pid (the others are its children)
        self._pids: list[int | None] = []
        self._sent: list[tuple[int, list[str]]] | None = None  # (renderer, its share) handed over
        self._lost: list[str] = []  # figures whose renderer is gone: drawn here
        self._job: tuple | None = None  # the run submitted and not yet collected
        self._framed = False  # prepare handed the first renderer a frame for the next run
        self._dead: set[int] = set()  # renderers found gone: a reusable worker draws their shares here
        self.reusable = bool(reusable)
        self.runs = 0
        """Runs submitted so far."""
        self.first_exit: int | None = None
        """The first renderer's exit code once reaped (:data:`STOPPED`: :meth:`close` stopped it)."""
        self.held = bool(hold)
        """Made with ``hold``."""
        self.drawn_ahead: int | None = None
        """How many figures the first renderer drew ahead of the data (:meth:`prepare`), once it
        has said so (:meth:`wait_ahead`, :meth:`collect`); None before."""
        if not hasattr(os, "fork") or threading.active_count() > 1 or n < 1:
            return
        pipes = [(os.pipe(), os.pipe()) for _ in range(n)]
        for (_, job_w), _ in pipes:
            _widen(job_w)
        go_r, go_w = os.pipe() if hold else (None, None)
        pid = os.fork()
        if pid == 0:  # pragma: no cover - the child (measured by the end-to-end tests)
            for (_, job_w), (done_r, _) in pipes:
                os.close(job_w)
                os.close(done_r)
            if go_w is not None:
                os.close(go_w)
            _first_child([(job_r, done_w) for (job_r, _), (_, done_w) in pipes], go_r)
        self._first = pid
        if go_r is not None:
            os.close(go_r)
            self._go = go_w
        for (job_r, job_w), (done_r, done_w) in pipes:
            os.close(job_r)
            os.close(done_w)
            self._kids.append((job_w, done_r))
        self._pids = [None] * n

    def release(self) -> None:
        """Let a held worker's renderers import matplotlib now (once; a no-op otherwise)."""
        if self._go is not None:
            try:
                os.write(self._go, b"g")
            except OSError:  # the renderer is gone: collect draws its figures here
                pass
            self._drop_go()

    def _drop_go(self) -> None:
        if self._go is not None:
            os.close(self._go)
            self._go = None

    @property
    def forked(self) -> int:
        """How many renderers there are (0: figures are drawn in this process)."""
        return len(self._kids)

    def pids(self) -> list[int | None]:
        """The renderers' pids, waiting until each has said it (None: it died first)."""
        for i in range(len(self._kids)):
            self._own_pid(i)
        return list(self._pids)

    def _own_pid(self, i: int) -> None:
        if self._pids[i] is None:
            try:
                kind, pid = _recv(self._kids[i][1])
                self._pids[i] = pid if kind == "pid" else None
            except (EOFError, OSError):
                self._pids[i] = None

    @property
    def submitted(self) -> bool:
        """Whether :meth:`submit` has handed the renderers their data."""
        return self._job is not None

    def _shares(self) -> list[list[str]]:
        from .figures import FIGURES

        names = list(FIGURES)
        return [names[i::len(self._kids)] for i in range(len(self._kids))]

    def prepare(self, frame) -> None:
        """Hand the first renderer the run's :class:`~ground_station.figures.Frame` (what is
        known before it flies): once it has matplotlib (a held worker: after :meth:`release`) it
        builds its figures and draws them once while the mission runs, so that after the mission
        they cost only their last draw. Its share holds the trajectory map, the costliest
        figure. Only the first: the core the mission leaves free is one, and the others'
        shares are drawn after it from scratch. Optional; once a run, before its :meth:`submit`
        (a reusable worker's renderer takes it after the run it may still be drawing)."""
        if self._framed or not self._kids or 0 in self._dead or (self._job is not None and not self.reusable):
            return
        try:  # to the first renderer only: the others would compete for the cores with the mission
            _send(self._kids[0][0], ("frame", frame, self._shares()[0]))
            self._framed = True
            self.drawn_ahead = None  # (this run's: the renderer says it once it has drawn)
        except OSError:  # the renderer is gone: submit finds out, and collect draws its share
            pass

    def submit(self, data, out: Path) -> None:
        """Hand ``data`` to the renderers; they draw while the caller goes on."""
        from .figures import FIGURES

        if self._job is not None:
            if not self.reusable:
                raise RuntimeError("FigureWorker.submit: a worker that is not reusable draws one run")
            self.collect()  # the run before, not collected by the caller
        self.release()
        out = Path(out)
        names = list(FIGURES)
        self._job = (data, out, names)
        self._framed = False
        self.runs += 1
        self._lost = []
        if not self._kids:
            return
        self._sent = []
        for i, ((job_w, done_r), share) in enumerate(zip(self._kids, self._shares())):
            if i in self._dead:
                self._lost += share
                continue
            try:
                _send(job_w, ("job", data, out, share))
                self._sent.append((i, share))
            except OSError:  # the renderer is gone: its share is drawn here
                self._dead.add(i)
                self._lost += share
            finally:
                if not self.reusable:
                    os.close(job_w)

    def _next_status(self, i: int):
        """Renderer ``i``'s next message other than how many figures it drew ahead (noted)."""
        while True:
            kind, detail = _recv(self._kids[i][1])
            if kind != "ahead":
                return kind, detail
            self.drawn_ahead = detail

    def wait_ahead(self) -> int | None:
        """Wait until the first renderer, handed a frame (:meth:`prepare`), has drawn ahead what
        it could before the data came; returns how many figures (:attr:`drawn_ahead`), None
        without renderers or without a frame. Diagnostics and tests: a run never needs it."""
        if self.drawn_ahead is None and self._kids and self._framed and self._job is None:
            self._own_pid(0)
            if self._pids[0] is not None:
                try:
                    kind, detail = _recv(self._kids[0][1])
                except (EOFError, OSError):
                    return None
                if kind == "ahead":
                    self.drawn_ahead = detail
        return self.drawn_ahead

    def collect(self) -> list[Path]:
        """Wait for the figures of :meth:`submit`; returns their paths in
        :data:`ground_station.figures.FIGURES` order. A worker that is not reusable is done
        after it (its renderers are reaped); a reusable one waits for the next run."""
        from .figures import write_figures

        if self._job is None:
            raise RuntimeError("FigureWorker.collect: nothing submitted")
        data, out, names = self._job
        self._job = None
        if not self._kids:
            return write_figures(data, out)
        try:
            for i, share in self._sent:
                try:
                    self._own_pid(i)
                    if self._pids[i] is None:  # it died before it started
                        raise EOFError
                    status, detail = self._next_status(i)
                except (EOFError, OSError):
                    self._dead.add(i)
                    self._lost += share
                    continue
                if status != "ok":
                    raise RuntimeError(f"figures {', '.join(share)} in {out}: {detail}")
        finally:
            if not self.reusable:
                self._reap()
        if self._lost:  # a renderer died (killed, out of memory): draw its share here
            write_figures(data, out, self._lost)
        return [out / n for n in names]

    def overlay(self, runs: list, path: Path) -> Path:
        """``compare``'s overlay of the ``runs``' P(t) (:func:`~ground_station.figures.overlay_pollutant`),
        drawn by the first renderer of a reusable worker (after the run it may be drawing), or
        here without one, so that this process need not import matplotlib."""
        from .figures import overlay_pollutant

        path = Path(path)
        if self._job is not None:
            self.collect()
        if not (self.reusable and self._kids) or 0 in self._dead:
            return overlay_pollutant(runs, path)
        try:
            self._own_pid(0)
            if self._pids[0] is None:
                raise EOFError
            _send(self._kids[0][0], ("overlay", runs, path))
            status, detail = self._next_status(0)
        except (EOFError, OSError):
            self._dead.add(0)
            return overlay_pollutant(runs, path)
        if status != "ok":
            raise RuntimeError(f"figure {path}: {detail}")
        return path

    def render(self, data, out: Path) -> list[Path]:
        """Draw every figure of ``data`` into ``out`` (:meth:`submit` and :meth:`collect`)."""
        self.submit(data, out)
        return self.collect()

    def close(self) -> None:
        """Let the renderers go without figures. Before :meth:`submit` they are stopped at once
        (SIGTERM: the first ends the others it forked, then itself), so that a command that
        fails early (a bad config) need not wait for a renderer still importing matplotlib,
        about a third of a second; after it, they exit on the closed pipes."""
        self._drop_go()
        if self.reusable and self._job is not None:
            self.collect()  # a run submitted and not collected: its figures are drawn before the end
        if self._sent is None:
            if self._first is not None:
                try:
                    os.kill(self._first, signal.SIGTERM)
                except ProcessLookupError:
                    pass
            for job_w, _ in self._kids:
                os.close(job_w)
        elif self.reusable:
            for job_w, _ in self._kids:
                os.close(job_w)  # their end of file: they exit
        self._reap()

    def _reap(self) -> None:
        for _, done_r in self._kids:
            try:
                os.close(done_r)
            except OSError:
                pass
        if self._first is not None:
            try:
                _, status = os.waitpid(self._first, 0)  # it waits for the renderers it forked
                self.first_exit = os.waitstatus_to_exitcode(status)
            except ChildProcessError:
                pass
        self._kids, self._first = [], None
