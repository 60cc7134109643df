"""The JSBSim vehicle model of the SITL: a quadrotor of our own, flown by the full PX4-like cascade.

JSBSim integrates the rigid body (6 DOF, WGS84 earth), the legs' ground reactions, the drag of the
air-relative velocity and the atmosphere's wind and turbulence. It has no engines: the four rotors are
external forces in the body frame (sitl/aircraft/dualtrack_quad/dualtrack_quad.xml) whose magnitudes
this module writes every 1/250 s from `sitl.control`'s cascade (position -> velocity -> acceleration ->
attitude -> rates -> quad-X mix) and a first-order motor model.

Units: JSBSim reads external forces in lbf and moments in lbf*ft whatever unit the XML names, so every
value is converted here (N_TO_LBF, NM_TO_LBFFT). State comes back in feet and ft/s and is converted to
PX4 local NED (m, m/s) around the home position (PX4 SITL's Zurich home by default) with a flat-earth
approximation of the WGS84 ellipsoid, good to millimetres over the few hundred metres a mission covers.

The vehicle (PX4's Gazebo iris class): 1.5 kg, inertia 0.029 / 0.029 / 0.055 kg m^2, quad X on 0.25 m
arms, 0.2..8 N per motor (thrust-to-weight 2.2), motor time constant 0.03 s, drag area 0.1 m^2, four legs
0.10 m below the CG.
"""

from __future__ import annotations

import ctypes
import io
import math
import os
import sys
from contextlib import contextmanager, redirect_stdout
from dataclasses import dataclass
from pathlib import Path

import jsbsim
import numpy as np

from perception.frames import euler_to_quat_wxyz, quat_wxyz_to_euler
from sitl.control import (
    GRAVITY_MPS2,
    MulticopterController,
    QuadXGeometry,
    SetpointTracker,
    position_to_velocity,
)
from sitl.vehicle import Limits, Setpoint, VehicleState

N_TO_LBF = 0.224809  # 1 N in lbf
NM_TO_LBFFT = 0.737562  # 1 N*m in lbf*ft
FT_TO_M = 0.3048
AIRCRAFT_ROOT = Path(__file__).resolve().parent  # holds aircraft/dualtrack_quad/dualtrack_quad.xml
AIRCRAFT_NAME = "dualtrack_quad"
JSBSIM_DT_S = 1.0 / 250.0

# WGS84, for the flat-earth conversion of geodetic offsets to metres.
_WGS84_A_M = 6378137.0
_WGS84_E2 = 6.69437999014e-3
try:
    _LIBC = ctypes.CDLL(None)  # the C library of this process, to flush C's stdout
except (OSError, TypeError):  # Windows has no such handle; JSBSim's messages just show there
    _LIBC = None


@dataclass(frozen=True)
class QuadParams:
    """The vehicle the XML describes; keep the two in step (mass, rotor layout, legs)."""

    mass_kg: float = 1.5  # <emptywt>
    geometry: QuadXGeometry = QuadXGeometry()  # arms 0.25 m (rotor locations in the XML), motor limits
    home_lat_deg: float = 47.397742  # PX4 SITL's home (Zurich)
    home_lon_deg: float = 8.545594
    leg_height_m: float = 0.10  # CG above the legs' contact points (<ground_reactions>)


@contextmanager
def _stdout_silenced():
    """JSBSim prints a banner and load messages: to the process's stdout, or to Python's sys.stdout where
    that is not the process's (under pytest, in a notebook). Send both away."""
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        with redirect_stdout(io.StringIO()):
            yield
    finally:
        if _LIBC is not None:
            _LIBC.fflush(None)  # std::cout writes through C's stdout buffer: empty it while it still goes nowhere
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


class JsbsimQuadModel:
    """The JSBSim quadrotor behind the `VehicleModel` interface.

    limits: PX4's limits the cascade flies within (default Limits()). params: the vehicle (default
    QuadParams(), which matches the XML).
    integrators_enabled: False turns off the velocity and rate integrators (for tests of the plant).
    turbulence_seed: seeds JSBSim's turbulence each time `set_wind` turns it on (reproducible gusts).
    `step(dt_s, ...)` runs as many JSBSim steps of 1/250 s as fit in the time asked for so far (5 for
    dt_s = 0.02; 2 or 3 for 0.01, so that the model's clock never drifts from the caller's by more than
    one JSBSim step), with the controller and the motor model at every one of them."""

    def __init__(
        self,
        limits: Limits | None = None,
        params: QuadParams | None = None,
        integrators_enabled: bool = True,
        turbulence_seed: int = 0,
    ) -> None:
        self.limits = limits = limits or Limits()
        self.params = params = params or QuadParams()
        self.controller = MulticopterController(mass_kg=params.mass_kg, limits=limits, geometry=params.geometry)
        self.controller.velocity.integrators_enabled = integrators_enabled
        self.controller.rate.integrators_enabled = integrators_enabled
        self.turbulence_seed = turbulence_seed
        self._tracker = SetpointTracker(limits)
        self._yaw_moment_per_thrust_m = params.geometry.moment_ratio_m * params.geometry.spin_ccw
        self._motor_alpha = 1.0 - math.exp(-JSBSIM_DT_S / params.geometry.motor_time_constant_s)
        lat0 = math.radians(params.home_lat_deg)
        denominator = 1.0 - _WGS84_E2 * math.sin(lat0) ** 2
        self._metres_per_rad_lat = _WGS84_A_M * (1.0 - _WGS84_E2) / denominator**1.5
        self._metres_per_rad_lon = _WGS84_A_M / math.sqrt(denominator) * math.cos(lat0)
        with _stdout_silenced():
            self._fdm = jsbsim.FGFDMExec(root_dir=str(AIRCRAFT_ROOT))
            self._fdm.set_debug_level(0)
            self._fdm.set_aircraft_path("aircraft")
            # No engines or systems: point both at our own folder so that nothing else is ever read.
            self._fdm.set_engine_path(f"aircraft/{AIRCRAFT_NAME}")
            self._fdm.set_systems_path(f"aircraft/{AIRCRAFT_NAME}")
            if not self._fdm.load_model(AIRCRAFT_NAME):
                raise RuntimeError(f"JSBSim could not load {AIRCRAFT_ROOT / 'aircraft' / AIRCRAFT_NAME}")
        self._fdm.set_dt(JSBSIM_DT_S)
        self._check_params_match_aircraft()
        self.motor_thrusts_n = np.zeros(4)
        self.reset(np.zeros(3), 0.0)

    def _check_params_match_aircraft(self) -> None:
        """QuadParams must describe the aircraft JSBSim loaded: its mass and rotor positions."""
        mass_kg = self._fdm["inertia/mass-slugs"] * 14.5939029
        if not math.isclose(mass_kg, self.params.mass_kg, rel_tol=1e-3):
            raise ValueError(
                f"QuadParams.mass_kg {self.params.mass_kg} kg, but {AIRCRAFT_NAME}.xml has {mass_kg:.4f} kg"
            )
        for i, (x_m, y_m) in enumerate(self.params.geometry.rotor_xy_frd_m):
            # JSBSim's structural frame: x aft, y right, inches (the CG is at its origin).
            x_xml = -self._fdm[f"external_reactions/rotor{i + 1}/location-x-in"] * 0.0254
            y_xml = self._fdm[f"external_reactions/rotor{i + 1}/location-y-in"] * 0.0254
            if abs(x_xml - x_m) > 1e-3 or abs(y_xml - y_m) > 1e-3:
                raise ValueError(f"rotor {i + 1} of QuadParams.geometry is not where {AIRCRAFT_NAME}.xml puts it")

    # ---- the VehicleModel interface ----------------------------------------------------------------

    @property
    def limits(self) -> Limits:
        """PX4's limits the cascade flies within; the PX4 emulation sets them when MPC_* parameters change."""
        return self._limits

    @limits.setter
    def limits(self, limits: Limits) -> None:
        self._limits = limits
        if hasattr(self, "controller"):  # every stage that limits reads the new ones from the next step
            self.controller.limits = limits
            self.controller.velocity.limits = limits
            self._tracker.limits = limits

    def reset(self, position_ned: np.ndarray, yaw_rad: float = 0.0) -> VehicleState:
        """At rest on the ground at position_ned (its z is the ground's), motors off, heading yaw_rad."""
        self._origin_ned = np.array(position_ned, dtype=float)
        fdm = self._fdm
        fdm["ic/lat-geod-deg"] = self.params.home_lat_deg
        fdm["ic/long-gc-deg"] = self.params.home_lon_deg
        fdm["ic/h-agl-ft"] = self.params.leg_height_m / FT_TO_M
        for name in ("u-fps", "v-fps", "w-fps", "p-rad_sec", "q-rad_sec", "r-rad_sec", "phi-deg", "theta-deg"):
            fdm[f"ic/{name}"] = 0.0
        fdm["ic/psi-true-deg"] = math.degrees(yaw_rad)
        self._set_motor_thrusts(np.zeros(4))
        self.motor_thrusts_n = np.zeros(4)
        if not fdm.run_ic():
            raise RuntimeError("JSBSim refused the initial conditions")
        for _ in range(int(0.5 / JSBSIM_DT_S)):  # let the legs settle on their springs
            fdm.run()
        self._rest_height_m = fdm["position/h-agl-ft"] * FT_TO_M  # CG height at rest: reported z = ground
        self._t_s = 0.0
        self._time_asked_s = 0.0
        self._tracker.reset(yaw_rad, float(self._origin_ned[2]))
        self.controller.reset()
        self._velocity_ned = self._read_velocity_ned()
        self._acceleration_ned = np.zeros(3)
        self._state = self._read_state()
        return self._state

    def step(self, dt_s: float, setpoint: Setpoint | None, armed: bool) -> VehicleState:
        """Advance by dt_s (s), in JSBSim steps of 1/250 s, under the setpoint; armed False is motors off."""
        self._time_asked_s += dt_s
        while self._t_s + 0.5 * JSBSIM_DT_S <= self._time_asked_s:
            self._control(setpoint, armed)
            self._run_jsbsim_step()
        return self._state

    def set_wind(self, wind_ned_mps: np.ndarray, turbulence: bool = False) -> None:
        """Steady wind (NED, m/s, the direction the air moves towards) in JSBSim's atmosphere; turbulence:
        MIL-F-8785C Dryden at low altitude, its intensity from the wind speed (at least 2 m/s)."""
        wind = np.asarray(wind_ned_mps, dtype=float) / FT_TO_M
        fdm = self._fdm
        fdm["atmosphere/wind-north-fps"] = wind[0]
        fdm["atmosphere/wind-east-fps"] = wind[1]
        fdm["atmosphere/wind-down-fps"] = wind[2]
        if turbulence:
            fdm["atmosphere/randomseed"] = self.turbulence_seed
            fdm["atmosphere/turb-type"] = 3  # ttMilspec: Dryden spectra
            fdm["atmosphere/turbulence/milspec/windspeed_at_20ft_AGL-fps"] = max(float(np.linalg.norm(wind)), 6.56)
            fdm["atmosphere/turbulence/milspec/severity"] = 3  # moderate
        else:
            fdm["atmosphere/turb-type"] = 0
            fdm["atmosphere/turbulence/milspec/severity"] = 0

    @property
    def state(self) -> VehicleState:
        return self._state

    # ---- control ---------------------------------------------------------------------------------------

    def _control(self, setpoint: Setpoint | None, armed: bool) -> None:
        """One controller step: the motor commands for the next JSBSim step."""
        s = self._state
        geo = self.params.geometry
        if not armed:
            command = np.zeros(4)
            self.controller.reset()
            self._tracker.reset(quat_wxyz_to_euler(s.quaternion_wxyz)[2], float(self._origin_ned[2]))
        else:
            targets = self._tracker.update(setpoint, s.position_ned, JSBSIM_DT_S)
            gains = self.controller.position_gains
            climbing = position_to_velocity(targets, s.position_ned, self.limits, gains)[2] < 0.0
            if s.on_ground and not climbing:
                # Landed and not asked to climb: PX4's land detector spools the motors down to idle.
                command = np.full(4, geo.thrust_min_n)
                self.controller.reset()
                self._tracker.yaw_setpoint_rad = quat_wxyz_to_euler(s.quaternion_wxyz)[2]
            else:
                out = self.controller.update(
                    targets,
                    s.position_ned,
                    s.velocity_ned,
                    s.acceleration_ned,
                    s.quaternion_wxyz,
                    s.angular_velocity_frd,
                    JSBSIM_DT_S,
                )
                command = out.motor_thrusts_n
        self.motor_thrusts_n = self.motor_thrusts_n + self._motor_alpha * (command - self.motor_thrusts_n)
        self._set_motor_thrusts(self.motor_thrusts_n)

    def set_motor_thrusts_n(self, thrusts_n: np.ndarray) -> None:
        """Writes four rotor thrusts (N, PX4 order) straight to JSBSim, bypassing the controller and the
        motor lag, until the next `step` recomputes them. For tests of the plant and of the units."""
        self.motor_thrusts_n = np.array(thrusts_n, dtype=float)
        self._set_motor_thrusts(self.motor_thrusts_n)

    def run_open_loop(self, duration_s: float) -> VehicleState:
        """Runs JSBSim for duration_s with the rotor thrusts left as they are (no controller)."""
        for _ in range(max(1, round(duration_s / JSBSIM_DT_S))):
            self._run_jsbsim_step()
        self._time_asked_s = self._t_s
        return self._state

    def _run_jsbsim_step(self) -> None:
        self._fdm.run()
        self._t_s += JSBSIM_DT_S
        velocity = self._read_velocity_ned()
        self._acceleration_ned = (velocity - self._velocity_ned) / JSBSIM_DT_S  # kinematic: dv/dt
        self._velocity_ned = velocity
        self._state = self._read_state()

    def _set_motor_thrusts(self, thrusts_n: np.ndarray) -> None:
        fdm = self._fdm
        for i in range(4):
            fdm[f"external_reactions/rotor{i + 1}/magnitude"] = float(thrusts_n[i]) * N_TO_LBF
        yaw_nm = float(np.dot(self._yaw_moment_per_thrust_m, thrusts_n))
        fdm["external_reactions/rotor-yaw/magnitude-lbsft"] = yaw_nm * NM_TO_LBFFT

    # ---- JSBSim state -> NED ---------------------------------------------------------------------------

    def _read_velocity_ned(self) -> np.ndarray:
        fdm = self._fdm
        return FT_TO_M * np.array(
            [fdm["velocities/v-north-fps"], fdm["velocities/v-east-fps"], fdm["velocities/v-down-fps"]]
        )

    def _read_state(self) -> VehicleState:
        fdm = self._fdm
        north = (fdm["position/lat-geod-rad"] - math.radians(self.params.home_lat_deg)) * self._metres_per_rad_lat
        east = (fdm["position/long-gc-rad"] - math.radians(self.params.home_lon_deg)) * self._metres_per_rad_lon
        height = fdm["position/h-agl-ft"] * FT_TO_M - self._rest_height_m
        on_ground = fdm["gear/wow"] > 0.5
        if on_ground:
            height = max(height, 0.0)  # the legs' springs give a few mm: the vehicle never reports below ground
        position = self._origin_ned + np.array([north, east, -height])
        q = euler_to_quat_wxyz(fdm["attitude/phi-rad"], fdm["attitude/theta-rad"], fdm["attitude/psi-rad"])
        rates = np.array([fdm["velocities/p-rad_sec"], fdm["velocities/q-rad_sec"], fdm["velocities/r-rad_sec"]])
        return VehicleState(
            t_s=self._t_s,
            position_ned=position,
            velocity_ned=self._velocity_ned.copy(),
            quaternion_wxyz=q,
            angular_velocity_frd=rates,
            acceleration_ned=self._acceleration_ned.copy(),
            on_ground=on_ground,
        )


def hover_thrust_per_motor_n(mass_kg: float = QuadParams.mass_kg) -> float:
    """The thrust (N) each of four motors makes in a hover: m g / 4."""
    return mass_kg * GRAVITY_MPS2 / 4.0
