"""Benchmark (not a test): the velocity response of a SITL vehicle model, fitted to the brake guard's model.

    .venv/bin/python tests/benchmarks/vehicle_response.py [--fdm jsbsim|simple]

The vehicle (`sitl.runner.make_model`, PX4's cascade as the SITL flies it for `jsbsim`) takes off to 2 m
and hovers; then each experiment flies velocity setpoints as the bench sends them (held for 0.04 s, the
control period, the model stepped at its own step) and records the velocity at every model step:
- horizontal: steps 0 -> 1.5 m/s, 1.5 -> 0 (a brake), 1.5 -> -1.5 (a reverse brake), 0.5 -> 1.5, and a ramp
  1.5 -> 0 at 2 m/s^2 (how a policy brakes);
- vertical (from 10 m up): steps 0 -> 1 m/s down, 1 m/s down -> 0, 0 -> 1 m/s up, 1 m/s up -> 0.

Each axis is fitted (least squares on a grid, over all its experiments at once) to the guard's model
(`policies.guard.GuardConfig`): the command takes effect after a dead time T_d, and then the velocity
follows it as a first-order lag of time constant tau whose acceleration is limited to A:

    dv/dt = clip((u(t - T_d) - v) / tau, -A, A)

Prints the fitted figures, the RMS error of the fit, and for each brake the distance flown from the moment
the brake was commanded to the stop, measured and as the fitted model predicts (markdown).
"""

from __future__ import annotations

import argparse
import itertools
import os
import platform

import numpy as np

from sitl.runner import make_model
from sitl.vehicle import Setpoint

CONTROL_S = 0.04
MODEL_DT_S = {"jsbsim": 0.004, "simple": 0.01}


def hover(model, dt_s: float, altitude_m: float) -> None:
    model.reset(np.zeros(3), 0.0)
    for _ in range(round((6.0 + altitude_m) / dt_s)):
        model.step(dt_s, Setpoint(position_ned=np.array([0.0, 0.0, -altitude_m]), yaw_rad=0.0), True)


def fly(fdm: str, axis: int, profile) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(times s, commanded speed along axis, measured velocity along axis): the vehicle hovering (at 2 m;
    10 m for the vertical axis, which flies 2 m before t = 0), then `profile(t)` (m/s along axis) sent
    every CONTROL_S from t = 0, after 2 s at profile(0)."""
    dt_s = MODEL_DT_S[fdm]
    model = make_model(fdm)
    hover(model, dt_s, 10.0 if axis == 2 else 2.0)
    per = round(CONTROL_S / dt_s)
    times, commands, velocities = [], [], []
    t = -2.0
    while t < 4.0 - 1e-9:
        u = float(profile(max(t, 0.0)))
        vector = np.zeros(3)
        vector[axis] = u
        for _ in range(per):
            state = model.step(dt_s, Setpoint(velocity_ned=vector, yaw_rad=0.0), True)
            t += dt_s
            if t > -0.5:
                times.append(t)
                commands.append(u)
                velocities.append(float(state.velocity_ned[axis]))
    return np.array(times), np.array(commands), np.array(velocities)


def simulate(times, commands, v0, dead_s, tau_s, accel, dt_s):
    """The guard's model on the recorded command (its value at each sample, delayed by dead_s)."""
    out = np.empty_like(times)
    v = v0
    shift = round(dead_s / dt_s)
    for i in range(len(times)):
        u = commands[max(i - shift, 0)]
        v += dt_s * min(max((u - v) / tau_s, -accel), accel)
        out[i] = v
    return out


def stop_distance(times, commands, velocities, t_brake=0.0):
    """Distance flown along the axis from t_brake until the speed first falls to 2 % of its value then
    (m), or nan."""
    after = times >= t_brake - 1e-9
    t, v = times[after], velocities[after]
    sign = np.sign(v[0])
    crossed = np.nonzero(v * sign <= 0.02 * abs(v[0]))[0]
    if len(crossed) == 0:
        return float("nan")
    k = crossed[0]
    return float(abs(np.sum(v[:k]) * (t[1] - t[0])))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--fdm", default="jsbsim", choices=("jsbsim", "simple"))
    args = parser.parse_args()
    dt_s = MODEL_DT_S[args.fdm]

    def ramp(t, start=1.5, end=0.0, rate=2.0):
        return max(end, start - rate * t)

    experiments = {
        "horizontal": [
            ("step 0 -> 1.5", lambda t: 1.5 if t > 0 else 0.0, False),
            ("brake 1.5 -> 0", lambda t: 0.0 if t > 0 else 1.5, True),
            ("reverse 1.5 -> -1.5", lambda t: -1.5 if t > 0 else 1.5, True),
            ("step 0.5 -> 1.5", lambda t: 1.5 if t > 0 else 0.5, False),
            ("ramp 1.5 -> 0 at 2 m/s^2", lambda t: ramp(t) if t > 0 else 1.5, True),
        ],
        "vertical": [
            ("step 0 -> 1 down", lambda t: 1.0 if t > 0 else 0.0, False),
            ("brake 1 down -> 0", lambda t: 0.0 if t > 0 else 1.0, True),
            ("step 0 -> 1 up", lambda t: -1.0 if t > 0 else 0.0, False),
            ("brake 1 up -> 0", lambda t: 0.0 if t > 0 else -1.0, True),
        ],
    }
    print(f"Machine: {platform.platform()}, {platform.processor() or platform.machine()}, cpu_count {os.cpu_count()}")
    print(f"Vehicle model: {args.fdm}, model step {dt_s} s, command held {CONTROL_S} s\n")
    fits = {}
    for axis_name, runs in experiments.items():
        axis = 0 if axis_name == "horizontal" else 2
        flown = [(name, *fly(args.fdm, axis, profile), brake) for name, profile, brake in runs]
        best = None
        for dead_s, tau_s, accel in itertools.product(
            np.arange(0.0, 0.30001, 0.02), np.arange(0.05, 1.0001, 0.025), (1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 5.0, 8.0)
        ):
            sse = 0.0
            for _, t, u, v, _ in flown:
                sse += float(np.sum((simulate(t, u, v[0], dead_s, tau_s, accel, dt_s) - v) ** 2))
            if best is None or sse < best[0]:
                best = (sse, dead_s, tau_s, accel)
        sse, dead_s, tau_s, accel = best
        n = sum(len(t) for _, t, *_ in flown)
        fits[axis_name] = (dead_s, tau_s, accel)
        print(
            f"## {axis_name}: dead time {dead_s:.2f} s, time constant {tau_s:.3f} s, acceleration limit "
            f"{accel:.1f} m/s^2 (RMS error {np.sqrt(sse / n):.3f} m/s)\n"
        )
        print(
            "| experiment | measured: 10 % / 63 % / 90 % of the step s | overshoot m/s "
            "| stop distance m: measured | model |"
        )
        print("| --- | --- | ---: | ---: | ---: |")
        for name, t, u, v, brake in flown:
            after = t >= 0
            v0, v1 = v[after][0], u[-1]
            frac = (v[after] - v0) / (v1 - v0)
            marks = []
            for level in (0.1, 0.63, 0.9):
                hit = np.nonzero(frac >= level)[0]
                marks.append(f"{t[after][hit[0]]:.2f}" if len(hit) else "-")
            overshoot = float(np.max((v[after] - v1) * np.sign(v1 - v0)))
            model = simulate(t, u, v[0], dead_s, tau_s, accel, dt_s)
            measured = stop_distance(t, u, v) if brake else float("nan")
            predicted = stop_distance(t, u, model) if brake else float("nan")
            print(f"| {name} | {' / '.join(marks)} | {max(overshoot, 0.0):.3f} | {measured:.3f} | {predicted:.3f} |")
        print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
