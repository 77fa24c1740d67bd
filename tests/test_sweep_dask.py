"""Sweeps on a real Dask cluster: a `dask scheduler` and two `dask worker` processes on
127.0.0.1 (no LocalCluster), dashboards off. The table must equal the local run's, and a
worker killed mid-sweep must lose no row."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from ground_station.sweep import parse_param, run_sweep

from .sweep_helpers import REPO, same_rows, tiny_config

distributed = pytest.importorskip("distributed")

SPECS = ["control.k_p=0.5:3:4", "spray.k_pr=log:0.03:0.3:4"]


def _wait(pred, timeout_s: float, what: str):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture
def cluster(tmp_path):
    """A scheduler and two workers (no nanny, so a killed worker stays dead), loopback only."""
    sched_file = tmp_path / "scheduler.json"
    env = {**os.environ, "DASK_DISTRIBUTED__WORKER__DAEMON": "False"}
    procs = []

    def start(args):
        p = subprocess.Popen([sys.executable, "-m", *args], cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                             stderr=open(tmp_path / f"{len(procs)}.log", "w"))
        procs.append(p)
        return p

    start(["distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
           "--scheduler-file", str(sched_file)])
    _wait(lambda: sched_file.exists() and sched_file.stat().st_size > 0, 60, "the scheduler file")
    address = json.loads(sched_file.read_text())["address"]
    assert address.startswith("tcp://127.0.0.1:")
    workers = {}
    for name in ("w1", "w2"):
        workers[name] = start(["distributed.cli.dask_worker", "--scheduler-file", str(sched_file), "--host", "127.0.0.1",
                               "--no-dashboard", "--no-nanny", "--nthreads", "1", "--name", name,
                               "--local-directory", str(tmp_path / name)])
    client = distributed.Client(address, timeout="30s", set_as_default=False)
    try:
        _wait(lambda: len(client.scheduler_info()["workers"]) == 2, 90, "two workers")
        for w in client.scheduler_info()["workers"].values():
            assert w["host"] == "127.0.0.1"
        yield address, client, workers
    finally:
        client.close()
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


@pytest.mark.timeout(900)  # seconds of CPU, but minutes of wall time on a loaded 2-core machine
def test_dask_table_equals_local_and_a_killed_worker_loses_no_row(cluster, tmp_path):
    address, client, workers = cluster
    cfg = tiny_config(tmp_path, duration_s=2.0, grid=32)
    specs = [parse_param(s) for s in SPECS]
    local = run_sweep(cfg, specs, [0], tmp_path / "local", workers=1, quiet=True, figures=False)

    remote = run_sweep(cfg, specs, [0], tmp_path / "dask", scheduler=address, quiet=True, figures=False)
    assert same_rows(remote, local)
    assert (tmp_path / "dask" / "sweep.parquet").exists()

    # again, killing worker w1 while it runs a mission
    killed = {}

    def kill_w1(row):
        if killed:
            return
        info = client.scheduler_info()["workers"]
        addr = next(a for a, w in info.items() if w["name"] == "w1")
        _wait(lambda: client.processing(workers=[addr]).get(addr), 10, "w1 to be running a mission")
        workers["w1"].send_signal(signal.SIGKILL)
        workers["w1"].wait(10)
        killed["addr"] = addr

    again = run_sweep(cfg, specs, [0], tmp_path / "dask_kill", scheduler=address, quiet=True, figures=False,
                      on_row=kill_w1)
    assert killed, "the worker was never killed"
    assert killed["addr"] not in client.scheduler_info()["workers"]
    assert [r["run"] for r in again] == list(range(len(local)))
    assert same_rows(again, local)
    assert not any(r["error"] for r in again)
