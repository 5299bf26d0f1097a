"""A real MAVSDK (4.x, the native binding with an asyncio API) flies the SITL over its GCS link.

MAVSDK 4 calls the C++ library in process: there is no mavsdk_server and no gRPC port.
"""

from __future__ import annotations

import asyncio

import pytest
from sitl_harness import Sitl

from mavquad.loopback import free_udp_port, sitl_links

mavsdk_asyncio = pytest.importorskip("mavsdk.asyncio", reason="the mavsdk package is not installed")
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import Attitude, OffboardAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync  # noqa: E402

TIMEOUT_S = 10.0


async def first(stream, condition=lambda value: True, timeout: float = TIMEOUT_S):
    """First value of an async subscription meeting condition, within timeout seconds."""

    async def scan():
        async for value in stream:
            if condition(value):
                return value

    return await asyncio.wait_for(scan(), timeout)


async def connect(port: int):
    config = mavsdk_asyncio.Configuration.create_with_component_type(
        mavsdk_asyncio.ComponentType.GROUND_STATION
    )
    mavsdk = mavsdk_asyncio.Mavsdk(config)
    await mavsdk.add_any_connection(f"udpin://0.0.0.0:{port}")
    drone = await mavsdk.first_autopilot(timeout_s=TIMEOUT_S)
    assert drone is not None, "MAVSDK found no autopilot"
    return mavsdk, drone


def run_with_mavsdk(tmp_path, scenario, *sitl_args: str) -> None:
    """await scenario(drone) with MAVSDK on the GCS link of a SITL (no offboard link), which
    must then stop cleanly."""
    port = free_udp_port()
    sitl = Sitl([*sitl_links(None, gcs=port), *sitl_args], tmp_path / "sitl.log")

    async def connected():
        mavsdk, drone = await connect(port)
        try:
            await scenario(drone)
        finally:
            mavsdk.destroy()

    try:
        asyncio.run(connected())
    finally:
        sitl_rc = sitl.stop()
    assert sitl_rc == 0, sitl.log()


def test_mavsdk_discovers_reads_arms_takes_off_and_lands(tmp_path):
    async def scenario(drone):
        telemetry, action = TelemetryAsync(drone), ActionAsync(drone)
        pv = await first(telemetry.subscribe_position_velocity_ned())
        assert pv.position.down_m == pytest.approx(0.0, abs=0.01)
        euler = await first(telemetry.subscribe_attitude_euler())
        assert euler.roll_deg == pytest.approx(0.0, abs=0.1)
        assert await first(telemetry.subscribe_armed()) is False
        assert await first(telemetry.subscribe_in_air()) is False
        await asyncio.wait_for(action.arm(), TIMEOUT_S)
        assert await first(telemetry.subscribe_armed(), lambda armed: armed) is True
        await asyncio.wait_for(action.takeoff(), TIMEOUT_S)  # NAV_TAKEOFF, param7 NaN
        await first(telemetry.subscribe_in_air(), lambda in_air: in_air)
        pv = await first(
            telemetry.subscribe_position_velocity_ned(), lambda p: p.position.down_m < -0.9
        )
        assert abs(pv.position.north_m) < 0.1 and abs(pv.position.east_m) < 0.1
        await asyncio.wait_for(action.land(), TIMEOUT_S)
        await first(telemetry.subscribe_armed(), lambda armed: not armed)
        assert await first(telemetry.subscribe_in_air()) is False

    run_with_mavsdk(tmp_path, scenario, "--takeoff-altitude-m", "1.0", "--land-speed-mps", "1.0")


def test_mavsdk_flies_px4_offboard_attitude(tmp_path):
    """MAVSDK's own offboard flow (setpoint, arm, start) on the px4 profile: it climbs."""
    climb = Attitude(0.0, 0.0, 0.0, 0.6)

    async def scenario(drone):
        telemetry, action, offboard = (
            TelemetryAsync(drone),
            ActionAsync(drone),
            OffboardAsync(drone),
        )
        assert await first(telemetry.subscribe_flight_mode()) == FlightMode.POSCTL
        await offboard.set_attitude(climb)
        await asyncio.sleep(1.5)  # MAVSDK resends the setpoint at 20 Hz
        await asyncio.wait_for(action.arm(), TIMEOUT_S)
        await asyncio.wait_for(offboard.start(), TIMEOUT_S)
        await first(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD)
        await first(telemetry.subscribe_in_air(), lambda in_air: in_air)
        await first(telemetry.subscribe_position_velocity_ned(), lambda p: p.position.down_m < -0.5)

    run_with_mavsdk(tmp_path, scenario, "--profile", "px4")
