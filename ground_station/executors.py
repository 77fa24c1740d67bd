"""Where sweep and calibrate missions run: a local process pool (default) or a Dask cluster.

Both executors have one method that matters, ``map(fn, tasks) -> rows``: each task is one
mission (a dict with an ``"index"``), ``fn`` is a pure module-level function, and the rows come
back in task order whatever order they finished in. A progress bar (tqdm) counts missions.

- :class:`LocalExecutor`: a ``ProcessPoolExecutor`` of ``workers`` processes (spawned, so no
  parent state leaks into them); ``workers = 1`` runs in this process. A pool that breaks (a
  worker killed) is started again and the unfinished tasks are submitted again.
- :class:`DaskExecutor`: a ``distributed.Client`` on ``tcp://HOST:PORT``. Each mission is one
  task with a key of its own; the scheduler re-runs the tasks of a worker it loses, and a task
  that the scheduler gave up on (``KilledWorker``) is submitted again, up to ``retries`` times.
  The client opens no dashboard and no listening port of its own.
"""

from __future__ import annotations

import logging
import math
import os
import sys
import uuid
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from typing import Callable

from sprayswarm.process import usable_cores

log = logging.getLogger(__name__)

__all__ = ["LocalExecutor", "DaskExecutor", "open_executor", "usable_cores"]


def _bar(total: int, desc: str, quiet: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="mission", disable=quiet, file=sys.stderr, leave=False,
                mininterval=0.2, dynamic_ncols=True)


def _worker_init() -> None:
    """Each pool worker: Ctrl-C is the parent's to handle (it stops the pool and keeps the rows
    done; a worker's own KeyboardInterrupt would only fail its mission), and a worker whose
    parent is gone (killed by a second Ctrl-C, SIGKILL) exits instead of waiting on its task
    pipe for ever."""
    import signal
    import threading
    import time

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


class LocalExecutor:
    def __init__(self, workers: int | None = None, retries: int = 2):
        self.workers = max(1, workers or usable_cores())
        self.retries = retries
        self.retried = 0
        self._pool: ProcessPoolExecutor | None = None

    def describe(self) -> str:
        return f"local pool of {self.workers}" if self.workers > 1 else "this process"

    def _new_pool(self) -> ProcessPoolExecutor:
        import multiprocessing as mp

        return ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"), initializer=_worker_init)

    def _terminate(self) -> None:
        """Stop the pool at once (an interrupted sweep): its workers are killed, not waited for."""
        pool, self._pool = self._pool, None
        if pool is None:
            return
        for proc in list((getattr(pool, "_processes", None) or {}).values()):  # (no public way to reach them)
            proc.kill()  # (SIGKILL: a mission has nothing to save, and a SIGTERM the worker's mask blocks would wait)
        # waited for (its workers are dead, so at once): the pool's queues are then closed and their
        # semaphores released, where the exit that follows (os._exit) left them to the resource
        # tracker, which printed "There appear to be 5 leaked semaphore objects" after "interrupted"
        pool.shutdown(wait=True, cancel_futures=True)

    def map(self, fn: Callable[[dict], dict], tasks: list[dict], desc: str = "", quiet: bool = True,
            on_result: Callable[[dict], None] | None = None) -> list[dict]:
        results: dict[int, dict] = {}
        with _bar(len(tasks), desc, quiet) as bar:
            if self.workers == 1:
                for t in tasks:
                    results[t["index"]] = r = fn(t)
                    bar.update(1)
                    if on_result:
                        on_result(r)
                return [results[t["index"]] for t in tasks]
            attempts = 0
            todo = list(tasks)
            while todo:
                if self._pool is None:
                    self._pool = self._new_pool()
                futs = {self._pool.submit(fn, t): t for t in todo}
                try:
                    pending = set(futs)
                    while pending:
                        done, pending = wait(pending, return_when=FIRST_COMPLETED)
                        for f in done:
                            t = futs[f]
                            results[t["index"]] = r = f.result()
                            bar.update(1)
                            if on_result:
                                on_result(r)
                except KeyboardInterrupt:
                    self._terminate()
                    raise
                except BrokenProcessPool:
                    attempts += 1
                    self._pool.shutdown(wait=False, cancel_futures=True)
                    self._pool = None
                    if attempts > self.retries:
                        raise
                    self.retried += sum(1 for t in todo if t["index"] not in results)
                    log.warning("a local worker died: submitting %d unfinished missions again",
                                sum(1 for t in todo if t["index"] not in results))
                todo = [t for t in todo if t["index"] not in results]
        return [results[t["index"]] for t in tasks]

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


class DaskExecutor:
    def __init__(self, address: str, retries: int = 3, timeout_s: float = 10.0):
        from .sweep import SweepError

        try:
            from distributed import Client
        except ImportError:
            raise SweepError("--scheduler needs dask.distributed: pip install -e '.[sweep]'") from None
        self.address = address
        self.retries = retries
        self.retried = 0
        self._token = uuid.uuid4().hex[:10]
        self._batch = 0
        try:
            self.client = Client(address, timeout=f"{timeout_s}s", set_as_default=False)
        except (OSError, TimeoutError, ValueError) as e:
            raise SweepError(f"--scheduler {address}: cannot connect to a Dask scheduler there: {e}") from None

    def describe(self) -> str:
        n = len(self.client.scheduler_info().get("workers", {}))
        return f"Dask scheduler {self.address} ({n} workers at start)"

    def map(self, fn: Callable[[dict], dict], tasks: list[dict], desc: str = "", quiet: bool = True,
            on_result: Callable[[dict], None] | None = None) -> list[dict]:
        from distributed import as_completed
        from distributed.scheduler import KilledWorker

        self._batch += 1
        prefix = f"sprayswarm-{self._token}-{self._batch}"
        keys = [f"{prefix}-{t['index']}" for t in tasks]
        futs = self.client.map(fn, tasks, key=keys, retries=self.retries, pure=False)
        by_fut = {f.key: t for f, t in zip(futs, tasks)}
        tries = {t["index"]: 0 for t in tasks}
        results: dict[int, dict] = {}
        ac = as_completed(futs, loop=self.client.loop)
        with _bar(len(tasks), desc, quiet) as bar:
            for f in ac:
                t = by_fut[f.key]
                try:
                    r = f.result()
                except KilledWorker:
                    # the scheduler gave up on it after losing workers running it: once more
                    tries[t["index"]] += 1
                    if tries[t["index"]] > self.retries:
                        raise
                    self.retried += 1
                    nf = self.client.submit(fn, t, key=f"{prefix}-{t['index']}-r{tries[t['index']]}", pure=False)
                    by_fut[nf.key] = t
                    ac.add(nf)
                    continue
                results[t["index"]] = r
                bar.update(1)
                if on_result:
                    on_result(r)
        # tasks the scheduler re-ran after a worker loss are counted by the scheduler itself
        return [results[t["index"]] for t in tasks]

    def close(self) -> None:
        self.client.close()


@contextmanager
def open_executor(scheduler: str | None = None, workers: int | None = None, connect_timeout_s: float = 10.0):
    """A :class:`DaskExecutor` on ``scheduler`` (tried for ``connect_timeout_s``), else a
    :class:`LocalExecutor` of ``workers`` processes."""
    from .sweep import SweepError

    if scheduler and not (math.isfinite(connect_timeout_s) and connect_timeout_s > 0):
        raise SweepError(f"--connect-timeout-s: expected seconds > 0, got {connect_timeout_s:g}")
    ex = DaskExecutor(scheduler, timeout_s=connect_timeout_s) if scheduler else LocalExecutor(workers)
    try:
        yield ex
    finally:
        ex.close()
