"""What the policies see and what their actions mean: the one place that builds them.

Training (`policies/training/envs.py`), the flight-time decision core and replay all call these functions, so a
policy flies on exactly the vectors it was trained on. Pure: no clock, no I/O, numpy in, numpy out.

All vectors are PX4 local NED (metres, m/s). Errors are e = q_u - q (vehicle minus reference point), as
in the paper's eq. for S ("Trajectory Tracking"): e(t + k) = q_u(t) - q(t + k).

Layouts (float32, flat; `obs_dim(kind)` gives the size; defaults m = 5, 36 x 5 encoding; version 2):

- ``trt`` (pi_trt, the paper's S = {e(t), ..., e(t+m)} plus velocities), 3 (m + 1) + 6 = 24:
  [0 : 3(m+1)]     e(t + k * step_s) for k = 0..m, each clipped to a norm of error_clip_m and divided by it
  [3(m+1) : +3]    v / velocity_scale_mps, the measured velocity
  [3(m+1)+3 : +3]  c / velocity_scale_mps, the current velocity command (what the action changes)
- ``cva`` (pi_cva: l_p(t), e_g(t), v(t), plus the command), 180 + 3 + 6 = 189:
  [0 : 180]        the nearest-range encoding (perception.encoding.encode_nearest_range(...).ravel(),
                   elevation-major), each in [0, 1]
  [180 : 183]      q_u - p_rejoin, clipped to error_clip_m and divided by it (the rejoin point, see
                   `rejoin_point`; the episode's goal in training)
  [183 : 189]      v / velocity_scale_mps, c / velocity_scale_mps
- ``single`` (the appendix's S = {l_p(t), e(t), ..., e(t+m)} plus velocities), 180 + 18 + 6 = 204:
  [0 : 180]        the encoding, as for cva
  [180 : 204]      the trt observation

Action, all three: a = Delta v / (max_accel_mps2 * period_s), in [-1, 1]^3 (the paper's Delta v, executed
for Delta t = 0.04 s). `apply_action` turns it into the next velocity command.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from perception.encoding import EncodingConfig
from perception.jit import jit
from policies.reference import Reference

PolicyKind = Literal["trt", "cva", "single"]
KINDS: tuple[str, ...] = ("trt", "cva", "single")
ACT_DIM = 3


# pi_cva's rejoin point runs at most this far ahead of the vehicle's nearest path point with the clock
# (`rejoin_point`). With no cap, a vehicle the deviation governor keeps close behind a rack in the
# warehouse's U was sent across it towards the clock's point (2 of 5 seeds on JSBSim); a 1 m cap made
# pi_cva hug obstacles (docs/BENCHMARKS.md, "The governor's release and the rejoin point's lead").
REJOIN_LEAD_M = 4.0


@dataclass(frozen=True)
class ObservationConfig:
    """The observation layouts and the action's meaning. Change `version` with any change here that
    changes what a policy sees: a policy file records it, and loading refuses another.

    version: the layout's version string, written into every policy file.
    lookahead_steps: m of the paper, the reference points after q(t) that pi_trt sees.
    lookahead_step_s: time between two of them, seconds.
    error_clip_m: errors are clipped to this norm (metres), then divided by it: each error is in the unit ball.
    velocity_scale_mps: the measured velocity is divided by this (the vehicle's top speed).
    rejoin_ahead_m: pi_cva's target is this far along the path beyond where the vehicle is (`rejoin_point`).
    rejoin_lead_m: the most that the target's base point may run ahead of the vehicle's nearest path point
    with the reference clock, metres (REJOIN_LEAD_M), or None (no limit). The target does not change a
    policy's layout, and no policy was trained on it (training steers to the episode's goal): it is not
    part of `version`.
    max_speed_mps, max_accel_mps2, period_s: the paper's vehicle (1.5 m/s, 2 m/s^2, 0.04 s).
    encoding: the range image's grid (perception.encoding).
    """

    version: str = "dualtrack-obs-2"
    lookahead_steps: int = 5
    lookahead_step_s: float = 0.2
    error_clip_m: float = 3.0
    velocity_scale_mps: float = 1.5
    rejoin_ahead_m: float = 2.0
    rejoin_lead_m: float | None = REJOIN_LEAD_M
    max_speed_mps: float = 1.5
    max_accel_mps2: float = 2.0
    period_s: float = 0.04
    encoding: EncodingConfig = field(default_factory=EncodingConfig)

    def __post_init__(self) -> None:
        if self.lookahead_steps < 0:
            raise ValueError(f"ObservationConfig: lookahead_steps must be >= 0, got {self.lookahead_steps}")
        for name in ("lookahead_step_s", "error_clip_m", "velocity_scale_mps", "max_speed_mps", "max_accel_mps2"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0.0):
                raise ValueError(f"ObservationConfig: {name} must be positive and finite, got {value}")
        if not (np.isfinite(self.period_s) and self.period_s > 0.0 and self.rejoin_ahead_m >= 0.0):
            raise ValueError("ObservationConfig: period_s must be positive and rejoin_ahead_m non-negative")
        if self.rejoin_lead_m is not None and not (np.isfinite(self.rejoin_lead_m) and self.rejoin_lead_m >= 0.0):
            raise ValueError(f"ObservationConfig: rejoin_lead_m must be None or >= 0, got {self.rejoin_lead_m}")

    @property
    def action_scale_mps(self) -> float:
        """The largest change of the velocity command in one step, m/s: max_accel * period (0.08 m/s)."""
        return self.max_accel_mps2 * self.period_s

    @property
    def trt_errors_dim(self) -> int:
        """3 (m + 1): the look-ahead errors."""
        return 3 * (self.lookahead_steps + 1)

    def obs_dim(self, kind: str) -> int:
        """Length of the observation vector of a policy kind (trt 24, cva 189, single 204 by default)."""
        if kind == "trt":
            return self.trt_errors_dim + 6
        if kind == "cva":
            return self.encoding.size + 3 + 6
        if kind == "single":
            return self.encoding.size + self.trt_errors_dim + 6
        raise ValueError(f"unknown policy kind {kind!r}; expected one of {', '.join(KINDS)}")

    def layout_name(self, kind: str) -> str:
        """The name of a kind's layout, written into policy files, e.g. 'trt-e6-v-c' (6 errors, velocity,
        command)."""
        m1 = self.lookahead_steps + 1
        grid = self.encoding.name
        names = {"trt": f"trt-e{m1}-v-c", "cva": f"cva-{grid}-eg-v-c", "single": f"single-{grid}-e{m1}-v-c"}
        if kind not in names:
            raise ValueError(f"unknown policy kind {kind!r}; expected one of {', '.join(KINDS)}")
        return names[kind]


def clip_norm(vectors: np.ndarray, max_norm: float) -> np.ndarray:
    """Each row of vectors (..., 3) scaled down to a norm of at most max_norm (same units)."""
    v = np.asarray(vectors, dtype=float)
    if v.ndim == 1:  # one vector: the same arithmetic without the array machinery (the look-ahead's hot path)
        norm = math.sqrt(float(np.dot(v, v)))
        return v * min(1.0, max_norm / max(norm, 1e-12))
    norm = np.sqrt(np.einsum("...i,...i->...", v, v))[..., None]
    return v * np.minimum(1.0, max_norm / np.maximum(norm, 1e-12))


def scaled_error(error_ned: np.ndarray, config: ObservationConfig) -> np.ndarray:
    """An error (..., 3) metres, clipped to error_clip_m and divided by it: in the unit ball."""
    return clip_norm(error_ned, config.error_clip_m) / config.error_clip_m


def trt_observation(
    reference: Reference,
    t_s: float,
    position_ned: np.ndarray,
    velocity_ned: np.ndarray,
    command_ned: np.ndarray,
    config: ObservationConfig,
) -> np.ndarray:
    """pi_trt's observation (obs_dim('trt'),) float32 at reference time t_s (s), for a vehicle at
    position_ned (3,) m with measured velocity_ned (3,) m/s, whose current velocity command (the one the
    action changes) is command_ned (3,) m/s. Layout: see the module docstring."""
    points = reference.lookahead(t_s, config.lookahead_steps, config.lookahead_step_s)
    return trt_observation_from_points(points, position_ned, velocity_ned, command_ned, config)


def trt_observation_from_points(
    reference_points_ned: np.ndarray,
    position_ned: np.ndarray,
    velocity_ned: np.ndarray,
    command_ned: np.ndarray,
    config: ObservationConfig,
) -> np.ndarray:
    """`trt_observation` from the (m + 1, 3) reference points it looks at (`Reference.lookahead`),
    already evaluated: the switch's look-ahead evaluates those of all its rollout steps at once."""
    out = np.empty(config.obs_dim("trt"), dtype=np.float32)
    _trt_features(
        np.asarray(reference_points_ned, dtype=np.float64),
        np.asarray(position_ned, dtype=np.float64).reshape(3),
        np.asarray(velocity_ned, dtype=np.float64).reshape(3),
        np.asarray(command_ned, dtype=np.float64).reshape(3),
        config.error_clip_m,
        config.velocity_scale_mps,
        out,
    )
    return out


@jit
def _clipped(x, y, z, max_norm):
    """clip_norm of one vector, on its three components: (x, y, z) * min(1, max_norm / max(|v|, 1e-12))."""
    scale = min(1.0, max_norm / max(np.sqrt(x * x + y * y + z * z), 1e-12))
    return x * scale, y * scale, z * scale


@jit
def _trt_features(reference_points, position, velocity, command, error_clip_m, velocity_scale_mps, out):
    """pi_trt's observation into out (float32): for each reference point, scaled_error(position - point),
    then velocity and command over velocity_scale_mps. Compiled because the switch's look-ahead builds it
    w times per step (numpy's per-call overhead was most of the rollout)."""
    m = reference_points.shape[0]
    for j in range(m):
        x, y, z = _clipped(
            position[0] - reference_points[j, 0],
            position[1] - reference_points[j, 1],
            position[2] - reference_points[j, 2],
            error_clip_m,
        )
        out[3 * j], out[3 * j + 1], out[3 * j + 2] = x / error_clip_m, y / error_clip_m, z / error_clip_m
    for i in range(3):
        out[3 * m + i] = velocity[i] / velocity_scale_mps
        out[3 * m + 3 + i] = command[i] / velocity_scale_mps


def _velocities(velocity_ned: np.ndarray, command_ned: np.ndarray, config: ObservationConfig) -> np.ndarray:
    """The measured velocity and the current command, each / velocity_scale_mps: (6,). The command is
    there because an action changes it: a vehicle that lags its command shows the policy a velocity
    that is not what it has already asked for, and without the command it cannot tell (version 1 had
    only the velocity, and oscillated on vehicles that lag)."""
    v = np.asarray(velocity_ned, dtype=float).reshape(3) / config.velocity_scale_mps
    c = np.asarray(command_ned, dtype=float).reshape(3) / config.velocity_scale_mps
    return np.concatenate([v, c])


def rejoin_point(reference: Reference, t_s: float, position_ned: np.ndarray, config: ObservationConfig) -> np.ndarray:
    """Where pi_cva steers to (3,) NED metres: the point rejoin_ahead_m along the path beyond a base point,
    clamped to the goal. The base is the arc length of the nearest path point s_n plus the clock's lead
    over it, max(s(t) - s_n, 0), capped at rejoin_lead_m when that is set: with no cap, max(s(t), s_n).

    The max keeps the target ahead of both the clock and the vehicle: a vehicle pushed back by an
    obstacle is not sent backwards, and one ahead of the clock is not pulled back to it. The cap keeps a
    vehicle that has fallen behind the clock from being sent across the clutter between it and the
    clock's point: on a path that doubles back (the warehouse's U), that point can lie beyond a rack."""
    _, s_nearest = reference.nearest(np.asarray(position_ned, dtype=float))
    s_nearest = float(s_nearest)
    lead = max(float(reference.arc_length(t_s)) - s_nearest, 0.0)
    if config.rejoin_lead_m is not None:
        lead = min(lead, config.rejoin_lead_m)
    s = s_nearest + lead + config.rejoin_ahead_m
    return reference.position_at_arc_length(min(s, reference.length_m))


def cva_observation(
    encoding: np.ndarray,
    position_ned: np.ndarray,
    velocity_ned: np.ndarray,
    command_ned: np.ndarray,
    target_ned: np.ndarray,
    config: ObservationConfig,
) -> np.ndarray:
    """pi_cva's observation (obs_dim('cva'),) float32.

    encoding: the nearest-range image (n_elevation, n_azimuth) or its ravel, in [0, 1]
    (perception.encoding.encode_nearest_range of the level cloud). target_ned: the rejoin point (flight)
    or the goal (training), NED metres. position_ned (3,) m, velocity_ned (3,) m/s, command_ned (3,) m/s
    the current velocity command."""
    enc = _checked_encoding(encoding, config)
    error = scaled_error(np.asarray(position_ned, dtype=float) - np.asarray(target_ned, dtype=float), config)
    return np.concatenate([enc, error, _velocities(velocity_ned, command_ned, config)]).astype(np.float32)


def single_observation(
    encoding: np.ndarray,
    reference: Reference,
    t_s: float,
    position_ned: np.ndarray,
    velocity_ned: np.ndarray,
    command_ned: np.ndarray,
    config: ObservationConfig,
) -> np.ndarray:
    """The single agent's observation (obs_dim('single'),) float32 (the appendix's S plus v): the
    encoding, then the trt errors and velocity exactly as in `trt_observation`."""
    enc = _checked_encoding(encoding, config)
    trt = trt_observation(reference, t_s, position_ned, velocity_ned, command_ned, config)
    return np.concatenate([enc, trt]).astype(np.float32)


def apply_action(prev_cmd_ned: np.ndarray, action: np.ndarray, config: ObservationConfig) -> np.ndarray:
    """The next velocity command (3,) m/s NED: prev_cmd + clip(action, -1, 1) * action_scale_mps, its
    norm then clamped to max_speed_mps. A non-finite action is refused (ValueError)."""
    a = np.asarray(action, dtype=np.float64).reshape(-1)
    if a.shape != (ACT_DIM,):
        raise ValueError(f"apply_action: action must be 3 finite numbers, got {action!r}")
    prev = np.asarray(prev_cmd_ned, dtype=np.float64).reshape(3)
    command = np.empty(3)
    if not _next_command(prev, a, config.action_scale_mps, config.max_speed_mps, command):
        raise ValueError(f"apply_action: action must be 3 finite numbers, got {action!r}")
    return command


@jit
def _next_command(previous, action, scale_mps, max_speed_mps, out):
    """apply_action's arithmetic into out (3,): previous + clip(action, -1, 1) * scale, then its norm
    clamped to max_speed_mps. False (out untouched) when the action is not finite."""
    if not (np.isfinite(action[0]) and np.isfinite(action[1]) and np.isfinite(action[2])):
        return False
    x = previous[0] + min(max(action[0], -1.0), 1.0) * scale_mps
    y = previous[1] + min(max(action[1], -1.0), 1.0) * scale_mps
    z = previous[2] + min(max(action[2], -1.0), 1.0) * scale_mps
    out[0], out[1], out[2] = _clipped(x, y, z, max_speed_mps)
    return True


def _checked_encoding(encoding: np.ndarray, config: ObservationConfig) -> np.ndarray:
    enc = np.asarray(encoding, dtype=float).reshape(-1)
    if enc.shape != (config.encoding.size,):
        raise ValueError(f"encoding must have {config.encoding.size} values, got shape {np.shape(encoding)}")
    return enc
