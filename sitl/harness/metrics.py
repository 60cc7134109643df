"""The metrics of DESIGN.md, one definition for the bench, `dualtrack fly`, replay and the plots.

A run is a flown trajectory (times, positions) on the SITL's clock, together with the time the vehicle
reached the mission's start (the reference clock's zero). The metric window runs from that moment to the
first sample inside the goal radius, or to the last sample when the goal was never reached. Path length,
execution time and deviation are measured over the window; collisions and clearance over the whole
flight up to the window's end (a crash while climbing to the start is still a crash).

| name            | meaning                                                                    |
| success         | reached the goal radius before the timeout, with no collision              |
| collided        | the vehicle centre came within 0.25 m of an obstacle surface               |
| L_traj_m        | path length flown from the start point to the end                          |
| T_exec_s        | time from the start point to the goal (or to the end)                      |
| M_dev_m         | largest distance from the reference path (nearest point of the whole path) |
| min_clearance_m | smallest distance from the vehicle centre to any obstacle surface          |
| switches        | number of hand-overs between pi_trt and pi_cva                             |
| step_ms_p50/p99 | decision-core time per control step, raw cloud in, setpoint out            |
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np

from flight.mission import COLLISION_CLEARANCE_M, Mission
from policies.reference import Reference
from sitl.world import World

METRIC_KEYS = (
    "success",
    "collided",
    "L_traj_m",
    "T_exec_s",
    "M_dev_m",
    "min_clearance_m",
    "switches",
    "step_ms_p50",
    "step_ms_p99",
)
RUN_KEYS = METRIC_KEYS + ("mission", "agent", "seed")
Agent = Literal["dual", "single", "optim", "apf", "optim-guarded", "apf-guarded"]
AGENTS: tuple[str, ...] = ("dual", "single", "optim", "apf", "optim-guarded", "apf-guarded")


@dataclass(frozen=True)
class RunMetrics:
    """One run's metrics: exactly the keys of DESIGN.md plus mission, agent and seed.

    `min_clearance_m` is None in a world without obstacles, and the step times are None when no step
    was timed (JSON null: strict JSON has no infinity)."""

    success: bool
    collided: bool
    L_traj_m: float
    T_exec_s: float
    M_dev_m: float
    min_clearance_m: float | None
    switches: int
    step_ms_p50: float | None
    step_ms_p99: float | None
    mission: str
    agent: str
    seed: int

    def to_dict(self) -> dict:
        return asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, allow_nan=False)


def count_switches(policy: Sequence[str]) -> int:
    """Hand-overs between pi_trt and pi_cva: changes of the acting policy from one step to the next,
    counting only "trt" and "cva" steps (a "hold", when no policy may act, hands nothing over)."""
    acting = [p for p in policy if p in ("trt", "cva")]
    return int(sum(1 for a, b in zip(acting[:-1], acting[1:], strict=True) if a != b))


def compute_metrics(
    mission: Mission,
    times_s: np.ndarray,
    positions_ned: np.ndarray,
    *,
    start_time_s: float | None = None,
    world: World | None = None,
    reference: Reference | None = None,
    policy: Sequence[str] | None = None,
    step_ms: Sequence[float] | None = None,
    crashed: bool = False,
    agent: str = "dual",
    seed: int = 0,
) -> RunMetrics:
    """Metrics of one flight.

    times_s (K,) increasing, seconds on the world's clock (moving obstacles are where they are at these
    times); positions_ned (K, 3), the true vehicle centre. start_time_s: when the vehicle reached the
    mission's start and the reference clock started (default: the first sample). policy: the acting
    policy per control step ("trt" / "cva"), for `switches`. step_ms: decision-core time per step.
    crashed: the simulator reported a collision that the samples might not show.
    """
    t = np.asarray(times_s, dtype=float)
    p = np.asarray(positions_ned, dtype=float)
    if t.ndim != 1 or p.shape != (len(t), 3) or len(t) == 0:
        raise ValueError(f"need times (K,) and positions (K, 3) with K >= 1, got {t.shape} and {p.shape}")
    if np.any(np.diff(t) < 0.0):
        raise ValueError("times must be non-decreasing")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p))):
        raise ValueError("times and positions must be finite")
    world = world if world is not None else World.from_mission(mission)
    reference = reference if reference is not None else Reference.from_mission(mission)
    t_start = float(t[0]) if start_time_s is None else float(start_time_s)

    in_window = t >= t_start
    at_goal = in_window & (np.linalg.norm(p - mission.goal_ned, axis=1) <= mission.goal_radius_m)
    reached = bool(np.any(at_goal))
    end = int(np.argmax(at_goal)) if reached else len(t) - 1
    window = np.flatnonzero(in_window[: end + 1])

    flight = slice(0, end + 1)
    clearance = world.clearance(p[flight], t[flight]) if world.has_obstacles else np.array([np.inf])
    min_clearance = float(np.min(clearance))
    collided = bool(crashed or min_clearance < COLLISION_CLEARANCE_M)

    if len(window):
        wp = p[window]
        length = float(np.sum(np.linalg.norm(np.diff(wp, axis=0), axis=1)))
        t_exec = float(t[window[-1]] - t_start)
        m_dev = float(np.max(reference.distance_to_path(wp)))
    else:  # the flight ended before it reached the start
        length, t_exec, m_dev = 0.0, 0.0, float(reference.distance_to_path(p[-1]))
    success = reached and not collided and (t[end] - t_start) <= mission.timeout_s

    p50 = p99 = None
    if step_ms is not None and len(step_ms):
        p50, p99 = (float(v) for v in np.percentile(np.asarray(step_ms, dtype=float), [50, 99]))
    return RunMetrics(
        success=bool(success),
        collided=collided,
        L_traj_m=length,
        T_exec_s=t_exec,
        M_dev_m=m_dev,
        min_clearance_m=min_clearance if math.isfinite(min_clearance) else None,
        switches=count_switches(list(policy)) if policy is not None else 0,
        step_ms_p50=p50,
        step_ms_p99=p99,
        mission=mission.name,
        agent=agent,
        seed=int(seed),
    )
