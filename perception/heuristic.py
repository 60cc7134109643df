"""The collision heuristic of Algorithm 1: is the vehicle heading into an obstacle, and if not, by how far
does its heading clear the nearest one. A negative value puts the state in the collision trigger set
S_col, which hands control to pi_cva (the switch, eq. "collision_criteria"); the value is also a term of
pi_cva's reward.

What Algorithm 1 says, and what is done here:

- theta_v = atan2(v_y, v_x): in NED that is atan2(v_east, v_north), 0 = north, the same azimuth as the
  level frame's. Below `min_speed_mps` of horizontal speed the heading is noise, so the vehicle is taken
  to be heading nowhere: value pi, not in S_col.
- calculate_regions is not given in the paper. Here a region is a contiguous run of occupied azimuth
  bins, where a point occupies every bin its *collision cone* touches: the headings within
  asin(vehicle_radius_m / d) (+ heading_margin_rad) of its azimuth, d its horizontal distance, are the
  ones that bring the vehicle centre within vehicle_radius_m of it. This is the margin for the vehicle's
  size, and it grows as an obstacle comes closer, as a fixed angle cannot. Only points that matter now
  count: within trigger_range_m horizontally and vertical_band_m of the vehicle's altitude. A run that
  crosses azimuth +-pi is one region (bins are circular).
- "Ort. of 1st & end point in r": the paper takes the bearings of a region's first and last points,
  which depend on the order of the points; here the region's edges are its bins' outer edges.
- Inside a region (edges included): -alpha_10 * |v|, alpha_10 = 9.0 ("Simulation setup"), |v| the
  full 3D speed as in the paper. The paper's test theta_s <= theta_v <= theta_l is never true for a
  region that crosses +-pi (there theta_s > theta_l); here the test is on the circle.
- Otherwise, the angular clearance: the smallest angle, on the circle, from theta_v to any region edge.
  The paper takes max over regions of per-region distances, which is a bug: a heading 1 deg off one
  obstacle's edge would score the 170 deg of another obstacle behind it, and adding an obstacle could
  only raise the score. What makes a heading safe is its distance to the *nearest* obstacle, so min.
  The paper's |theta_v - theta_s| is not wrapped either (up to 2 pi for headings near +-pi); here every
  distance is on the circle, so the clearance is in [0, pi].
- No region: pi, the largest clearance there is. (The paper returns 0 there, which as a reward ranks
  open space below flying past an obstacle.)

Like Algorithm 1 that is planar: vertical motion is not judged (the vertical band only picks the points
that count), so a beam across the path at flight altitude, an overhang or a wall with a window blocks
every heading towards it, over and under and through included. `HeuristicConfig.form = "3d"` judges the
velocity's direction in 3D instead:

- A point at distance d (3D, within trigger_range_m) blocks the directions within asin(vehicle_radius_m
  / d) (+ heading_margin_rad) of its own direction: a cone around the ray to it, the same cone as the
  planar form's but on the sphere, so a point above or below the vehicle blocks climbing or descending
  into it, and not flying level past it. No vertical band: a ceiling 1 m above blocks only the
  directions that rise towards it.
- The velocity's direction (its full 3D vector; below min_speed_mps of speed the vehicle heads nowhere,
  value pi) is in S_col when it lies in a cone, edges included: value -alpha_10 * |v|, as before.
- Otherwise the value is the angular clearance on the sphere: the smallest angle from the direction to
  the edge of any cone, in [0, pi]; pi with no point in reach.
- No bins: a cone is exact, so there are no regions to list (`regions` is empty) and nothing to wrap
  at +-pi. For an upright obstacle (a pole, a wall) flown past level, the point that limits the
  direction is the one at the vehicle's altitude, and the 3D clearance is the planar one less the
  planar form's outward rounding to its bins.

Its look-ahead (`blocked_along`) has the same 3D form. The planar form stays the default of
HeuristicConfig, for the paper's ablation; the decision core picks its own (policies.brain).

Pure: no clock, no I/O; the result depends only on the set of points, not their order or count.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from perception.jit import jit
from perception.level import kernel_input, within_box

_TWO_PI = 2.0 * math.pi
# Points closer than this horizontally are above or below the vehicle: no horizontal heading closes on
# them, and their azimuth is undefined.
_MIN_HORIZONTAL_M = 1e-3
# Slack for float rounding in the on-the-edge tests, radians.
_EDGE_EPS_RAD = 1e-9
FORMS = ("azimuth", "3d")


@dataclass(frozen=True)
class HeuristicConfig:
    """Parameters of the collision heuristic (Algorithm 1).

    trigger_range_m: points within this horizontal distance of the vehicle can make a region, metres.
    1.5 m: braking from the top speed (1.5 m/s at 2 m/s^2) takes 0.56 m; add the 0.25 m collision radius
    and 0.51 m flown at top speed over the worst latency (a 0.3 s old scan, the staleness limit, plus one
    0.04 s control period): 1.32 m, rounded up.
    vertical_band_m: and within this of the vehicle's altitude (|down| <= band), metres. 0.5 m: twice
    the collision radius, so that the ground, a ceiling or an obstacle the vehicle passes over or under
    does not block every heading.
    vehicle_radius_m: the collision cone's radius, metres: a point at horizontal distance d blocks the
    headings within asin(vehicle_radius_m / d) of its bearing (all of a half-circle when d <= radius).
    0.25 m, the project's collision distance.
    heading_margin_rad: an extra angle added to every cone, radians; 0 by default, since the cone
    already holds the vehicle's size and the bins round every region outwards by up to one bin.
    n_azimuth_bins: bins around the circle; 180 (2 deg) keeps the outward rounding of region edges small.
    min_speed_mps: below this horizontal speed the heading is undefined and the value is pi.
    alpha_10: the penalty factor for heading into a region (the paper's alpha_10 = 9.0).
    form: "azimuth", Algorithm 1's planar form (the default), or "3d": cones on the sphere around the
    velocity's 3D direction (module notes). In 3D, trigger_range_m is a 3D distance, min_speed_mps the
    3D speed, and vertical_band_m and n_azimuth_bins are not used.
    """

    trigger_range_m: float = 1.5
    vertical_band_m: float = 0.5
    vehicle_radius_m: float = 0.25
    heading_margin_rad: float = 0.0
    n_azimuth_bins: int = 180
    min_speed_mps: float = 0.05
    alpha_10: float = 9.0
    form: str = "azimuth"

    def __post_init__(self) -> None:
        if self.form not in FORMS:
            raise ValueError(f"HeuristicConfig: form must be one of {', '.join(FORMS)}, got {self.form!r}")
        for name in ("trigger_range_m", "vertical_band_m", "alpha_10"):
            value = getattr(self, name)
            if not (value > 0.0 and math.isfinite(value)):
                raise ValueError(f"HeuristicConfig: {name} must be positive and finite, got {value}")
        for name in ("vehicle_radius_m", "heading_margin_rad", "min_speed_mps"):
            value = getattr(self, name)
            if not (value >= 0.0 and math.isfinite(value)):
                raise ValueError(f"HeuristicConfig: {name} must be non-negative and finite, got {value}")
        if self.n_azimuth_bins < 2:
            raise ValueError(f"HeuristicConfig: n_azimuth_bins must be at least 2, got {self.n_azimuth_bins}")


@dataclass(frozen=True)
class Region:
    """A run of blocked headings, radians, NED azimuth (0 north, +pi/2 east).

    It starts at start_rad, in [-pi, pi), and runs with increasing azimuth (clockwise seen from above,
    north towards east) for width_rad, in (0, 2 pi], to end_rad, in (-pi, pi]. end_rad < start_rad when
    the region crosses +-pi (due south). width_rad = 2 pi is the whole circle.
    """

    start_rad: float
    end_rad: float
    width_rad: float

    def contains(self, azimuth_rad: float) -> bool:
        """Whether a heading (radians, any wrap) is in the region, edges included."""
        offset_rad = (azimuth_rad - self.start_rad) % _TWO_PI
        return offset_rad <= self.width_rad + _EDGE_EPS_RAD or offset_rad >= _TWO_PI - _EDGE_EPS_RAD

    def clearance_rad(self, azimuth_rad: float) -> float:
        """The angle on the circle from a heading outside the region to its nearer edge, in [0, pi]."""
        past_end = (azimuth_rad - self.end_rad) % _TWO_PI
        before_start = (self.start_rad - azimuth_rad) % _TWO_PI
        return min(past_end, before_start, math.pi)


@dataclass(frozen=True)
class HeuristicResult:
    """The heuristic's verdict on one state.

    value: -alpha_10 * |v| (m/s scaled) when the heading is in a region; otherwise the angular clearance
    in radians, [0, pi]; pi when there is no region or the vehicle is slower than min_speed_mps.
    blocked: the heading is in a region (value < 0, the state is in S_col).
    heading_rad: theta_v = atan2(v_east, v_north), radians; None when the vehicle is too slow for one.
    regions: the blocked runs of headings, sorted by start_rad.
    """

    value: float
    blocked: bool
    heading_rad: float | None
    regions: tuple[Region, ...]


def obstacle_regions(points_level: np.ndarray, config: HeuristicConfig | None = None) -> tuple[Region, ...]:
    """The regions of blocked headings (Algorithm 1's calculate_regions) from a level-frame cloud.

    points_level: (M, 3), metres, level frame (NED axes, origin at the vehicle), e.g.
    `preprocess(...).points`; non-finite rows are ignored. Returns the regions sorted by start_rad;
    an empty tuple when no point is within the trigger range and the vertical band.
    """
    config = config or HeuristicConfig()
    points = _as_array(points_level)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"obstacle_regions: points_level must have shape (M, 3), got {points.shape}")
    # Only points in the box around the trigger range and the band can make a region.
    reach = _reach(config)
    occupied = _occupancy(within_box(kernel_input(points), -reach, reach), config)
    return _runs(occupied, _TWO_PI / config.n_azimuth_bins)


def blocked_along(
    points_level: np.ndarray, offsets_ned: np.ndarray, velocities_ned: np.ndarray, config: HeuristicConfig | None = None
) -> np.ndarray:
    """Whether each of K hypothetical states is in S_col, against one cloud: (K,) bool.

    State k is the vehicle moved by offsets_ned[k] (K, 3) metres from where the level-frame cloud
    points_level (M, 3) was seen (the obstacles stay put), flying velocities_ned[k] (K, 3) m/s. Entry k
    equals `collision_heuristic(points_level - offsets_ned[k], velocities_ned[k], config).blocked`,
    computed for all K at once (the switch's look-ahead rollout). Non-finite points are ignored.
    """
    config = config or HeuristicConfig()
    points = _as_array(points_level)
    offsets = np.asarray(offsets_ned, dtype=np.float64).reshape(-1, 3)
    velocities = np.asarray(velocities_ned, dtype=np.float64).reshape(-1, 3)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"blocked_along: points_level must have shape (M, 3), got {points.shape}")
    if offsets.shape != velocities.shape or not (np.all(np.isfinite(offsets)) and np.all(np.isfinite(velocities))):
        raise ValueError("blocked_along: offsets_ned and velocities_ned must be finite and of the same shape (K, 3)")
    out = np.zeros(len(offsets), dtype=bool)
    if offsets.shape[0] == 0:
        return out
    # A cheap cut before the K x M pass: a point outside the states' bounding box, grown by the trigger
    # range horizontally and the band vertically (the range in 3D), is out of every state's reach.
    grow = _reach(config)
    coordinates = within_box(kernel_input(points), offsets.min(axis=0) - grow, offsets.max(axis=0) + grow)
    if coordinates.shape[1] == 0:
        return out
    if config.form == "3d":
        return _blocked_states_3d(
            np.ascontiguousarray(coordinates),
            offsets,
            velocities,
            config.trigger_range_m,
            config.vehicle_radius_m,
            config.heading_margin_rad,
            config.min_speed_mps,
        )
    return _blocked_states(
        np.ascontiguousarray(coordinates),  # within_box's slice is C-contiguous only when nothing was cut
        offsets,
        velocities,
        config.trigger_range_m,
        config.vertical_band_m,
        config.vehicle_radius_m,
        config.heading_margin_rad,
        config.min_speed_mps,
        config.n_azimuth_bins,
    )


@jit
def _blocked_states(coordinates, offsets, velocities, trigger_range_m, band_m, radius_m, margin_rad, min_speed_mps, n):
    """`blocked_along` of finite points, coordinates (3, M), for each state k (K,) bool: the points moved
    by -offsets[k], the heading that of velocities[k].

    Per state: too slow for a heading (horizontal speed under min_speed_mps), not blocked; otherwise the
    heading's bin j, and whether it lies on the bin's lower or upper edge, where a region that ends or
    starts there holds it too (Region.contains includes the edges): the state is blocked when a cone
    covers bin j, or j - 1 from the lower edge, or j + 1 from the upper. Per (state, point), the
    arithmetic of `_cone_spans` in its order. The arctangents and arcsines are libm's (numpy's
    vectorised ones can differ in the last bit: a cone or heading within rounding of a bin edge may
    fall the other side of it, nothing else). A state stops at its first covering point."""
    out = np.zeros(offsets.shape[0], dtype=np.bool_)
    bin_width_rad = 2.0 * np.pi / n
    candidates = np.empty(3, dtype=np.int64)
    on_edge = np.empty(3, dtype=np.bool_)
    for k in range(offsets.shape[0]):
        if not np.hypot(velocities[k, 0], velocities[k, 1]) >= min_speed_mps:
            continue
        heading_rad = np.arctan2(velocities[k, 1], velocities[k, 0])
        j = np.int64(np.floor((heading_rad + np.pi) / bin_width_rad)) % n
        lower_edge_rad = -np.pi + j * bin_width_rad
        candidates[0], candidates[1], candidates[2] = (j - 1) % n, j, (j + 1) % n
        on_edge[0] = heading_rad - lower_edge_rad <= _EDGE_EPS_RAD
        on_edge[1] = True
        on_edge[2] = lower_edge_rad + bin_width_rad - heading_rad <= _EDGE_EPS_RAD
        for i in range(coordinates.shape[1]):
            north = coordinates[0, i] - offsets[k, 0]
            east = coordinates[1, i] - offsets[k, 1]
            down = coordinates[2, i] - offsets[k, 2]
            horizontal_m = north * north
            horizontal_m += east * east
            horizontal_m = np.sqrt(horizontal_m)
            if not (horizontal_m <= trigger_range_m and abs(down) <= band_m and horizontal_m >= _MIN_HORIZONTAL_M):
                continue
            cone_half_rad = np.arcsin(min(1.0, radius_m / horizontal_m)) + margin_rad
            centre_index = (np.arctan2(east, north) + np.pi) / bin_width_rad - 0.5
            reach_bins = (cone_half_rad + 0.5 * bin_width_rad + _EDGE_EPS_RAD) / bin_width_rad
            first = np.int64(np.ceil(centre_index - reach_bins))
            last = np.int64(np.floor(centre_index + reach_bins))
            covered = last - first + 1 >= n  # a cone as wide as the circle covers the heading's own bin
            for c in range(3):
                covered |= on_edge[c] and (candidates[c] - first) % n <= last - first
            if covered:
                out[k] = True
                break
    return out


@jit
def _blocked_states_3d(coordinates, offsets, velocities, range_m, radius_m, margin_rad, min_speed_mps):
    """`blocked_along` in the 3D form, coordinates (3, M) finite: state k (K,) bool is blocked when the
    direction of velocities[k] lies within a point's cone, the points moved by -offsets[k]. Per (state,
    point), the arithmetic of `_cone_clearances_3d` in its order (libm's arccos and arcsin: numpy's
    vectorised ones may differ in the last bit, which moves only a direction within rounding of a cone's
    edge). A state stops at its first covering point."""
    out = np.zeros(offsets.shape[0], dtype=np.bool_)
    for k in range(offsets.shape[0]):
        vx, vy, vz = velocities[k, 0], velocities[k, 1], velocities[k, 2]
        speed = vx * vx
        speed += vy * vy
        speed += vz * vz
        speed = np.sqrt(speed)
        if not (speed >= min_speed_mps and speed > 0.0):
            continue
        ux, uy, uz = vx / speed, vy / speed, vz / speed
        for i in range(coordinates.shape[1]):
            north = coordinates[0, i] - offsets[k, 0]
            east = coordinates[1, i] - offsets[k, 1]
            down = coordinates[2, i] - offsets[k, 2]
            distance = north * north
            distance += east * east
            distance += down * down
            distance = np.sqrt(distance)
            if not (distance <= range_m and distance >= _MIN_HORIZONTAL_M):
                continue
            cosine = north * ux
            cosine += east * uy
            cosine += down * uz
            cosine = min(1.0, max(-1.0, cosine / distance))
            clearance = np.arccos(cosine) - (np.arcsin(min(1.0, radius_m / distance)) + margin_rad)
            if clearance <= _EDGE_EPS_RAD:
                out[k] = True
                break
    return out


def _reach(config: HeuristicConfig) -> np.ndarray:
    """The half-sizes (north, east, down) of the box around the vehicle that holds every point that counts."""
    if config.form == "3d":
        return np.full(3, config.trigger_range_m)
    return np.array([config.trigger_range_m, config.trigger_range_m, config.vertical_band_m])


def _cone_clearances_3d(coordinates: np.ndarray, direction: np.ndarray, config: HeuristicConfig) -> np.ndarray:
    """The angle (M',) radians from the unit vector `direction` to the edge of each point's cone (negative
    inside it), for the finite points given as coordinates (3, M) within trigger_range_m (3D) of the vehicle."""
    north, east, down = coordinates
    distance = north * north
    distance += east * east
    distance += down * down
    np.sqrt(distance, out=distance)
    near = (distance <= config.trigger_range_m) & (distance >= _MIN_HORIZONTAL_M)
    distance = distance[near]
    cosine = north[near] * direction[0]
    cosine += east[near] * direction[1]
    cosine += down[near] * direction[2]
    cosine = np.clip(cosine / distance, -1.0, 1.0)
    cone_rad = np.arcsin(np.minimum(1.0, config.vehicle_radius_m / distance)) + config.heading_margin_rad
    return np.arccos(cosine) - cone_rad


def heuristic_3d(points_level: np.ndarray, velocity_ned: ArrayLike, config: HeuristicConfig) -> HeuristicResult:
    """The 3D form of the heuristic (module notes) on a level-frame cloud (M, 3) and a velocity (3,) m/s."""
    velocity = np.asarray(velocity_ned, dtype=np.float64)
    if velocity.shape != (3,) or not np.all(np.isfinite(velocity)):
        raise ValueError(f"heuristic_3d: velocity_ned must be 3 finite numbers (m/s), got {velocity_ned}")
    points = _as_array(points_level)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"heuristic_3d: points_level must have shape (M, 3), got {points.shape}")
    vx, vy, vz = (float(v) for v in velocity)
    speed_mps = vx * vx
    speed_mps += vy * vy
    speed_mps += vz * vz
    speed_mps = math.sqrt(speed_mps)  # the sum in the kernel's order (`_blocked_states_3d`)
    if not (speed_mps >= config.min_speed_mps and speed_mps > 0.0):
        return HeuristicResult(value=math.pi, blocked=False, heading_rad=None, regions=())
    heading_rad = math.atan2(vy, vx)
    reach = _reach(config)
    direction = np.array([vx / speed_mps, vy / speed_mps, vz / speed_mps])
    clearances = _cone_clearances_3d(within_box(kernel_input(points), -reach, reach), direction, config)
    if clearances.size and float(clearances.min()) <= _EDGE_EPS_RAD:
        return HeuristicResult(value=-config.alpha_10 * speed_mps, blocked=True, heading_rad=heading_rad, regions=())
    clearance_rad = min(float(clearances.min()), math.pi) if clearances.size else math.pi
    return HeuristicResult(value=clearance_rad, blocked=False, heading_rad=heading_rad, regions=())


def _as_array(points_level: ArrayLike) -> np.ndarray:
    """points_level as an array: a list becomes float64 here, an array is cast by `kernel_input`."""
    return points_level if isinstance(points_level, np.ndarray) else np.asarray(points_level, dtype=np.float64)


def _cone_spans(coordinates: np.ndarray, config: HeuristicConfig) -> tuple[np.ndarray, ...]:
    """The collision cones of finite points in the level frame, given as coordinates (3, M) (north,
    east, down), as spans of azimuth bins: (first, last, whole), one entry per point within the trigger
    range and the vertical band. A cone occupies bins first .. last modulo n (first >= -n, last < 2n);
    `whole` marks a cone as wide as the circle (the point within vehicle_radius_m)."""
    n = config.n_azimuth_bins
    north, east, down = coordinates
    horizontal_m = north * north
    horizontal_m += east * east
    np.sqrt(horizontal_m, out=horizontal_m)  # horizontal_m = np.sqrt(north * north + east * east)
    near = (
        (horizontal_m <= config.trigger_range_m)
        & (np.abs(down) <= config.vertical_band_m)
        & (horizontal_m >= _MIN_HORIZONTAL_M)
    )
    horizontal_m = horizontal_m[near]
    bearing_rad = np.arctan2(east[near], north[near])
    cone_half_rad = np.arcsin(np.minimum(1.0, config.vehicle_radius_m / horizontal_m))
    cone_half_rad = cone_half_rad + config.heading_margin_rad

    bin_width_rad = _TWO_PI / n
    # Bin j (centre -pi + (j + 1/2) w) is occupied when its closed interval meets a point's closed cone,
    # i.e. when its centre is within (half-angle + w/2) of the bearing on the circle. In units of bins:
    # j in [ceil(centre_index - reach_bins), floor(centre_index + reach_bins)], modulo n.
    # (`_blocked_states` does this arithmetic per point, compiled, for the look-ahead's moved states.)
    centre_index = (bearing_rad + math.pi) / bin_width_rad - 0.5
    # _EDGE_EPS_RAD: a cone whose edge falls on a bin's edge occupies that bin whatever the rounding.
    reach_bins = (cone_half_rad + 0.5 * bin_width_rad + _EDGE_EPS_RAD) / bin_width_rad
    first = np.ceil(centre_index - reach_bins).astype(np.int64)
    last = np.floor(centre_index + reach_bins).astype(np.int64)
    return first, last, last - first + 1 >= n


def _occupancy(coordinates: np.ndarray, config: HeuristicConfig) -> np.ndarray:
    """The occupied azimuth bins (n,) bool of finite points, coordinates (3, M), in the level frame."""
    n = config.n_azimuth_bins
    first, last, whole = _cone_spans(coordinates, config)
    if np.any(whole):  # a cone as wide as the circle: every bin
        return np.ones(n, dtype=bool)
    # Each cone spans fewer than n bins, and first >= -n, last < 2n: mark the spans on three copies of
    # the circle with a difference array, then fold the copies together.
    width = 3 * n + 1
    marks = np.bincount(first + n, minlength=width) - np.bincount(last + n + 1, minlength=width)
    return np.cumsum(marks)[: 3 * n].reshape(3, n).sum(axis=0) > 0


def heading_heuristic(
    regions: tuple[Region, ...], velocity_ned: ArrayLike, config: HeuristicConfig | None = None
) -> HeuristicResult:
    """Algorithm 1's value for a velocity against given regions (see the module's notes).

    velocity_ned: (3,) m/s. Splitting this from `obstacle_regions` lets the switch's look-ahead try many
    velocities against one cloud. Raises ValueError on a non-finite velocity.
    """
    config = config or HeuristicConfig()
    velocity = np.asarray(velocity_ned, dtype=np.float64)
    if velocity.shape != (3,) or not np.all(np.isfinite(velocity)):
        raise ValueError(f"heading_heuristic: velocity_ned must be 3 finite numbers (m/s), got {velocity_ned}")
    v_north, v_east = float(velocity[0]), float(velocity[1])
    if math.hypot(v_north, v_east) < config.min_speed_mps:
        return HeuristicResult(value=math.pi, blocked=False, heading_rad=None, regions=regions)
    heading_rad = math.atan2(v_east, v_north)
    if any(region.contains(heading_rad) for region in regions):
        speed_mps = float(np.linalg.norm(velocity))
        return HeuristicResult(
            value=-config.alpha_10 * speed_mps, blocked=True, heading_rad=heading_rad, regions=regions
        )
    # min, not the paper's max: the nearest obstacle edge is what limits the heading (module notes).
    clearance_rad = min((region.clearance_rad(heading_rad) for region in regions), default=math.pi)
    return HeuristicResult(value=clearance_rad, blocked=False, heading_rad=heading_rad, regions=regions)


def collision_heuristic(
    points_level: np.ndarray, velocity_ned: ArrayLike, config: HeuristicConfig | None = None
) -> HeuristicResult:
    """Algorithm 1 (collision heuristic) on a level-frame cloud and the vehicle's velocity.

    points_level: (M, 3), metres, level frame (origin at the vehicle); velocity_ned: (3,) m/s.
    Same as `heading_heuristic(obstacle_regions(points_level, config), velocity_ned, config)` in the
    planar form, and `heuristic_3d(points_level, velocity_ned, config)` in the 3D one.
    """
    config = config or HeuristicConfig()
    if config.form == "3d":
        return heuristic_3d(points_level, velocity_ned, config)
    return heading_heuristic(obstacle_regions(points_level, config), velocity_ned, config)


def in_collision_set(heuristic: HeuristicResult | float) -> bool:
    """Whether a state is in the collision trigger set S_col: its heuristic value is negative ("Mechanism")."""
    value = heuristic.value if isinstance(heuristic, HeuristicResult) else float(heuristic)
    return value < 0.0


def _runs(occupied: np.ndarray, bin_width_rad: float) -> tuple[Region, ...]:
    """Contiguous runs of True in a circular boolean array (n,) of bins, bin 0 starting at -pi."""
    n = occupied.shape[0]
    if not np.any(occupied):
        return ()
    if np.all(occupied):
        return (Region(start_rad=-math.pi, end_rad=math.pi, width_rad=_TWO_PI),)
    # Start the scan at a free bin, so that no run is cut in two at the array's ends (the +-pi seam).
    first_free = int(np.argmin(occupied))
    rolled = np.roll(occupied, -first_free).astype(np.int8)
    step = np.diff(np.concatenate(([0], rolled, [0])))
    starts, ends = np.flatnonzero(step == 1), np.flatnonzero(step == -1)
    regions = []
    for start, end in zip(starts, ends, strict=True):
        start_rad = -math.pi + ((int(start) + first_free) % n) * bin_width_rad
        width_rad = (int(end) - int(start)) * bin_width_rad
        end_rad = start_rad + width_rad
        end_rad = end_rad - _TWO_PI if end_rad > math.pi + _EDGE_EPS_RAD else end_rad
        regions.append(Region(start_rad=start_rad, end_rad=end_rad, width_rad=width_rad))
    return tuple(sorted(regions, key=lambda region: region.start_rad))
