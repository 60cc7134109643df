"""Benchmark (not a test): steps per second of the SITL's two vehicle models, one vehicle each.

    .venv/bin/python tests/benchmarks/bench_dynamics.py [--seconds 60]

Each model takes off, then flies a box of velocity and position setpoints with yaw changes for the given
simulated time, stepped as the PX4 emulation steps it (dt = 0.02 s, 50 Hz; JSBSim runs five 1/250 s
steps inside each). Prints a markdown table: outer steps per second, and how many times faster than
real time the model runs on one core.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import jsbsim
import numpy as np

from sitl.dynamics_jsbsim import JsbsimQuadModel
from sitl.dynamics_simple import SimpleQuadModel
from sitl.vehicle import Setpoint

DT_S = 0.02


def setpoint_at(t_s: float) -> Setpoint:
    """A mission-like sequence: climb, then a velocity box with turns, then position holds (10 s phases)."""
    phase = int(t_s // 10.0) % 6
    if phase == 0:
        return Setpoint(position_ned=np.array([0.0, 0.0, -2.5]), yaw_rad=0.0)
    if phase in (1, 2, 3):
        direction = [np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, -0.2]), np.array([-1.0, -1.0, 0.2])][phase - 1]
        return Setpoint(velocity_ned=direction, yaw_rad=float(phase))
    return Setpoint(position_ned=np.array([2.0 * phase, 1.0, -3.0]), yaw_rate_rad_s=0.3)


def bench(model, seconds: float) -> tuple[float, float]:
    """(outer steps per second, real-time factor) of flying `seconds` of simulated time."""
    model.reset(np.zeros(3))
    steps = round(seconds / DT_S)
    setpoints = [setpoint_at(i * DT_S) for i in range(steps)]
    start = time.perf_counter()
    for sp in setpoints:
        model.step(DT_S, sp, True)
    wall_s = time.perf_counter() - start
    return steps / wall_s, seconds / wall_s


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="simulated seconds per model")
    args = parser.parse_args()
    print(f"machine: {platform.platform()}, {platform.machine()}, os.cpu_count() = {os.cpu_count()}")
    print(f"python {platform.python_version()}, numpy {np.__version__}, jsbsim {jsbsim.__version__}")
    print()
    print("| model | step dt (s) | inner steps per step | steps/s | x real time |")
    print("| --- | --- | --- | --- | --- |")
    for name, model, inner in [
        ("simple (numpy)", SimpleQuadModel(), 1),
        ("jsbsim (250 Hz, full cascade)", JsbsimQuadModel(), 5),
    ]:
        steps_per_s, realtime = bench(model, args.seconds)
        print(f"| {name} | {DT_S} | {inner} | {steps_per_s:,.0f} | {realtime:,.0f} |")


if __name__ == "__main__":
    main()
