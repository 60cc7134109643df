"""The SITL's two vehicle models (simple numpy, JSBSim) behind one interface, and the controller they share.

Every behaviour is checked on both models with the same setpoints; the simple model is held to its
limits exactly, the JSBSim one (a rigid body with motor lag under a PID cascade) within a tolerance.
Simulated time only: nothing here depends on the wall clock.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from perception.frames import quat_wxyz_to_euler, quat_wxyz_to_matrix, wrap_pi
from sitl.control import (
    GRAVITY_MPS2,
    QuadXGeometry,
    QuadXMixer,
    SetpointTracker,
    acceleration_to_thrust,
    body_z_to_quaternion,
    limit_velocity,
    position_to_velocity,
)
from sitl.dynamics_jsbsim import N_TO_LBF, NM_TO_LBFFT, JsbsimQuadModel, hover_thrust_per_motor_n
from sitl.dynamics_simple import SimpleQuadModel
from sitl.vehicle import Limits, Setpoint, VehicleState

DT_S = 0.02  # the PX4 emulation's step (50 Hz); JSBSim runs 5 steps of 1/250 s inside each
HOVER_NED = np.array([0.0, 0.0, -2.5])
MODELS = ["simple", "jsbsim"]


def make_model(kind: str, limits: Limits | None = None, **kwargs):
    limits = limits or Limits()
    return SimpleQuadModel(limits=limits, **kwargs) if kind == "simple" else JsbsimQuadModel(limits=limits, **kwargs)


def fly(model, setpoint: Setpoint | None, seconds: float, armed: bool = True) -> list[VehicleState]:
    return [model.step(DT_S, setpoint, armed) for _ in range(round(seconds / DT_S))]


def take_off_and_hover(model, seconds: float = 10.0) -> VehicleState:
    """From the ground to HOVER_NED, settled."""
    return fly(model, Setpoint(position_ned=HOVER_NED, yaw_rad=0.0), seconds)[-1]


def tilt_rad(state: VehicleState) -> float:
    """Angle between the body z axis and the NED down axis."""
    return math.acos(min(1.0, quat_wxyz_to_matrix(state.quaternion_wxyz)[2, 2]))


def sampled_acceleration(states: list[VehicleState]) -> np.ndarray:
    """(n-1, 3) mean acceleration between consecutive states, from their velocities."""
    v = np.array([s.velocity_ned for s in states])
    return np.diff(v, axis=0) / DT_S


@pytest.fixture(params=MODELS)
def kind(request) -> str:
    return request.param


# ---- both models ------------------------------------------------------------------------------------


def test_reset_is_at_rest_on_the_ground(kind):
    model = make_model(kind)
    s = model.reset(np.array([3.0, -2.0, 0.0]), yaw_rad=0.5)
    assert s.on_ground
    np.testing.assert_allclose(s.position_ned, [3.0, -2.0, 0.0], atol=1e-3)
    np.testing.assert_allclose(s.velocity_ned, 0.0, atol=1e-3)
    assert quat_wxyz_to_euler(s.quaternion_wxyz)[2] == pytest.approx(0.5, abs=1e-3)
    assert model.state is s


def test_clock_follows_the_callers_steps(kind):
    model = make_model(kind)
    model.reset(np.zeros(3))
    for _ in range(7):
        s = model.step(0.01, None, True)
    assert s.t_s == pytest.approx(0.07, abs=1.0 / 250.0)  # within one JSBSim step of 1/250 s


def test_hover_holds_altitude(kind):
    model = make_model(kind)
    model.reset(np.zeros(3))
    take_off_and_hover(model, 10.0)
    states = fly(model, Setpoint(position_ned=HOVER_NED), 5.0)
    positions = np.array([s.position_ned for s in states])
    assert np.abs(positions[:, 2] - HOVER_NED[2]).max() < 0.03
    assert np.linalg.norm(positions[:, :2], axis=1).max() < 0.03
    assert not any(s.on_ground for s in states)


def test_no_setpoint_in_the_air_hovers_where_it_is(kind):
    model = make_model(kind)
    model.reset(np.zeros(3))
    take_off_and_hover(model)
    fly(model, Setpoint(velocity_ned=np.array([1.0, 0.0, 0.0])), 2.0)
    released = model.state.position_ned.copy()
    states = fly(model, None, 8.0)
    assert np.linalg.norm(states[-1].position_ned - released) < 1.2  # it brakes from 1 m/s, then holds
    assert np.linalg.norm(states[-1].velocity_ned) < 0.03
    assert states[-1].position_ned[2] == pytest.approx(released[2], abs=0.05)


def test_climb_respects_z_vel_max_up(kind):
    limits = Limits()
    model = make_model(kind, limits)
    model.reset(np.zeros(3))
    take_off_and_hover(model)
    states = fly(model, Setpoint(velocity_ned=np.array([0.0, 0.0, -3.0])), 4.0)  # three times the limit
    climb_rates = -np.array([s.velocity_ned[2] for s in states])
    # JSBSim flies PX4's vertical PI (MPC_Z_VEL_P/I_ACC 4 / 2), which overshoots a velocity step a little.
    tolerance = 1e-9 if kind == "simple" else 0.1
    assert climb_rates.max() <= limits.z_vel_max_up_mps + tolerance
    assert climb_rates[-1] == pytest.approx(limits.z_vel_max_up_mps, abs=0.03)


def test_limits_set_in_flight_take_effect(kind):
    """The PX4 emulation assigns model.limits when an MPC_* parameter is set."""
    model = make_model(kind)
    model.reset(np.zeros(3))
    take_off_and_hover(model)
    model.limits = Limits(z_vel_max_up_mps=0.5, xy_vel_max_mps=0.8)
    states = fly(model, Setpoint(velocity_ned=np.array([3.0, 0.0, -3.0])), 4.0)
    assert -states[-1].velocity_ned[2] == pytest.approx(0.5, abs=0.03)
    assert states[-1].velocity_ned[0] == pytest.approx(0.8, abs=0.08)  # JSBSim: PX4's PID overshoot, settling


def test_velocity_step_north(kind):
    limits = Limits()
    model = make_model(kind, limits)
    model.reset(np.zeros(3))
    take_off_and_hover(model)
    states = fly(model, Setpoint(velocity_ned=np.array([1.0, 0.0, 0.0]), yaw_rad=0.0), 5.0)
    v_north = np.array([s.velocity_ned[0] for s in states])
    t_90 = (np.argmax(v_north >= 0.9) + 1) * DT_S
    assert v_north.max() >= 0.9
    assert t_90 <= 1.5  # PX4 with its default velocity gains: about a second
    if kind == "simple":  # first order: no overshoot
        assert v_north.max() <= 1.0 + 1e-9
        assert v_north[-1] == pytest.approx(1.0, abs=1e-3)
    else:  # PX4's velocity PID (MPC_XY_VEL_P/I/D_ACC 1.8 / 0.4 / 0.2) overshoots a step by ~8 %, slowly settling
        assert v_north.max() <= 1.12
        assert v_north[-1] == pytest.approx(1.0, abs=0.06)
    acc_xy = np.linalg.norm(sampled_acceleration(states)[:, :2], axis=1)
    if kind == "simple":
        assert acc_xy.max() <= limits.acc_hor_mps2 + 1e-9
        assert max(np.linalg.norm(s.acceleration_ned[:2]) for s in states) <= limits.acc_hor_mps2 + 1e-9
    else:
        assert acc_xy.max() <= 1.15 * limits.acc_hor_mps2


@pytest.mark.parametrize("tilt_max_deg", [10.0, 45.0])
def test_tilt_stays_within_tilt_max(kind, tilt_max_deg):
    # An acceleration limit the tilt limit must cut: 6 m/s^2 needs 31 deg.
    limits = Limits(acc_hor_mps2=6.0, xy_vel_max_mps=3.0, tilt_max_rad=math.radians(tilt_max_deg))
    model = make_model(kind, limits)
    model.reset(np.zeros(3))
    take_off_and_hover(model)
    states = fly(model, Setpoint(velocity_ned=np.array([3.0, 0.0, 0.0])), 3.0)
    states += fly(model, Setpoint(velocity_ned=np.array([-3.0, 2.0, 0.0])), 3.0)
    tilts = np.array([tilt_rad(s) for s in states])
    tolerance = 1e-6 if kind == "simple" else math.radians(3.0)
    assert tilts.max() <= limits.tilt_max_rad + tolerance
    assert tilts.max() >= min(limits.tilt_max_rad, math.radians(25.0)) - math.radians(3.0)  # it did tilt


def test_yaw_goes_to_the_yaw_setpoint(kind):
    limits = Limits()
    model = make_model(kind, limits)
    model.reset(np.zeros(3))
    take_off_and_hover(model)
    states = fly(model, Setpoint(position_ned=HOVER_NED, yaw_rad=2.0), 6.0)
    yaws = np.array([quat_wxyz_to_euler(s.quaternion_wxyz)[2] for s in states])
    assert wrap_pi(yaws[-1] - 2.0) == pytest.approx(0.0, abs=0.02)
    yaw_rates = np.abs([wrap_pi(b - a) for a, b in zip(yaws[:-1], yaws[1:], strict=True)]) / DT_S
    # The yaw setpoint is slewed at MPC_YAWRAUTO_MAX; JSBSim's vehicle lags it (MC_YAW_P 2.8, a slow yaw
    # rate loop, as PX4's) and catches up a little faster than the slew.
    tolerance = 1e-6 if kind == "simple" else math.radians(25.0)
    assert yaw_rates.max() <= limits.yaw_rate_max_rad_s + tolerance
    assert np.linalg.norm(states[-1].position_ned - HOVER_NED) < 0.05  # it turned on the spot


def test_yaw_rate_setpoint_turns_at_that_rate(kind):
    model = make_model(kind)
    model.reset(np.zeros(3))
    take_off_and_hover(model)
    fly(model, Setpoint(position_ned=HOVER_NED, yaw_rate_rad_s=0.5), 2.0)  # spin up
    yaw_before = quat_wxyz_to_euler(model.state.quaternion_wxyz)[2]
    fly(model, Setpoint(position_ned=HOVER_NED, yaw_rate_rad_s=0.5), 2.0)
    yaw_after = quat_wxyz_to_euler(model.state.quaternion_wxyz)[2]
    assert wrap_pi(yaw_after - yaw_before) == pytest.approx(1.0, abs=0.05)


def test_disarmed_on_the_ground_stays_put(kind):
    model = make_model(kind)
    start = model.reset(np.array([3.0, -2.0, 0.0]), yaw_rad=0.5)
    states = fly(model, Setpoint(position_ned=np.array([3.0, -2.0, -5.0]), yaw_rad=2.0), 3.0, armed=False)
    assert all(s.on_ground for s in states)
    np.testing.assert_allclose(states[-1].position_ned, start.position_ned, atol=2e-3)
    np.testing.assert_allclose(states[-1].velocity_ned, 0.0, atol=1e-3)
    assert quat_wxyz_to_euler(states[-1].quaternion_wxyz)[2] == pytest.approx(0.5, abs=1e-3)


def test_armed_without_setpoint_stays_on_the_ground(kind):
    model = make_model(kind)
    model.reset(np.zeros(3))
    states = fly(model, None, 2.0) + fly(model, Setpoint(velocity_ned=np.array([1.0, 0.0, 0.0])), 1.0)
    assert all(s.on_ground for s in states)
    np.testing.assert_allclose(states[-1].position_ned, 0.0, atol=2e-3)


@pytest.mark.parametrize("how", ["velocity_down", "position_on_ground"])
def test_landing_ends_on_the_ground_and_stays(kind, how):
    model = make_model(kind)
    model.reset(np.zeros(3))
    take_off_and_hover(model)
    if how == "velocity_down":
        land = Setpoint(velocity_ned=np.array([0.0, 0.0, 0.7]))
    else:
        land = Setpoint(position_ned=np.array([0.0, 0.0, 0.0]))
    states = fly(model, land, 8.0)
    assert states[-1].on_ground
    touchdown = next(i for i, s in enumerate(states) if s.on_ground)
    after = states[touchdown + 25 :]  # half a second after the first contact
    assert all(s.on_ground for s in after)
    z = np.array([s.position_ned[2] for s in after])
    assert z.min() >= -0.01 and z.max() <= 0.0  # on the ground, never through it
    assert np.linalg.norm(states[-1].velocity_ned) < 0.01
    assert np.linalg.norm(states[-1].position_ned[:2]) < 0.1


def test_take_off_again_after_landing(kind):
    model = make_model(kind)
    model.reset(np.zeros(3))
    take_off_and_hover(model)
    fly(model, Setpoint(position_ned=np.zeros(3)), 6.0)
    assert model.state.on_ground
    s = take_off_and_hover(model)
    assert not s.on_ground
    assert s.position_ned[2] == pytest.approx(HOVER_NED[2], abs=0.05)


def test_disarmed_in_the_air_falls(kind):
    model = make_model(kind)
    model.reset(np.zeros(3))
    take_off_and_hover(model)
    states = fly(model, None, 0.3, armed=False)
    assert states[-1].velocity_ned[2] > 2.0  # g * 0.3 s = 2.9 m/s, less the motors' spin-down
    states = fly(model, None, 2.0, armed=False)
    assert states[-1].on_ground
    assert states[-1].position_ned[2] <= 0.0


def test_position_hold_against_a_steady_wind(kind):
    model = make_model(kind)
    model.reset(np.zeros(3))
    take_off_and_hover(model)
    model.set_wind(np.array([4.0, -3.0, 0.0]))  # 5 m/s from the north-west... towards the south-east
    pushed = fly(model, Setpoint(position_ned=HOVER_NED), 2.0)
    drift = np.array([s.position_ned - HOVER_NED for s in pushed])
    assert drift[:, 0].max() > 0.01 and drift[:, 1].min() < -0.01  # the wind pushes it downwind
    settled = fly(model, Setpoint(position_ned=HOVER_NED), 13.0)[-100:]
    errors = np.linalg.norm([s.position_ned - HOVER_NED for s in settled], axis=1)
    assert errors.max() < 0.05
    # It leans into the wind: the thrust has a component towards the north-west.
    thrust_direction = -quat_wxyz_to_matrix(settled[-1].quaternion_wxyz)[:, 2]
    assert thrust_direction[0] < -0.01 and thrust_direction[1] > 0.01


def test_turbulence_shakes_but_position_hold_holds(kind):
    model = make_model(kind)
    model.reset(np.zeros(3))
    take_off_and_hover(model)
    model.set_wind(np.array([3.0, 0.0, 0.0]), turbulence=True)
    states = fly(model, Setpoint(position_ned=HOVER_NED), 10.0)
    errors = np.linalg.norm([s.position_ned - HOVER_NED for s in states], axis=1)
    assert errors.max() < 1.0
    assert np.std([s.velocity_ned[0] for s in states[100:]]) > 1e-3  # the gusts do move it
    model.set_wind(np.zeros(3))


# ---- JSBSim only: units and the plant ---------------------------------------------------------------


def test_jsbsim_hover_thrust_in_newtons_gives_hover():
    """m g in N per the four motors, converted to lbf, holds the vehicle: the N -> lbf conversion."""
    model = JsbsimQuadModel()
    model.reset(np.zeros(3))
    take_off_and_hover(model)
    v_before = model.state.velocity_ned.copy()
    model.set_motor_thrusts_n(np.full(4, hover_thrust_per_motor_n()))
    after = model.run_open_loop(1.0)
    # Unconverted (N read as lbf) it would climb at 34 m/s^2; an error of 1 % would be 0.1 m/s here.
    assert abs(after.velocity_ned[2] - v_before[2]) < 0.02
    fdm = model._fdm
    assert fdm["forces/fbz-external-lbs"] == pytest.approx(-model.params.mass_kg * GRAVITY_MPS2 * N_TO_LBF, rel=1e-6)


def test_jsbsim_yaw_moment_in_newton_metres():
    model = JsbsimQuadModel()
    model.reset(np.zeros(3))
    model.set_motor_thrusts_n(np.array([1.0, 1.0, 0.0, 0.0]))  # the two counter-clockwise rotors
    model.run_open_loop(1.0 / 250.0)
    expected = 2.0 * model.params.geometry.moment_ratio_m * NM_TO_LBFFT  # 2 x 1 N x 0.05 m
    assert model._fdm["moments/n-external-lbsft"] == pytest.approx(expected, rel=1e-6)


def test_jsbsim_hover_without_integrators():
    """With the velocity and rate integrators off, nothing can trim out a units error: it still hovers."""
    model = JsbsimQuadModel(integrators_enabled=False)
    model.reset(np.zeros(3))
    take_off_and_hover(model, 10.0)
    states = fly(model, Setpoint(position_ned=HOVER_NED), 3.0)
    assert max(abs(s.position_ned[2] - HOVER_NED[2]) for s in states) < 0.01


def test_jsbsim_roll_torque_sign():
    """More thrust on the left rotors rolls right (positive roll, FRD), as the mixer assumes."""
    model = JsbsimQuadModel()
    model.reset(np.zeros(3))
    take_off_and_hover(model)
    hover = hover_thrust_per_motor_n()
    model.set_motor_thrusts_n(np.array([hover, hover + 0.2, hover + 0.2, hover]))  # 2 and 3 are on the left
    s = model.run_open_loop(0.1)
    assert s.angular_velocity_frd[0] > 0.05
    assert abs(s.angular_velocity_frd[1]) < 0.01


# ---- the controller's pieces ------------------------------------------------------------------------


def test_mixer_hover_and_torque_directions():
    geo = QuadXGeometry()
    mixer = QuadXMixer(geo)
    hover = mixer.mix(4.0 * 3.0, np.zeros(3))
    np.testing.assert_allclose(hover, 3.0)
    roll_right = mixer.mix(12.0, np.array([0.1, 0.0, 0.0]))
    assert roll_right[[1, 2]].min() > roll_right[[0, 3]].max()  # left motors (2, 3) push harder
    pitch_up = mixer.mix(12.0, np.array([0.0, 0.1, 0.0]))
    assert pitch_up[[0, 2]].min() > pitch_up[[1, 3]].max()  # front motors (1, 3)
    yaw_right = mixer.mix(12.0, np.array([0.0, 0.0, 0.1]))
    assert yaw_right[[0, 1]].min() > yaw_right[[2, 3]].max()  # counter-clockwise motors (1, 2)
    wrench = geo.effectiveness @ yaw_right
    assert wrench[0] == pytest.approx(12.0) and wrench[3] > 0.0


def test_mixer_saturation_keeps_limits_and_roll_first():
    geo = QuadXGeometry()
    motors = QuadXMixer(geo).mix(30.0, np.array([1.0, 0.0, 1.0]))
    assert motors.min() >= geo.thrust_min_n and motors.max() <= geo.thrust_max_n
    assert (geo.effectiveness @ motors)[1] > 0.5 * geo.torque_authority_nm[0]  # roll kept


@settings(max_examples=200, deadline=None)
@given(
    thrust_n=st.floats(0.0, 50.0),
    torque=st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(-1.0, 1.0)),
)
# Roll and pitch alone push a motor below its idle thrust; the yaw brings it back in.
@example(thrust_n=9.0, torque=(-0.25, -0.25, -0.25))
def test_mixer_stays_within_motor_limits_and_is_exact_when_it_can_be(thrust_n, torque):
    geo = QuadXGeometry()
    mixer = QuadXMixer(geo)
    motors = mixer.mix(thrust_n, np.array(torque))
    assert motors.min() >= geo.thrust_min_n - 1e-12 and motors.max() <= geo.thrust_max_n + 1e-12
    unconstrained = mixer.allocation @ np.array([thrust_n, *(np.array(torque) * geo.torque_authority_nm)])
    if unconstrained.min() >= geo.thrust_min_n and unconstrained.max() <= geo.thrust_max_n:
        np.testing.assert_allclose(motors, unconstrained, atol=1e-9)


def test_thrust_tilt_limit_keeps_the_vertical():
    f = acceleration_to_thrust(np.array([20.0, 0.0, 0.0]), math.radians(30.0))
    assert f[2] == pytest.approx(-GRAVITY_MPS2)
    assert math.atan2(math.hypot(f[0], f[1]), -f[2]) == pytest.approx(math.radians(30.0))


def test_body_z_to_quaternion_level_and_tilted():
    q = body_z_to_quaternion(np.array([0.0, 0.0, 1.0]), 1.0)
    np.testing.assert_allclose(quat_wxyz_to_euler(q), [0.0, 0.0, 1.0], atol=1e-12)
    # Thrust (-body z) tilted north: nose down (negative pitch) at yaw 0.
    z_b = np.array([-math.sin(0.2), 0.0, math.cos(0.2)])
    roll, pitch, yaw = quat_wxyz_to_euler(body_z_to_quaternion(z_b, 0.0))
    assert pitch == pytest.approx(-0.2) and roll == pytest.approx(0.0, abs=1e-12)


def test_limit_velocity_and_land_target():
    limits = Limits()
    v = limit_velocity(np.array([3.0, 4.0, -5.0]), limits)
    assert np.linalg.norm(v[:2]) == pytest.approx(limits.xy_vel_max_mps)
    assert v[2] == -limits.z_vel_max_up_mps
    tracker = SetpointTracker(limits)
    tracker.reset(0.0, 0.0)
    targets = tracker.update(Setpoint(position_ned=np.array([1.0, 2.0, 0.0])), np.zeros(3), 0.02)
    assert targets.position_ned[2] > 0.0  # "on the ground" means land: aim below it


def test_jsbsim_refuses_params_that_are_not_the_aircraft():
    from sitl.dynamics_jsbsim import QuadParams

    with pytest.raises(ValueError, match="mass_kg"):
        JsbsimQuadModel(params=QuadParams(mass_kg=2.0))


def test_nan_means_not_commanded():
    """As in PX4's trajectory_setpoint: NaN yaw is no yaw, a NaN altitude leaves z to the velocity."""
    tracker = SetpointTracker(Limits())
    tracker.reset(0.3, 0.0)
    sp = Setpoint(position_ned=np.array([1.0, 0.0, np.nan]), velocity_ned=np.array([0.0, 0.0, -0.5]), yaw_rad=np.nan)
    targets = tracker.update(sp, np.array([0.0, 0.0, -2.0]), 0.02)
    assert targets.yaw_rad == pytest.approx(0.3)
    v = position_to_velocity(targets, np.array([0.0, 0.0, -2.0]), Limits())
    np.testing.assert_allclose(v, [0.95, 0.0, -0.5])
