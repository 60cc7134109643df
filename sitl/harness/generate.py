"""Seeded generators of missions: worlds for the bench and the evaluation that anyone can regenerate.

A generator is named by a spec string, `KIND:key=value,key=value,...`, for example

    forest:density=4,length=20,radius=0.3,seed=7
    mixed:density=3,length=25,waypoints=3,seed=1

`parse_generate_spec(text)` reads it (every key has a default; a bad key or value is a ValueError that
names it and lists the accepted keys with their defaults), `generate(kind, params)` (or
`generate_mission(text)`) builds the `flight.mission.Mission`, validated by the same pydantic models as a
mission file, and `mission_to_yaml(mission)` writes it as a mission file that `load_mission` reads back
to the same Mission. The same spec gives the same mission, bit for bit, with the pinned numpy.
`python -m sitl.harness.generate SPEC --out FILE` writes one (exit status 2 on a bad spec).

Kinds (all in PX4 local NED; the reference at 2 m altitude, z = -2.0, flown at 1.0 m/s; goal radius
0.3 m; timeout 3 x the reference's duration + 20 s; every obstacle 5 m tall, standing on the ground):
- `forest`: upright cylinders of radius `radius` (m) along a straight reference of `length` (m) from
  (0, 0) northwards, in a band `width` m wide centred on it; `density` cylinders per 100 m^2 of the band
  (count = round(density * length * width / 100)), centres uniform in the band.
- `structures`: a straight line with beams, walls with windows and low bridges across it, to be passed over,
  under or through (`_structures`), and upright boxes and cylinders between them.
- `mixed`: boxes (sides in [size_min, size_max] m, random yaw) and cylinders (diameters in the same
  range), half and half on average, along a C2 spline through `waypoints` random interior waypoints
  (evenly spaced northwards, east offsets uniform in +-`lateral` m) from (0, 0) to (length, 0); each
  centre at a uniform arc length along the path and a uniform offset across it within +-`width` / 2,
  `density` per 100 m^2 of that corridor (count = round(density * path_length * width / 100)).

Solvability, heuristically (the rule): every obstacle keeps a horizontal distance of at least
`KEEPOUT_M` = 1.0 m from its surface to the start and to the goal (so the vehicle's climb column and its
goal have at least 0.8 m of clearance), a candidate obstacle that breaks this is redrawn; and a world is
accepted only if a disc of `GAP_M` = 1.0 m diameter can travel, in the top view, from the start to the
goal inside the band (forest) or corridor (mixed), i.e. the obstacles leave a gap at least 1.0 m wide
across every cross-section of the way. This is checked on a 5 cm grid (cells whose centres are at least
0.5 m from every obstacle, connected from the start in one pass), so a gap within a few centimetres of 1.0 m may
be judged closed. A world that fails is discarded and the next one is drawn from the same seeded
generator, up to `MAX_TRIES` times; then it is a ValueError (lower the density).

Bounds (a spec is input: no value makes a draw run for more than about a second): each key's range (see
KINDS: width and lateral at most 20 m, length at most 500 m), at most 1,000 obstacles, and the way's
length x width at most `MAX_AREA_M2` = 5,000 m^2 (forest: length x width, refused before the first
draw; mixed: length x width before the first draw, then the drawn spline's length x width, at each draw
before the gap check). A refusal is a one-line ValueError that names the bound.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flight.exit_codes import EXIT_BAD_INPUT, EXIT_OK
from flight.mission import Mission, Obstacle
from flight.sensors import sensor_section
from policies.reference import Reference

ALTITUDE_Z_M = -2.0  # the reference's z: 2 m altitude
SPEED_MPS = 1.0
GOAL_RADIUS_M = 0.3
OBSTACLE_HEIGHT_M = 5.0
KEEPOUT_M = 1.0  # no obstacle surface within this horizontal distance of the start or the goal
GAP_M = 1.0  # the narrowest way through that a world must leave
GRID_M = 0.05  # resolution of the gap check
MAX_TRIES = 200
# The gap check's work per draw grows as the way's length x the width^2 (a disc of the width's cells for
# every 0.1 m of the way), its grid as length x width: at most MAX_AREA_M2 (path length x width, m^2) and
# a width of at most 20 m keep one draw near a second (docs/BENCHMARKS.md, "Implementation choices").
MAX_AREA_M2 = 5_000.0
DECIMALS = 4  # generated numbers are rounded to 0.1 mm, so that the YAML text is exact


@dataclass(frozen=True)
class Param:
    """One key of a spec: its type (float or int), default, the open/closed lower bound and the upper bound
    (a spec on a command line is input like any other: no value makes the generator run without bound)."""

    kind: type
    default: float | int
    minimum: float
    strict: bool  # True: value > minimum; False: value >= minimum
    doc: str
    maximum: float = math.inf


KINDS: dict[str, dict[str, Param]] = {
    "forest": {
        "density": Param(float, 4.0, 0.0, False, "cylinders per 100 m^2 of the band", 1000.0),
        "length": Param(float, 20.0, 2.0 * KEEPOUT_M + 1.0, False, "reference length, m", 500.0),
        "radius": Param(float, 0.3, 0.0, True, "cylinder radius, m", 5.0),
        "width": Param(float, 8.0, GAP_M + 1.0, False, "band width across the reference, m", 20.0),
        "seed": Param(int, 0, 0, False, "seed of the generator", 2**32 - 1),
    },
    "mixed": {
        "density": Param(float, 3.0, 0.0, False, "obstacles per 100 m^2 of the corridor", 1000.0),
        "length": Param(float, 20.0, 2.0 * KEEPOUT_M + 1.0, False, "start-to-goal distance northwards, m", 500.0),
        "waypoints": Param(int, 3, 0, False, "random interior waypoints of the spline", 50),
        "lateral": Param(float, 3.0, 0.0, False, "largest east offset of a waypoint, m", 20.0),
        "width": Param(float, 8.0, GAP_M + 1.0, False, "corridor width around the path, m", 20.0),
        "size_min": Param(float, 0.3, 0.0, True, "smallest box side / cylinder diameter, m", 10.0),
        "size_max": Param(float, 1.5, 0.0, True, "largest box side / cylinder diameter, m", 10.0),
        "seed": Param(int, 0, 0, False, "seed of the generator", 2**32 - 1),
    },
    "structures": {
        "structures": Param(int, 2, 1, False, "structures across the line (beams, windows, bridges)", 20),
        "length": Param(float, 20.0, 8.0, False, "reference length, m", 500.0),
        "width": Param(float, 8.0, GAP_M + 1.0, False, "band width across the reference, m", 20.0),
        "density": Param(float, 1.0, 0.0, False, "upright obstacles per 100 m^2 of the band", 1000.0),
        "seed": Param(int, 0, 0, False, "seed of the generator", 2**32 - 1),
    },
}
STRUCTURE_KINDS = ("beam", "window", "bridge")
STRUCTURE_SPAN_M = 4.0  # a structure reaches this far beyond the band on each side: no way round it


# ---------------------------------------------------------------------------------------------------
# Specs


def _accepted(kind: str) -> str:
    return ", ".join(f"{k}={p.default!r}" for k, p in KINDS[kind].items())


def parse_generate_spec(text: str) -> tuple[str, dict[str, float | int]]:
    """`KIND:key=value,...` -> (kind, params), params holding every key of the kind (defaults filled in).

    Raises ValueError naming the bad kind, key or value and listing the accepted keys with their defaults."""
    if not isinstance(text, str) or not text.strip():
        raise ValueError(f"empty generator spec; expected KIND:key=value,... with KIND one of {', '.join(KINDS)}")
    kind, _, rest = text.strip().partition(":")
    kind = kind.strip()
    if kind not in KINDS:
        raise ValueError(f"unknown generator {kind!r} in spec {text!r}; expected one of: {', '.join(KINDS)}")
    raw: dict[str, str] = {}
    for item in (part.strip() for part in rest.split(",")) if rest.strip() else ():
        key, eq, value = item.partition("=")
        key, value = key.strip(), value.strip()
        if not eq or not key or not value:
            raise ValueError(
                f"{kind}: bad item {item!r} in spec {text!r}; expected key=value; accepted keys: {_accepted(kind)}"
            )
        if key in raw:
            raise ValueError(f"{kind}: key {key!r} given twice in spec {text!r}")
        raw[key] = value
    return kind, validate_params(kind, raw)


def validate_params(kind: str, params: Mapping[str, Any]) -> dict[str, float | int]:
    """The full, checked parameters of a generator kind: `params` (strings or numbers) over the defaults."""
    if kind not in KINDS:
        raise ValueError(f"unknown generator {kind!r}; expected one of: {', '.join(KINDS)}")
    schema = KINDS[kind]
    out: dict[str, float | int] = {k: p.default for k, p in schema.items()}
    for key, value in params.items():
        if key not in schema:
            raise ValueError(f"{kind}: unknown key {key!r}; accepted keys (with defaults): {_accepted(kind)}")
        p = schema[key]
        out[key] = _convert(kind, key, value, p)
    if kind == "mixed" and out["size_min"] > out["size_max"]:
        raise ValueError(f"mixed: size_min ({out['size_min']}) must not exceed size_max ({out['size_max']})")
    return out


def _convert(kind: str, key: str, value: Any, p: Param) -> float | int:
    want = "an integer" if p.kind is int else "a number"
    bound = f"{'>' if p.strict else '>='} {p.minimum:g}" + (f" and <= {p.maximum:g}" if p.maximum < math.inf else "")
    bad = ValueError(f"{kind}: {key}={value!r} is not {want}; expected {want} {bound} ({p.doc})")
    if isinstance(value, bool):
        raise bad
    if p.kind is int:
        if isinstance(value, int):
            number: float | int = value
        elif isinstance(value, str) and re.fullmatch(r"[+-]?[0-9]+", value.strip()):
            number = int(value)
        elif isinstance(value, float) and value.is_integer():
            number = int(value)
        else:
            raise bad
    else:
        try:
            number = float(value)
        except (TypeError, ValueError):
            raise bad from None
    if not math.isfinite(number) or (number <= p.minimum if p.strict else number < p.minimum) or number > p.maximum:
        raise ValueError(f"{kind}: {key}={value!r} is out of range; expected {want} {bound} ({p.doc})")
    return number


def _check_area(kind: str, path_length_m: float, width_m: float, what: str) -> None:
    if path_length_m * width_m > MAX_AREA_M2:
        raise ValueError(
            f"{kind}: {what} ({path_length_m:.6g} m) x width ({width_m:g} m) is {path_length_m * width_m:,.0f} m^2; "
            f"at most {MAX_AREA_M2:,.0f} m^2 (the gap check's 5 cm grid): lower the length or the width"
        )


def _check_count(count: int) -> None:
    from flight.mission import MAX_OBSTACLES

    if count > MAX_OBSTACLES:
        raise ValueError(f"the spec asks for {count:,} obstacles; a mission holds at most {MAX_OBSTACLES:,}")


def format_spec(kind: str, params: Mapping[str, Any]) -> str:
    """The canonical spec string of a kind and its (full) parameters: `parse_generate_spec` reads it back."""
    full = validate_params(kind, params)
    return kind + ":" + ",".join(f"{k}={_number_text(v)}" for k, v in full.items())


def generate_mission(text: str) -> Mission:
    """The mission of a spec string (see the module docstring)."""
    kind, params = parse_generate_spec(text)
    return generate(kind, params)


def generate(kind: str, params: Mapping[str, Any] | None = None) -> Mission:
    """The mission of generator `kind` with `params` (missing keys take their defaults)."""
    full = validate_params(kind, params or {})
    spec = format_spec(kind, full)
    _check_area(kind, float(full["length"]), float(full["width"]), "length")  # mixed: the path, checked per draw
    rng = np.random.default_rng(int(full["seed"]))
    build = {"forest": _forest, "mixed": _mixed, "structures": _structures}[kind]
    for _ in range(MAX_TRIES):
        data = build(rng, full)
        if data is not None:
            return _mission(kind, full, spec, data)
    raise ValueError(
        f"{spec}: no world with a gap of {GAP_M} m from the start to the goal in {MAX_TRIES} draws; lower the density"
    )


# ---------------------------------------------------------------------------------------------------
# The generators. Each returns (reference kind, reference points, obstacle dicts), or None to redraw.


def _forest(rng: np.random.Generator, p: Mapping[str, Any]) -> tuple | None:
    length, width, radius = float(p["length"]), float(p["width"]), float(p["radius"])
    points = np.array([[0.0, 0.0, ALTITUDE_Z_M], [length, 0.0, ALTITUDE_Z_M]])
    ends = points[[0, -1], :2]
    count = round(float(p["density"]) * length * width / 100.0)
    _check_count(count)
    obstacles = []
    for _ in range(count):
        for _attempt in range(1000):
            xy = np.array([rng.uniform(0.0, length), rng.uniform(-width / 2.0, width / 2.0)])
            candidate = _cylinder(xy, radius)  # rounded: the rule holds for what the file says
            if np.min(_surface_distance(candidate, ends)) >= KEEPOUT_M:
                break
        else:  # pragma: no cover - the band always has room away from its two ends
            return None
        obstacles.append(candidate)
    band = _Band(points[:, :2], width)
    return ("polyline", points, obstacles) if _has_passage(obstacles, band, ends) else None


def _mixed(rng: np.random.Generator, p: Mapping[str, Any]) -> tuple | None:
    length, width, lateral = float(p["length"]), float(p["width"]), float(p["lateral"])
    n = int(p["waypoints"])
    north = np.linspace(0.0, length, n + 2)
    east = np.concatenate([[0.0], rng.uniform(-lateral, lateral, n), [0.0]])
    points = np.round(np.stack([north, east, np.full(n + 2, ALTITUDE_Z_M)], axis=1), DECIMALS)
    reference = Reference(points, "spline", SPEED_MPS)
    path = reference.sample(step_m=0.25)[:, :2]  # chords within 5 mm of the curve for radii over 2 m
    _check_area("mixed", reference.length_m, width, "the drawn path's length")
    ends = points[[0, -1], :2]
    band = _Band(path, width)
    count = round(float(p["density"]) * reference.length_m * width / 100.0)
    _check_count(count)
    lo, hi = float(p["size_min"]), float(p["size_max"])
    obstacles = []
    for _ in range(count):
        for _attempt in range(1000):
            s = rng.uniform(0.0, reference.length_m)
            offset = rng.uniform(-width / 2.0, width / 2.0)
            is_box = bool(rng.random() < 0.5)
            size = rng.uniform(lo, hi, 2)
            yaw = rng.uniform(0.0, math.pi)
            q = reference.position_at_arc_length(s)[:2]
            t = reference.tangent_at_arc_length(s)[:2]
            xy = q + offset * np.array([-t[1], t[0]]) / max(float(np.linalg.norm(t)), 1e-9)
            candidate = _box(xy, size, yaw) if is_box else _cylinder(xy, size[0] / 2.0)
            if np.min(_surface_distance(candidate, ends)) >= KEEPOUT_M:
                break
        else:  # pragma: no cover
            return None
        obstacles.append(candidate)
    return ("spline", points, obstacles) if _has_passage(obstacles, band, ends) else None


def _structures(rng: np.random.Generator, p: Mapping[str, Any]) -> tuple | None:
    """A straight line north at 2 m with `structures` structures across it that are passed over, under or
    through, not round (each spans the band and STRUCTURE_SPAN_M beyond it on both sides), and upright
    obstacles in the band between them:
    - beam: a bar 0.2-0.5 m deep and high, centred 1.7-2.3 m up: over or under;
    - window: a wall 0.2 m thick from the ground to 5 m with a hole 1.0-1.6 m wide and high, its centre
      -0.8..+0.8 m east of the line and 1.8-2.4 m up: through;
    - bridge: a deck 1-3 m deep from 1.4-1.8 m up to 5 m: under (a band of at least 0.7 m between the
      lowest a vehicle may fly, 0.35 m, and the collision distance below the deck).
    The structures stand at evenly spaced stations (+-1 m) between 4 m from the start and 4 m from the goal,
    with at least 2 m between two of them (face to face; a draw that breaks it is redrawn); the upright
    obstacles (boxes and cylinders of 0.4-1.2 m) keep 1.5 m along the line from every structure's face, the
    usual 1 m from the start and the goal, and the top view's 1 m gap (the structures, which leave a way
    over, under or through by construction, are not in the top-view check)."""
    length, width = float(p["length"]), float(p["width"])
    n = int(p["structures"])
    points = np.array([[0.0, 0.0, ALTITUDE_Z_M], [length, 0.0, ALTITUDE_Z_M]])
    ends = points[[0, -1], :2]
    span = width + 2.0 * STRUCTURE_SPAN_M
    stations = np.linspace(4.0, length - 4.0, n + 2)[1:-1] if n > 1 else np.array([length / 2.0])
    stations = np.clip(stations + rng.uniform(-1.0, 1.0, n), 4.0, length - 4.0)
    structures: list[dict] = []
    half_depths = []
    for x in stations:
        kind = STRUCTURE_KINDS[int(rng.integers(len(STRUCTURE_KINDS)))]
        if kind == "beam":
            depth, high = rng.uniform(0.2, 0.5, 2)
            mid = rng.uniform(1.7, 2.3)
            structures.append(_slab(x, 0.0, mid - high / 2.0, mid + high / 2.0, depth, span))
            half_depths.append(depth / 2.0)
        elif kind == "window":
            w, h = rng.uniform(1.0, 1.6, 2)
            east = rng.uniform(-0.8, 0.8)
            mid = rng.uniform(1.8, 2.4)
            sill, top = mid - h / 2.0, mid + h / 2.0
            west_w, east_w = span / 2.0 + east - w / 2.0, span / 2.0 - east - w / 2.0
            structures += [
                _slab(x, -span / 2.0 + west_w / 2.0, 0.0, OBSTACLE_HEIGHT_M, 0.2, west_w),
                _slab(x, span / 2.0 - east_w / 2.0, 0.0, OBSTACLE_HEIGHT_M, 0.2, east_w),
                _slab(x, east, 0.0, sill, 0.2, w),
                _slab(x, east, top, OBSTACLE_HEIGHT_M, 0.2, w),
            ]
            half_depths.append(0.1)
        else:
            depth = rng.uniform(1.0, 3.0)
            structures.append(_slab(x, 0.0, rng.uniform(1.4, 1.8), OBSTACLE_HEIGHT_M, depth, span))
            half_depths.append(depth / 2.0)
    half_depths = np.array(half_depths)
    # 2 m of open way between two structures, face to face, so that each is passed on its own
    if n > 1 and np.any(np.diff(stations) < half_depths[:-1] + half_depths[1:] + 2.0):
        return None
    count = round(float(p["density"]) * length * width / 100.0)
    _check_count(count)
    uprights = []
    for _ in range(count):
        for _attempt in range(1000):
            xy = np.array([rng.uniform(0.0, length), rng.uniform(-width / 2.0, width / 2.0)])
            size = rng.uniform(0.4, 1.2, 2)
            candidate = _box(xy, size, rng.uniform(0.0, math.pi)) if rng.random() < 0.5 else _cylinder(xy, size[0] / 2)
            # 1.5 m from every structure's face (0.9 m: the largest half-diagonal of an upright)
            clear_of_structures = np.min(np.abs(stations - xy[0]) - half_depths) >= 1.5 + 0.9
            if np.min(_surface_distance(candidate, ends)) >= KEEPOUT_M and clear_of_structures:
                break
        else:  # pragma: no cover
            return None
        uprights.append(candidate)
    band = _Band(points[:, :2], width)
    return ("polyline", points, structures + uprights) if _has_passage(uprights, band, ends) else None


def _slab(north_m: float, east_m: float, bottom_m: float, top_m: float, depth_m: float, width_m: float) -> dict:
    """A box square to the line north: depth_m along it, width_m across, from bottom_m to top_m above the ground."""
    return {
        "kind": "box",
        "center": [_r(north_m), _r(east_m), _r(-(bottom_m + top_m) / 2.0)],
        "size": [_r(depth_m), _r(width_m), _r(top_m - bottom_m)],
        "yaw_rad": 0.0,
    }


def _cylinder(xy: np.ndarray, radius: float) -> dict:
    return {
        "kind": "cylinder",
        "center": [_r(xy[0]), _r(xy[1]), -OBSTACLE_HEIGHT_M / 2.0],
        "radius_m": _r(radius),
        "height_m": OBSTACLE_HEIGHT_M,
    }


def _box(xy: np.ndarray, size: np.ndarray, yaw_rad: float) -> dict:
    return {
        "kind": "box",
        "center": [_r(xy[0]), _r(xy[1]), -OBSTACLE_HEIGHT_M / 2.0],
        "size": [_r(size[0]), _r(size[1]), OBSTACLE_HEIGHT_M],
        "yaw_rad": _r(yaw_rad),
    }


def _r(x: float) -> float:
    value = round(float(x), DECIMALS)
    return value + 0.0  # no -0.0


def _mission_name(kind: str, params: Mapping[str, Any]) -> str:
    """E.g. forest_density6_radius0p25_seed7: the kind, the keys that differ from their defaults, the seed."""
    parts = [kind]
    for key, value in params.items():
        if key == "seed" or value != KINDS[kind][key].default:
            parts.append(key + format(value, "g").replace(".", "p").replace("-", "m").replace("+", ""))
    return "_".join(parts)


def _mission(kind: str, params: Mapping[str, Any], spec: str, data: tuple) -> Mission:
    ref_kind, points, obstacles = data
    points = np.round(np.asarray(points, dtype=float), DECIMALS)
    reference = Reference(points, ref_kind, SPEED_MPS)
    timeout = _r(3.0 * reference.duration_s + 20.0)
    name = _mission_name(kind, params)
    document = {
        "name": name,
        "description": f"generated: {spec}",
        "frame": "NED",
        "start": [float(v) for v in points[0]],
        "reference": {"kind": ref_kind, "points": [[float(v) for v in p] for p in points], "speed_mps": SPEED_MPS},
        "goal_radius_m": GOAL_RADIUS_M,
        "timeout_s": timeout,
        "obstacles": obstacles,
        "vehicle": {"max_speed_mps": 1.5, "max_accel_mps2": 2.0},
        "sensor": {"rate_hz": 10.0, "range_noise_m": 0.0, "dropout": 0.0},
        "base_dir": Path("."),
    }
    return Mission.model_validate(document)


# ---------------------------------------------------------------------------------------------------
# The solvability check: a 1 m disc from the start to the goal, in the top view.


@dataclass(frozen=True)
class _Band:
    """The region the way must stay in: points within width / 2 of a path (P, 2), north-east metres."""

    path: np.ndarray
    width: float


def _surface_distance(obstacle: Obstacle | dict, xy: np.ndarray) -> np.ndarray:
    """Horizontal distance (K,) from points xy (K, 2) to an upright obstacle's outline (negative inside)."""
    spec = obstacle if isinstance(obstacle, dict) else obstacle.model_dump()
    c = np.asarray(spec["center"][:2], dtype=float)
    d = np.asarray(xy, dtype=float) - c
    if spec["kind"] == "cylinder":
        return np.linalg.norm(d, axis=-1) - spec["radius_m"]
    if spec["kind"] == "box":
        yaw = spec.get("yaw_rad", 0.0)
        cos, sin = math.cos(yaw), math.sin(yaw)
        local = np.stack([cos * d[..., 0] + sin * d[..., 1], -sin * d[..., 0] + cos * d[..., 1]], axis=-1)
        q = np.abs(local) - np.asarray(spec["size"][:2], dtype=float) / 2.0
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
        return outside + np.minimum(np.max(q, axis=-1), 0.0)
    raise ValueError(f"the gap check knows upright boxes and cylinders, not {spec['kind']!r}")


def _corridor_mask(lo: np.ndarray, shape: tuple[int, int], path: np.ndarray, half_width_m: float) -> np.ndarray:
    """Cells (shape) of the grid from corner lo (2,) at GRID_M whose centres lie within half_width_m of
    a point of path (P, 2), sampled at most 0.1 m apart: within 2 mm of the distance to the polyline."""
    mask = np.zeros(shape, dtype=bool)
    reach = int(math.ceil(half_width_m / GRID_M)) + 1
    for point in path:
        i, j = np.round((point - lo) / GRID_M).astype(int)
        i0, i1 = max(i - reach, 0), min(i + reach + 1, shape[0])
        j0, j1 = max(j - reach, 0), min(j + reach + 1, shape[1])
        if i0 >= i1 or j0 >= j1:
            continue
        north = lo[0] + GRID_M * np.arange(i0, i1) - point[0]
        east = lo[1] + GRID_M * np.arange(j0, j1) - point[1]
        mask[i0:i1, j0:j1] |= north[:, None] ** 2 + east[None, :] ** 2 <= half_width_m**2 + 1e-9
    return mask


def passage_exists(mission: Mission, width_m: float, gap_m: float = GAP_M) -> bool:
    """Whether a disc of diameter gap_m can travel from the mission's start to its goal, in the top view,
    staying within width_m / 2 of the reference path (the generators' acceptance rule; upright obstacles)."""
    path = Reference.from_mission(mission).sample(step_m=0.25)[:, :2]
    ends = mission.reference_points_ned[[0, -1], :2]
    return _has_passage(list(mission.obstacles), _Band(path, width_m), ends, gap_m)


def _has_passage(obstacles: list, band: _Band, ends: np.ndarray, gap_m: float = GAP_M) -> bool:
    """Whether a disc of diameter gap_m fits through from ends[0] to ends[1] (north-east m) in the band."""
    lo = band.path.min(axis=0) - band.width / 2.0 - GRID_M
    hi = band.path.max(axis=0) + band.width / 2.0 + GRID_M
    shape = (int(math.ceil((hi[0] - lo[0]) / GRID_M)) + 1, int(math.ceil((hi[1] - lo[1]) / GRID_M)) + 1)
    path = _densify(band.path, 0.1)
    free = _corridor_mask(lo, shape, path, band.width / 2.0)
    north = lo[0] + GRID_M * np.arange(shape[0])
    east = lo[1] + GRID_M * np.arange(shape[1])
    for obstacle in obstacles:
        window = _window(obstacle, lo, shape, gap_m / 2.0)
        sub = free[window]  # a view: only cells near the obstacle can be closed by it
        ii, jj = np.nonzero(sub)
        if len(ii):
            cells = np.stack([north[window[0]][ii], east[window[1]][jj]], axis=1)
            sub[ii, jj] = _surface_distance(obstacle, cells) >= gap_m / 2.0
    cells = [tuple(np.round((end - lo) / GRID_M).astype(int)) for end in ends]  # the nearest cells
    (i0, j0), (i1, j1) = cells
    if not (free[i0, j0] and free[i1, j1]):
        return False
    return _connected(free, (i0, j0), (i1, j1))


def _window(obstacle: Obstacle | dict, lo: np.ndarray, shape: tuple[int, int], clearance_m: float) -> tuple:
    """Slices of the grid holding every cell whose centre is within clearance_m of the obstacle's outline
    (with 0.1 m to spare, far more than any rounding); the whole grid for a kind of unknown extent."""
    spec = obstacle if isinstance(obstacle, dict) else obstacle.model_dump()
    if spec["kind"] == "cylinder":
        extent = float(spec["radius_m"])
    elif spec["kind"] == "box":
        extent = math.hypot(float(spec["size"][0]), float(spec["size"][1])) / 2.0
    else:
        return (slice(None), slice(None))  # _surface_distance says what it does not know
    reach = extent + clearance_m + 2.0 * GRID_M
    c = np.asarray(spec["center"][:2], dtype=float)
    first = np.floor((c - reach - lo) / GRID_M).astype(int)
    last = np.ceil((c + reach - lo) / GRID_M).astype(int) + 1
    return tuple(
        slice(min(max(int(a), 0), n), min(max(int(b), 0), n)) for a, b, n in zip(first, last, shape, strict=True)
    )


def _connected(free: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> bool:
    """Whether free cells connect start to goal, 4-connected (both free), in one pass: the free cells of
    each row are cut into runs, a run touches the runs of the next row that share a column with it, and a
    breadth-first search goes over the runs (a few per row, not one per cell)."""
    from collections import deque

    rows, cols = free.shape
    step = np.diff(free.astype(np.int8), axis=1, prepend=np.int8(0), append=np.int8(0))
    run_row, run_start = np.nonzero(step == 1)  # row-major: the runs in order, row by row
    _, run_end = np.nonzero(step == -1)  # exclusive
    stride = cols + 2
    start_key = run_row * stride + run_start
    end_key = run_row * stride + run_end
    # The runs of the row above that run k overlaps: [above_first[k], above_last[k]) in run order.
    above_first = np.searchsorted(end_key, (run_row - 1) * stride + run_start, side="right")
    above_last = np.searchsorted(start_key, (run_row - 1) * stride + run_end, side="left")
    count = np.maximum(above_last - above_first, 0)
    lower = np.repeat(np.arange(len(run_row)), count)
    upper = np.repeat(above_first, count) + (np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count))
    a = np.concatenate([lower, upper])
    b = np.concatenate([upper, lower])
    order = np.argsort(a, kind="stable")
    neighbours = b[order].tolist()
    bounds = np.searchsorted(a[order], np.arange(len(run_row) + 1)).tolist()

    def run_of(cell: tuple[int, int]) -> int:
        return int(np.searchsorted(start_key, cell[0] * stride + cell[1], side="right")) - 1

    source, target = run_of(start), run_of(goal)
    seen = bytearray(len(run_row))
    seen[source] = 1
    queue = deque([source])
    while queue:
        k = queue.popleft()
        if k == target:
            return True
        for m in neighbours[bounds[k] : bounds[k + 1]]:
            if not seen[m]:
                seen[m] = 1
                queue.append(m)
    return False


def _densify(path: np.ndarray, step_m: float) -> np.ndarray:
    """The polyline path (P, 2) with points inserted so that none is more than step_m from the next."""
    out = [path[:1]]
    for a, b in zip(path[:-1], path[1:], strict=True):
        n = max(1, int(math.ceil(float(np.linalg.norm(b - a)) / step_m)))
        out.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return np.vstack(out)


# ---------------------------------------------------------------------------------------------------
# YAML


def _number_text(value: float | int) -> str:
    """A number as YAML (1.1, as PyYAML reads it) reads it back exactly: never '1e-05' (a string there)."""
    if isinstance(value, bool):
        raise TypeError("booleans are not numbers here")
    if isinstance(value, int):
        return str(value)
    text = repr(float(value))
    if "e" in text or "E" in text:
        text = np.format_float_positional(float(value), unique=True, trim="0")
    return text if any(c in text for c in ".n") else text + ".0"


def _yaml_value(value: Any) -> str:
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_yaml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {_yaml_value(v)}" for k, v in value.items()) + "}"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return _number_text(value)
    text = str(value)
    return text if re.fullmatch(r"[A-Za-z_][A-Za-z0-9_-]*", text) and text.lower() not in _YAML_WORDS else _quote(text)


_YAML_WORDS = {"true", "false", "yes", "no", "on", "off", "null", "y", "n"}


def _quote(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def mission_to_yaml(mission: Mission, header: str | None = None) -> str:
    """A mission file (YAML text) for `mission`, in the shipped files' layout; `load_mission` /
    `parse_mission` read it back to an equal Mission (mesh paths stay as written: relative to the file).
    header: comment lines to put on top (default: how to regenerate a generated mission)."""
    data = mission.model_dump(mode="python", exclude={"base_dir"})
    if header is None:
        header = "Written by sitl.harness.generate.mission_to_yaml; frame NED (z down, 2 m altitude = -2.0)."
        if mission.description.startswith("generated: "):
            spec = mission.description[len("generated: ") :]
            header += f"\nRegenerate: python -m sitl.harness.generate '{spec}' --out FILE"
    lines = [f"# {line}" if line else "#" for line in header.splitlines()]
    lines += [
        f"name: {_yaml_value(mission.name)}",
        f"description: {_quote(mission.description)}",
        f"frame: {mission.frame}",
    ]
    lines.append(f"start: {_yaml_value(data['start'])}")
    ref = data["reference"]
    lines += ["reference:", f"  kind: {ref['kind']}", "  points:"]
    lines += [f"    - {_yaml_value(p)}" for p in ref["points"]]
    lines.append(f"  speed_mps: {_number_text(ref['speed_mps'])}")
    lines.append(f"goal_radius_m: {_number_text(data['goal_radius_m'])}")
    lines.append(f"timeout_s: {_number_text(data['timeout_s'])}")
    if data["obstacles"]:
        lines.append("obstacles:")
        for obstacle in data["obstacles"]:
            entry = {"kind": obstacle.pop("kind"), **obstacle}
            if not any(entry.get("velocity_mps", ())):
                entry.pop("velocity_mps", None)  # static: the default, left out as in the shipped files
            lines.append(f"  - {_yaml_value(entry)}")
    else:
        lines.append("obstacles: []")
    lines.append(f"vehicle: {_yaml_value(data['vehicle'])}")
    lines.append(f"sensor: {_yaml_value(sensor_section(data['sensor']))}")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """`python -m sitl.harness.generate SPEC [--out FILE]`: write the mission of a spec (stdout without --out).
    Exit status 0 done, 2 bad spec (nothing written)."""
    import argparse
    import sys

    parser = argparse.ArgumentParser(
        prog="python -m sitl.harness.generate", description="Write a generated mission file."
    )
    parser.add_argument("spec", help="KIND:key=value,... e.g. forest:density=4,length=20,radius=0.3,seed=7")
    parser.add_argument("--out", type=Path, default=None, help="mission file to write (default: stdout)")
    args = parser.parse_args(argv)
    try:
        text = mission_to_yaml(generate_mission(args.spec))
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.out is None:
        sys.stdout.write(text)
    else:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text, encoding="utf-8")
    return EXIT_OK


if __name__ == "__main__":
    raise SystemExit(main())
