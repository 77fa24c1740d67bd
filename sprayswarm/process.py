"""Process exit for entry points that ran Zenoh or MAVSDK.

Their native threads may still try to call into Python while the interpreter
finalizes, which aborts the process ("FATAL: exception not rethrown") after all
the real work is done and every session has been closed. Entry points therefore
flush and leave with ``os._exit`` once they have closed everything themselves.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

log = logging.getLogger(__name__)

__all__ = ["hard_exit", "run_main", "install_stop_handlers", "interrupted_exit_code", "deferred_interrupts",
           "check_stop", "STOP", "usable_cores", "process_age_s", "proc_cpu_s", "watch_parent", "PARENT_ENV", "flying", "any_flying",
           "WARM_FLAG", "warm_argv", "startup_age_s"]


def proc_cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of process ``pid`` so far (Linux ``/proc``), or None where
    that cannot be read (another OS, a process that has gone)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        fields = stat[stat.rindex(")") + 2:].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity, which a container or ``taskset``
    narrows), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def process_age_s() -> float | None:
    """Seconds since this process started (Linux ``/proc``, 10 ms resolution), or None: the
    start-up log lines count the interpreter's start and the imports with it."""
    try:
        stat = open("/proc/self/stat").read()
        start_ticks = int(stat[stat.rindex(")") + 2:].split()[19])
        uptime_s = float(open("/proc/uptime").read().split()[0])
        return max(0.0, uptime_s - start_ticks / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError):
        return None


WARM_FLAG = "--warm"
"""``python -m onboard --warm`` (or ``sim_bridge``): a *warm* process, which ``run`` starts before
it knows what the process is to do (see :func:`warm_argv`)."""

_handed_over_at: float | None = None  # monotonic time of a warm process's hand-over


def warm_argv(argv: list[str], preload: Callable[[], None]) -> list[str]:
    """A command's arguments, warm or not. ``argv`` that does not start with ``WARM_FLAG`` is
    returned as it is; what follows the flag only labels the process (``run`` names its output
    directory, so ``ps`` and ``pgrep -f DIR`` find it).

    A warm process runs ``preload`` (its imports: the part of its start-up that needs no
    arguments) and then waits on stdin for one JSON line ``{"argv": [...], "env": {...},
    "log": PATH}``: the real arguments, the environment to run with (``os.environ`` becomes it;
    a variable read at import time keeps the value it had when the process started) and the
    file that its stdout and stderr go to from then on. stdin then reads ``/dev/null``, and
    (with ``setproctitle``) its command line shows the real arguments, as a cold start's would.
    Returns those arguments. At the end of stdin with no line (its starter did not need it,
    or died) the process exits with code 0."""
    global _handed_over_at
    if list(argv[:1]) != [WARM_FLAG]:
        return list(argv)
    import json

    try:
        from setproctitle import setproctitle
    except ImportError:  # a base install: the process keeps its warm command line
        setproctitle = None
    preload()
    line = sys.stdin.buffer.readline()
    if not line.strip():
        os._exit(0)
    job = json.loads(line)
    fd = os.open(job["log"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.close(null)
    sys.stdin = open(0, closefd=False)  # (the old reader may hold bytes read past the line)
    argv = [str(a) for a in job["argv"]]
    if setproctitle is not None:  # `ps`, `pgrep -f` and tools that find a process by its arguments
        cmd = list(getattr(sys, "orig_argv", []))
        cmd = cmd[:cmd.index(WARM_FLAG)] if WARM_FLAG in cmd else [sys.executable]
        setproctitle(" ".join(cmd + argv))  # (before the environment changes: it relocates it)
    os.environ.clear()
    os.environ.update(job["env"])
    _handed_over_at = time.monotonic()
    return argv


def startup_age_s() -> tuple[float | None, bool]:
    """(seconds since this process started, or since its hand-over if it was warm; whether it
    was warm): what the start-up log lines count."""
    if _handed_over_at is not None:
        return time.monotonic() - _handed_over_at, True
    return process_age_s(), False


def hard_exit(code: int) -> None:
    """Flush logs and standard streams, then exit with ``code`` without finalization."""
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:  # noqa: BLE001 - a closed pipe must not change the exit code
            pass
    os._exit(code)


PROFILE_ENV = "SPRAYSWARM_PROFILE_DIR"
"""Diagnostics: when set, :func:`run_main` profiles the process with cProfile and writes
``<dir>/<name>-<pid>.prof`` (read it with ``python -m pstats``); so do an agent host's loop
thread and each hosted agent's own thread (:func:`profiled_call`)."""
PROFILE_CLOCK_ENV = "SPRAYSWARM_PROFILE_CLOCK"
"""``wall`` (the default) or ``cpu``: what the profiles time. With ``cpu`` each profile counts
its thread's CPU (``time.thread_time``), so a call that lets the GIL go (a Zenoh ``put``, a
``sendto``, numpy allocating a large array) is not charged for the time another thread held
it: in an agent host the wall clock charged a 0.3 µs ``np.zeros`` 104 µs that way."""


def profiled_call(fn, name: str, *args):
    """``fn(*args)``, under cProfile when ``SPRAYSWARM_PROFILE_DIR`` is set: the profile of this
    thread goes to ``<dir>/<name>-<pid>.prof`` however ``fn`` ends."""
    out = os.environ.get(PROFILE_ENV)
    if not out:
        return fn(*args)
    import cProfile

    clock = os.environ.get(PROFILE_CLOCK_ENV, "wall")
    if clock not in ("wall", "cpu"):  # (a diagnostics typo must not stop a vehicle's agent)
        log.warning("%s: expected 'wall' or 'cpu', got %r; profiling by the wall clock", PROFILE_CLOCK_ENV, clock)
    prof = cProfile.Profile(time.thread_time) if clock == "cpu" else cProfile.Profile()
    try:
        return prof.runcall(fn, *args)
    finally:
        os.makedirs(out, exist_ok=True)
        prof.dump_stats(os.path.join(out, f"{name}-{os.getpid()}.prof"))


def run_main(main, name: str) -> None:
    """Run an entry point's ``main()`` and :func:`hard_exit` with its code (profiled when
    ``SPRAYSWARM_PROFILE_DIR`` is set)."""
    hard_exit(profiled_call(main, name))


# --------------------------------------------------------------------------- signals
STOP = threading.Event()
"""Set by the signal handler while interrupts are deferred (see :func:`deferred_interrupts`)."""
_deferred = 0
_stop_signal = signal.SIGINT


def interrupted_exit_code() -> int:
    """The exit code of a command stopped by a signal: 128 + that signal's number, as a shell
    reports it (130 for Ctrl-C, 143 for SIGTERM, ``systemctl stop``). SIGINT when no handler
    of :func:`install_stop_handlers` ran (Python's own raised the KeyboardInterrupt)."""
    return 128 + int(_stop_signal)


def _handler(signum, frame):
    global _stop_signal
    _stop_signal = signum
    watchdog = threading.Timer(20.0, lambda: os._exit(128 + signum))
    watchdog.daemon = True
    watchdog.start()  # a teardown stuck in a native library cannot keep the process alive
    signal.signal(signal.SIGINT, signal.SIG_DFL)  # a second Ctrl-C kills at once
    if _deferred:
        STOP.set()
    else:
        raise KeyboardInterrupt


def install_stop_handlers() -> None:
    """Ctrl-C and SIGTERM stop the process cleanly, with a 20 s watchdog behind them."""
    signal.signal(signal.SIGTERM, _handler)
    signal.signal(signal.SIGINT, _handler)


PARENT_ENV = "SPRAYSWARM_PARENT_PID"
"""Set by the ground station's supervisor for each child it starts: the child's parent."""


def watch_parent(hold: Callable[[], bool] | None = None, interval_s: float = 0.5,
                 env: dict | None = None) -> threading.Thread | None:
    """In a child of ``run`` (:data:`PARENT_ENV` set), stop this process as SIGTERM would once
    its parent is gone: a ground station killed outright (SIGKILL, the OOM killer) cannot end its
    children itself, and mock autopilots or agents left behind would run on with nobody to talk
    to. ``hold()`` true puts the stop off, checked again every ``interval_s``: a vehicle in
    flight treats a lost ground station as a lost link, and its failsafe (hold, then return to
    launch) must run to its end rather than be cut short. Without the variable (a process
    started by hand, an agent on its companion computer) nothing is watched. Returns the
    watching thread, if any."""
    raw = (os.environ if env is None else env).get(PARENT_ENV)
    if not raw:
        return None
    try:
        parent = int(raw)
    except ValueError:
        log.warning("%s=%r is not a process id: the parent is not watched", PARENT_ENV, raw)
        return None

    def run() -> None:
        while os.getppid() == parent:
            time.sleep(interval_s)
        if hold is not None and hold():
            log.warning("parent process %d is gone: stopping once the vehicles' failsafes are done", parent)
            while hold():
                time.sleep(interval_s)
        log.warning("parent process %d is gone: stopping", parent)
        os.kill(os.getpid(), signal.SIGTERM)

    t = threading.Thread(target=run, name="parent-watch", daemon=True)
    t.start()
    return t


_flying = 0
_flying_lock = threading.Lock()


@contextmanager
def flying():
    """Inside, a vehicle this process controls flies its mission: a lost parent is then a lost
    link, for the vehicle's failsafe to handle (:func:`watch_parent` waits for it)."""
    global _flying
    with _flying_lock:
        _flying += 1
    try:
        yield
    finally:
        with _flying_lock:
            _flying -= 1


def any_flying() -> bool:
    return _flying > 0


@contextmanager
def deferred_interrupts():
    """Inside, a signal only sets :data:`STOP`; code polls :func:`check_stop` at safe points.

    Zenoh runs a subscriber's callback inline in the thread that publishes locally, so an
    exception raised by the signal handler could land inside a callback and be swallowed
    there. Deferring it to the next poll makes the stop certain."""
    global _deferred
    _deferred += 1
    try:
        yield
    finally:
        _deferred -= 1
    check_stop()


def check_stop() -> None:
    if STOP.is_set():
        raise KeyboardInterrupt
