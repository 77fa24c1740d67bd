"""The agent's autopilot side alone, for failsafe tests: connect, ask for the streams, pre-flight
and take off, command a spray rate, then hold there streaming setpoints until killed.

    python -m tests.sitl.link_agent MISSION.toml VEHICLE_ID RATE

It prints ``airborne`` once in the air with the pump commanded. Everything it does goes through
the real agent code (``open_autopilot``, ``request_telemetry``, ``wait_ready``, ``preflight``)."""

from __future__ import annotations

import sys
import time

import numpy as np

from onboard.autopilot import open_autopilot
from onboard.autopilot.base import request_telemetry
from sprayswarm.config import load_mission


def main(path: str, vid: str, rate: str) -> int:
    m = load_mission(path)
    v = m.vehicle(int(vid))
    ap = open_autopilot(v, m)
    ap.connect(60)
    ap.send_gcs_heartbeat(1.0 * m.speedup)
    request_telemetry(ap, 10)
    ap.wait_ready(120)
    hold = tuple(np.asarray(ap.wait_telemetry_after(0, 30).position_xy_m))
    ap.preflight(m.geo.flight_alt_m, hold, stream_setpoint=True, stream_rate_hz=10.0 * m.speedup, timeout_s=120)
    ap.set_spray(float(rate))
    print("airborne", flush=True)
    while True:
        time.sleep(1.0)


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:]))
