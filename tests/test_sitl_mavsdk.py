"""The SITL vehicle through an unmodified MAVSDK client (mavsdk 4.1.0, native), over UDP loopback."""

from __future__ import annotations

import asyncio
import math

import pytest
from mavsdk.asyncio import Autopilot, ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.offboard import OffboardError, VelocityNedYaw
from mavsdk.plugins.telemetry import FlightMode, LandedState

from tests.sitl_support.harness import start_sitl


async def connect(port: int):
    mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
    system = await mavsdk.first_autopilot(timeout_s=10.0)
    assert system is not None, "no autopilot discovered"
    return mavsdk, system


async def first(agen, predicate, timeout_s: float):
    async def scan():
        async for value in agen:
            if predicate(value):
                return value

    return await asyncio.wait_for(scan(), timeout_s)


@pytest.fixture(params=["simple", "jsbsim"])
def sitl(request):
    running = start_sitl(fdm=request.param)
    yield running
    running.stop()


async def test_full_flight_through_mavsdk(sitl):
    mavsdk, system = await connect(sitl.mavlink_port)
    try:
        assert await system.autopilot_type() == Autopilot.PX4
        telemetry, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
        assert await first(telemetry.subscribe_health_all_ok(), bool, 10.0)

        await action.set_takeoff_altitude(2.5)
        await action.arm()
        await action.takeoff()
        await first(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 20.0)  # take-off done
        pv = await telemetry.position_velocity_ned()
        assert pv.position.down_m == pytest.approx(-2.5, abs=0.15)

        await offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        await offboard.start()
        await first(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD, 3.0)
        start = (await telemetry.position_velocity_ned()).position
        await offboard.set_velocity_ned(VelocityNedYaw(1.0, 0.0, 0.0, 0.0))
        await asyncio.sleep(3.0)
        await offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        await asyncio.sleep(1.5)
        end = (await telemetry.position_velocity_ned()).position
        # 3 s at 1 m/s, with PX4-like acceleration at both ends: about 3 m north, no drift east.
        assert end.north_m - start.north_m == pytest.approx(3.0, abs=0.35)
        assert abs(end.east_m - start.east_m) < 0.1
        assert abs(end.down_m - start.down_m) < 0.3

        await offboard.stop()
        await action.land()
        await first(telemetry.subscribe_landed_state(), lambda s: s == LandedState.ON_GROUND, 15.0)
        # COM_DISARM_LAND = 2 s after touchdown.
        assert await first(telemetry.subscribe_armed(), lambda armed: not armed, 6.0) is False
        events = [e.kind for e in sitl.sim.px4.events]
        assert "landed" in events and events[-1] == "disarmed"
    finally:
        mavsdk.destroy()


async def test_offboard_needs_a_setpoint_and_params_round_trip(sitl):
    mavsdk, system = await connect(sitl.mavlink_port)
    try:
        offboard, param = OffboardAsync(system), ParamAsync(system)
        with pytest.raises(OffboardError):
            await offboard.start()  # MAVSDK refuses locally; the raw refusal is in test_sitl_mavlink

        assert await param.get_param_float("MIS_TAKEOFF_ALT") == pytest.approx(2.5)
        await param.set_param_float("MIS_TAKEOFF_ALT", 3.25)
        assert await param.get_param_float("MIS_TAKEOFF_ALT") == pytest.approx(3.25)
        assert await param.get_param_int("COM_OBL_RC_ACT") == 0
        await param.set_param_int("COM_OBL_RC_ACT", 4)
        assert await param.get_param_int("COM_OBL_RC_ACT") == 4
        assert sitl.sim.px4.params["COM_OBL_RC_ACT"] == 4
        await param.set_param_float("MPC_XY_VEL_MAX", 1.2)
        assert sitl.sim.px4.model.limits.xy_vel_max_mps == pytest.approx(1.2)  # the vehicle obeys its params
        all_params = await param.get_all_params()
        names = {p.name for p in all_params.float_params} | {p.name for p in all_params.int_params}
        assert {
            "COM_OF_LOSS_T",
            "COM_OBL_RC_ACT",
            "COM_DISARM_LAND",
            "COM_DISARM_PRFLT",
            "MIS_TAKEOFF_ALT",
            "MPC_XY_VEL_MAX",
            "MPC_Z_VEL_MAX_UP",
            "MPC_Z_VEL_MAX_DN",
            "MPC_ACC_HOR",
        } <= names
        assert not math.isnan(next(p.value for p in all_params.float_params if p.name == "COM_OF_LOSS_T"))
    finally:
        mavsdk.destroy()


async def test_offboard_loss_failsafe_when_the_client_dies(sitl):
    """A flight process that dies mid-offboard stops MAVSDK's setpoint stream: PX4's failsafe takes over."""
    mavsdk, system = await connect(sitl.mavlink_port)
    telemetry, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
    assert await first(telemetry.subscribe_health_all_ok(), bool, 10.0)
    await action.arm()
    await action.takeoff()
    await first(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 20.0)
    await offboard.set_velocity_ned(VelocityNedYaw(0.3, 0.0, 0.0, 0.0))
    await offboard.start()
    await first(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD, 3.0)
    mavsdk.destroy()  # the client is gone: no more setpoints
    for _ in range(40):
        await asyncio.sleep(0.1)
        if sitl.sim.px4.mode != sitl.sim.px4.mode.OFFBOARD:
            break
    failsafes = [e for e in sitl.sim.px4.events if e.kind == "failsafe"]
    assert failsafes and "offboard signal lost" in failsafes[-1].text
    assert sitl.sim.px4.mode.label == "POSCTL"  # COM_OBL_RC_ACT = 0: position mode, holding
    assert sitl.sim.px4.armed and not sitl.sim.px4.crashed
