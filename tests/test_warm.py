"""Warm child processes (ground_station.warm, sprayswarm.process.warm_argv): a process started
before its arguments are known imports first, then runs with the arguments, environment and
log file it is handed; one nobody needs exits by itself; a dead one is passed over; and
``run`` from the command line hands its agent host a warm process.

Real subprocesses: ``python -m sim_bridge --warm`` and ``python -m onboard --warm``."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

from ground_station.supervisor import child_env
from ground_station.warm import WarmPool

REPO = Path(__file__).resolve().parent.parent


def _ps() -> str:
    return subprocess.run(["ps", "-ww", "-eo", "pid,args"], capture_output=True, text=True).stdout


def test_warm_argv_runs_with_the_handed_arguments_environment_and_log(tmp_path):
    """The hand-over itself, in a fresh interpreter: the preload runs before the line is read,
    the arguments come back, os.environ is the handed one, stdout and stderr go to the log
    and stdin reads nothing more."""
    code = textwrap.dedent("""
        import os, sys
        from sprayswarm.process import startup_age_s, warm_argv
        def preload():
            sys.stderr.write("preloaded\\n")  # (before the hand-over: to the starter's stderr)
        argv = warm_argv(["--warm", "label"], preload)
        age, warm = startup_age_s()
        print("argv", argv, "env", os.environ.get("SW_MARK"), "HOME" in os.environ, "warm", warm, age < 5)
        print("stdin", repr(sys.stdin.buffer.read()))
        print("cmdline", open("/proc/self/cmdline").read().replace("\\0", " ").strip())
        print("to stderr", file=sys.stderr)
    """)
    log = tmp_path / "child.log"
    job = {"argv": ["--config", "x.toml", "--vehicle", "3"], "env": {"SW_MARK": "marked", "PATH": os.environ["PATH"]},
           "log": str(log)}
    r = subprocess.run([sys.executable, "-c", code], input=json.dumps(job) + "\n" + "not for the child\n",
                       capture_output=True, text=True, cwd=REPO, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stderr == "preloaded\n" and r.stdout == ""
    assert log.read_text().splitlines() == [
        "argv ['--config', 'x.toml', '--vehicle', '3'] env marked False warm True True",
        "stdin b''",
        f"cmdline {sys.executable} --config x.toml --vehicle 3",  # (setproctitle: what ps shows)
        "to stderr",
    ]
    # the end of stdin with no line (the starter did not need it, or died): exit 0, nothing run
    r = subprocess.run([sys.executable, "-c", code], input="", capture_output=True, text=True, cwd=REPO, timeout=60)
    assert (r.returncode, r.stdout, r.stderr) == (0, "", "preloaded\n")
    # not warm: the arguments as they are, and no preload
    r = subprocess.run([sys.executable, "-c", "from sprayswarm.process import warm_argv\n"
                        "print(warm_argv(['--config', 'a'], lambda: print('preloaded')))"],
                       capture_output=True, text=True, cwd=REPO, timeout=60)
    assert r.stdout == "['--config', 'a']\n", r.stderr


def test_a_warm_bridge_and_host_run_what_they_are_handed(tmp_path):
    """Both entry points: handed a missing config, each writes its one-line error naming the
    file into the log it was handed and exits with its usage code, as a cold one does."""
    pool = WarmPool({"sim_bridge": 1, "onboard": 1}, label=("for", str(tmp_path)))
    try:
        deadline = time.monotonic() + 10  # (until each has exec'd: a forked child shows its parent's args)
        while _ps().count(f"--warm for {tmp_path}") < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert _ps().count(f"--warm for {tmp_path}") == 2
        missing = tmp_path / "missing.toml"
        procs = {}
        for module, argv in (("sim_bridge", ["--config", str(missing)]),
                             ("onboard", ["--config", str(missing), "--vehicle", "1"])):
            log = tmp_path / f"{module}.log"
            procs[module] = (pool.take(["-m", module, *argv], child_env(), log), log)
        for module, (proc, log) in procs.items():
            assert proc is not None, module
            assert proc.wait(timeout=60) == 2, (module, log.read_text())
            line, = log.read_text().splitlines()
            assert "error" in line and "missing.toml" in line, (module, line)
        assert pool.take(["-m", "onboard", "--help"], child_env(), tmp_path / "x.log") is None  # none left
    finally:
        pool.close()


def test_an_unneeded_warm_process_exits_and_a_dead_one_is_passed_over(tmp_path):
    pool = WarmPool({"sim_bridge": 2}, label=("for", str(tmp_path)))
    procs = list(pool._idle["sim_bridge"])
    os.kill(procs[0].pid, signal.SIGKILL)
    procs[0].wait(timeout=10)
    log = tmp_path / "bridge.log"
    proc = pool.take(["-m", "sim_bridge", "--config", str(tmp_path / "none.toml")], child_env(), log)
    assert proc is procs[1]  # the live one
    assert proc.wait(timeout=60) == 2
    pool2 = WarmPool({"onboard": 1}, label=("for", str(tmp_path)))
    idle = pool2._idle["onboard"][0]
    pool2.close()  # still importing, or waiting: it ends, without running anything
    assert idle.returncode in (0, -signal.SIGTERM)
    pool.close()
    assert f"--warm for {tmp_path}" not in _ps()


def test_top_up_starts_only_the_missing_ones(tmp_path):
    pool = WarmPool({"sim_bridge": 1}, label=("for", str(tmp_path)))
    try:
        pool.top_up("sim_bridge", 2)
        pool.top_up("sim_bridge", 1)  # two started already: nothing more
        assert len(pool._idle["sim_bridge"]) == 2
    finally:
        pool.close()


def _run(tmp_path: Path, config: str, duration_s: float) -> Path:
    """``python -m ground_station run CONFIG`` for ``duration_s`` of mission; its directory."""
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "ground_station", "run", config, "--out", str(out), "--auto-ports",
                        "--quiet", "--set", f"run.duration_s={duration_s}"],
                       capture_output=True, text=True, cwd=REPO, timeout=300)
    assert r.returncode == 0, r.stderr
    return out


def test_a_sixteen_uav_run_hands_both_agent_hosts_warm_processes(tmp_path):
    """The config asks for two hosts of eight: the second warm one is started once it is read."""
    out = _run(tmp_path, "config/examples/sixteen_uavs.toml", 0.3)
    for host in ("host1", "host2"):
        assert "hand-over (a warm process" in (out / "logs" / f"{host}.log").read_text(), host
    assert str(out) not in _ps()


def test_run_hands_its_agent_host_a_warm_process(tmp_path):
    out = _run(tmp_path, "config/paper/consensus.toml", 0.5)
    host = (out / "logs" / "host1.log").read_text()
    assert "start-up of the process: hand-over (a warm process" in host
    assert "udpin://127.0.0.1:" in (out / "logs" / "sim_bridge.log").read_text()  # the warm bridge's own lines
    assert str(out) not in _ps()
