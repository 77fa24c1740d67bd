"""MockAutopilot (PX4 flavour) against the real MAVSDK 4.x native library."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

mavsdk = pytest.importorskip("mavsdk")
from mavsdk import ComponentType  # noqa: E402
from mavsdk.asyncio import Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import OffboardAsync  # noqa: E402
from mavsdk.asyncio.plugins.param import ParamAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync  # noqa: E402
from mavsdk.plugins.offboard import PositionNedYaw  # noqa: E402

from sim_bridge import MockAutopilot  # noqa: E402
from sprayswarm import vehicle as vmodel  # noqa: E402
from sprayswarm.geo import GeoFrame  # noqa: E402
from tests.helpers import free_udp_port  # noqa: E402

pytestmark = pytest.mark.timeout(60)
GEO = GeoFrame(47.397742, 8.545594, 488.0)
START = (10.0, 20.0)


async def first(gen, pred, timeout):
    async def run():
        async for x in gen:
            if pred(x):
                return x
    return await asyncio.wait_for(run(), timeout)


def test_mavsdk_position_health_arm_takeoff_offboard():
    port = free_udp_port()
    params = vmodel.VehicleParams(max_speed_mps=3.0, max_accel_mps2=10.0, time_constant_s=0.1, pump_max_rate=10.0)
    mock = MockAutopilot(vehicle_id=1, flavour="px4", port=port, start_xy=START, geo=GEO, params=params, climb_rate_mps=10.0)
    mock.start()

    async def main():
        cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(cfg) as ms:
            await ms.add_any_connection(f"udpin://127.0.0.1:{port}")
            system = await ms.first_autopilot(timeout_s=5.0)
            assert system is not None, "MAVSDK found no autopilot"
            tel, act, off, par = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system), ParamAsync(system)
            h = await first(tel.subscribe_health(), lambda h: h.is_global_position_ok and h.is_home_position_ok, 5.0)
            assert h.is_armable and h.is_local_position_ok and h.is_gyrometer_calibration_ok
            pos = await first(tel.subscribe_position(), lambda p: True, 3.0)
            lat, lon, _ = GEO.to_global_int(START)
            assert round(pos.latitude_deg * 1e7) == lat and round(pos.longitude_deg * 1e7) == lon
            assert pos.absolute_altitude_m == pytest.approx(488.0, abs=1e-3)
            home = await first(tel.subscribe_home(), lambda p: True, 3.0)
            assert round(home.latitude_deg * 1e7) == lat
            # parameters (PX4 float param; MAVSDK reads them over PARAM_REQUEST_READ)
            assert await asyncio.wait_for(par.get_param_float("COM_OF_LOSS_T"), 5.0) == pytest.approx(1.0)
            await asyncio.wait_for(act.arm(), 5.0)
            assert mock.armed
            await asyncio.wait_for(act.set_takeoff_altitude(5.0), 5.0)
            await asyncio.wait_for(act.takeoff(), 5.0)
            p = await first(tel.subscribe_position(), lambda p: p.relative_altitude_m > 4.99, 5.0)
            assert p.relative_altitude_m == pytest.approx(5.0, abs=0.01)
            await off.set_position_ned(PositionNedYaw(2.0, 3.0, -5.0, 0.0))
            await asyncio.wait_for(off.start(), 5.0)
            assert mock.mode == "OFFBOARD"
            t0 = time.monotonic()
            pv = await first(
                tel.subscribe_position_velocity_ned(),
                lambda x: abs(x.position.north_m - 2.0) < 0.01 and abs(x.position.east_m - 3.0) < 0.01,
                8.0,
            )
            assert time.monotonic() - t0 >= np.hypot(2.0, 3.0) / 3.0 * 0.8
            assert pv.position.down_m == pytest.approx(-5.0, abs=1e-3)
            np.testing.assert_allclose(mock.state.pos[0], mock.origin_xy + [3.0, 2.0], atol=0.02)
            await asyncio.wait_for(off.stop(), 5.0)
            assert mock.mode != "OFFBOARD"

    try:
        asyncio.run(asyncio.wait_for(main(), 45.0))
    finally:
        mock.stop()
