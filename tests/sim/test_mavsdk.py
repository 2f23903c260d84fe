"""MAVSDK-Python (the mavsdk-grpc package and the mavsdk_server it bundles) flies vehicle-sim
exactly as a user's script flies PX4 SITL: connect, wait until healthy and armable, arm in Hold,
send one set_attitude_rate, offboard.start, climb, offboard.stop, action.land, wait for the
auto-disarm. Every step has its own deadline, so a refusal fails at once with its reason."""

import asyncio
import os
import time

import mavsdk_grpc
from mavsdk_grpc import System
from mavsdk_grpc.offboard import AttitudeRate
from mavsdk_grpc.telemetry import FlightMode, LandedState

MAVSDK_SERVER = os.path.join(os.path.dirname(mavsdk_grpc.__file__), "bin", "mavsdk_server")

CLIMB_THRUST = 0.7  # normalised; the ground scenario's quad hovers at 0.49
CLIMB_TO_M = 2.0


async def first(stream, pred, timeout_s: float, what: str):
    """The first item of an async stream that satisfies `pred`, within `timeout_s`."""

    async def scan():
        async for item in stream:
            if pred(item):
                return item

    try:
        return await asyncio.wait_for(scan(), timeout_s)
    except asyncio.TimeoutError:
        raise AssertionError(f"{what}: nothing within {timeout_s} s") from None


async def fly(grpc_port: int) -> dict:
    """The user's script; returns what it saw, with times from the start."""
    seen = {}
    t0 = time.monotonic()
    drone = System(mavsdk_server_address="127.0.0.1", port=grpc_port)
    await asyncio.wait_for(drone.connect(), 10)
    await first(drone.core.connection_state(), lambda s: s.is_connected, 10, "connected")
    health = await first(
        drone.telemetry.health(),
        lambda h: h.is_armable and h.is_local_position_ok and h.is_home_position_ok,
        10,
        "healthy and armable",
    )
    seen["health"] = health
    await first(drone.telemetry.flight_mode(), lambda m: m == FlightMode.HOLD, 5, "in Hold")

    await asyncio.wait_for(drone.action.arm(), 5)
    await first(drone.telemetry.armed(), lambda a: a, 3, "armed")
    start = await first(drone.telemetry.position_velocity_ned(), lambda p: True, 3, "position")
    seen["z_start_m"] = start.position.down_m

    await drone.offboard.set_attitude_rate(AttitudeRate(0.0, 0.0, 0.0, CLIMB_THRUST))
    await asyncio.wait_for(drone.offboard.start(), 5)
    await first(drone.telemetry.flight_mode(), lambda m: m == FlightMode.OFFBOARD, 3, "in Offboard")
    top = await first(
        drone.telemetry.position_velocity_ned(),
        lambda p: p.position.down_m < start.position.down_m - CLIMB_TO_M,
        10,
        f"climbed {CLIMB_TO_M} m",
    )
    seen["z_top_m"] = top.position.down_m
    seen["climb_rate_mps"] = -top.velocity.down_m_s

    await asyncio.wait_for(drone.offboard.stop(), 5)
    await first(drone.telemetry.flight_mode(), lambda m: m == FlightMode.HOLD, 3, "Hold after offboard")
    await asyncio.wait_for(drone.action.land(), 5)
    await first(drone.telemetry.flight_mode(), lambda m: m == FlightMode.LAND, 3, "in Land")
    await first(drone.telemetry.armed(), lambda a: not a, 25, "disarmed after landing")
    seen["landed_state"] = await first(
        drone.telemetry.landed_state(), lambda s: s == LandedState.ON_GROUND, 3, "on the ground"
    )
    ground = await first(drone.telemetry.position_velocity_ned(), lambda p: True, 3, "position")
    seen["z_end_m"] = ground.position.down_m
    seen["elapsed_s"] = time.monotonic() - t0
    return seen


def test_a_mavsdk_script_arms_climbs_in_offboard_lands_and_disarms(processes, sim_bin, port_scheme):
    ports = port_scheme(1)
    grpc_port = port_scheme(1).gcs_port  # free for TCP too, and handed out to nobody else
    processes.start(
        [MAVSDK_SERVER, "-p", grpc_port, f"udpin://127.0.0.1:{ports.onboard_remote}"], name="mavsdk_server"
    )
    sim = processes.start(
        [sim_bin, "--vehicles", 1, "--ready-delay-s", 0.5, "--status-period-s", 0, "--no-gcs-link", *ports.args()],
        name="vehicle-sim",
    )
    seen = asyncio.run(asyncio.wait_for(fly(grpc_port), 50))
    assert seen["health"].is_armable
    assert abs(seen["z_start_m"]) < 0.05, "started on the ground"
    assert seen["z_top_m"] < seen["z_start_m"] - 2.0 and seen["climb_rate_mps"] > 0.5, seen
    assert abs(seen["z_end_m"]) < 0.05, "back on the ground"
    assert seen["elapsed_s"] < 40, seen
    assert sim.poll() is None, processes.output(sim)
