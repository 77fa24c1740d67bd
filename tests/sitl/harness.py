"""Start and stop real autopilot SITL instances built from source (``tools/sitl/``).

Both SITLs listen on every address, so ``make sitl-test`` runs the whole session in a network
namespace that has only loopback (``tools/sitl/isolated``); :func:`require_isolated` skips a
test that finds itself outside one. Binaries come from the cache (``$SPRAYSWARM_SITL_CACHE``,
default ``~/.cache/sprayswarm/sitl``, layout in ``tools/sitl/README.md``); a missing one skips
the test with the file it looked for.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
CACHE = Path(os.environ.get("SPRAYSWARM_SITL_CACHE", Path.home() / ".cache" / "sprayswarm" / "sitl"))
PUMP_GUARD = REPO / "deploy" / "ardupilot" / "scripts" / "sprayswarm_pump_guard.lua"


def require_isolated() -> None:
    """Skip unless this process is in a network namespace with loopback only."""
    lines = Path("/proc/net/dev").read_text().splitlines()[2:]  # this namespace's interfaces
    nets = sorted(line.split(":", 1)[0].strip() for line in lines)
    if nets != ["lo"]:
        pytest.skip(f"SITL listens on every address: run through `make sitl-test` (a loopback-only "
                    f"network namespace); interfaces here: {', '.join(nets)}")


def require_binary(path: Path, what: str) -> Path:
    if not path.exists():
        pytest.skip(f"{path} not found: build {what} from its source and install it there (tools/sitl/README.md)")
    return path


def wait_port(port: int, timeout_s: float, proc: subprocess.Popen | None = None) -> None:
    """Wait until something listens on TCP 127.0.0.1:port."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"SITL exited with code {proc.returncode} before listening on {port}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port} after {timeout_s:g} s")


@dataclass
class Sitl:
    """One running SITL process (its own session, so :meth:`stop` ends it and its children)."""

    name: str
    proc: subprocess.Popen
    workdir: Path
    connection: str
    log_path: Path
    extra: dict = field(default_factory=dict)

    def stop(self) -> None:
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
                self.proc.wait(5)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                try:
                    os.killpg(self.proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                self.proc.wait(5)

    def log_tail(self, n: int = 30) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""


def write_params(path: Path, params: dict[str, float]) -> Path:
    path.write_text("".join(f"{k} {v:g}\n" for k, v in params.items()))
    return path


def start_arducopter(workdir: Path, instance: int, sysid: int, home: tuple[float, float, float, float],
                     speedup: float, params: dict[str, float], pump_guard: bool = True) -> Sitl:
    """ArduCopter SITL instance ``instance`` (MAVLink on tcp:127.0.0.1:5760+10·instance)."""
    binary = require_binary(CACHE / "ardupilot" / "bin" / "arducopter", "ArduCopter SITL")
    defaults = CACHE / "ardupilot" / "copter.parm"
    workdir.mkdir(parents=True, exist_ok=True)
    if pump_guard:
        (workdir / "scripts").mkdir(exist_ok=True)
        shutil.copy(PUMP_GUARD, workdir / "scripts" / PUMP_GUARD.name)
    extra = write_params(workdir / "mission.parm", params)
    log_path = workdir / "sitl.log"
    cmd = [str(binary), "--model", "+", "--speedup", f"{speedup:g}", "--defaults", f"{defaults},{extra}",
           "--home", ",".join(f"{x:.7f}" if i < 2 else f"{x:g}" for i, x in enumerate(home)),
           "-I", str(instance), "--sysid", str(sysid)]
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(cmd, cwd=workdir, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    port = 5760 + 10 * instance
    sitl = Sitl(f"arducopter{instance}", proc, workdir, f"tcp:127.0.0.1:{port}", log_path)
    try:
        wait_port(port, 30.0, proc)
    except Exception:
        sitl.stop()
        raise
    return sitl


PX4_AIRFRAME = "sihsim_quadx"


def start_px4(workdir: Path, instance: int, home: tuple[float, float, float, float], speedup: float,
              params: dict[str, float] | None = None) -> Sitl:
    """PX4 SITL with SIH (``sihsim_quadx``), instance ``instance``; the offboard link streams to
    UDP 14540+instance. SIH's home (``SIH_LOC_*``) and ``params`` are appended to the airframe
    file of this instance's copy of the rootfs, which rcS sources before the simulator starts."""
    root = CACHE / "px4"
    binary = require_binary(root / "bin" / "px4", "PX4 SITL (SIH)")
    if speedup != 1 and shutil.which("bc") is None:
        pytest.skip("PX4's rcS scales its timeouts by PX4_SIM_SPEED_FACTOR with bc: apt-get install bc")
    workdir.mkdir(parents=True, exist_ok=True)
    for stale in list(workdir.glob("parameters*.bson")) + [workdir / "dataman", workdir / "eeprom"]:
        if stale.is_dir():
            shutil.rmtree(stale)
        elif stale.exists():
            stale.unlink()
    etc = workdir / "etc"
    if etc.exists():
        shutil.rmtree(etc)
    shutil.copytree(root / "etc", etc)
    lat, lon, alt, _ = home
    every = {"SIH_LOC_LAT0": lat, "SIH_LOC_LON0": lon, "SIH_LOC_H0": alt, **(params or {})}
    airframe = next((etc / "init.d-posix" / "airframes").glob(f"*_{PX4_AIRFRAME}"))
    with airframe.open("a") as f:
        # (all the digits: %.7g put SIH's longitude 1.7 m west of the vehicle's start; SIH keeps
        # it as a float32, whose step there is 1.4 m east)
        f.write("\n# sprayswarm SITL test\n" + "".join(f"param set {k} {v:.10g}\n" for k, v in every.items()))
    env = dict(os.environ, PX4_SIM_MODEL=PX4_AIRFRAME, PX4_SIMULATOR="sihsim",
               PX4_SIM_SPEED_FACTOR=f"{speedup:g}")
    log_path = workdir / "px4.log"
    cmd = [str(binary), "-d", "-i", str(instance), str(etc), "-s", "etc/init.d-posix/rcS"]
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(cmd, cwd=workdir, env=env, stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)
    return Sitl(f"px4_{instance}", proc, workdir, f"udpin:127.0.0.1:{14540 + instance}", log_path)
