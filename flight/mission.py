"""Mission files: the YAML format of DESIGN.md, loaded and validated in one place.

A mission names a start, a reference trajectory, a goal radius, a timeout and the obstacles of its world,
all in PX4 local NED (z down: 2 m altitude is z = -2.0). `load_mission` is the only way a mission enters
dualtrack: the SITL vehicle, the bench, the flight process and the plots all call it, so a file that
loads here flies everywhere, and a file that does not gets one `MissionError` that names the file, the
field, the line and what was expected. Commands exit with status 2 on it.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

# ---------------------------------------------------------------------------------------------------
# Errors


@dataclass(frozen=True)
class Problem:
    """One thing wrong with a mission file."""

    field: str  # dotted path, e.g. "obstacles[2].size[1]"; "" for the whole file
    message: str  # what was expected, and what was found
    line: int | None = None  # 1-based line in the file, where the YAML parser gives one
    column: int | None = None


class MissionError(ValueError):
    """A mission file that cannot be flown. `str()` gives the full, user-facing message."""

    def __init__(self, source: str, problems: Sequence[Problem]):
        self.source = source
        self.problems = tuple(problems)
        super().__init__(self._format())

    def _format(self) -> str:
        lines = []
        for p in self.problems:
            where = self.source
            if p.line is not None:
                where += f":{p.line}"
                if p.column is not None:
                    where += f":{p.column}"
            field = f" {p.field}:" if p.field else ""
            lines.append(f"{where}:{field} {p.message}")
        return "\n".join(lines)


# ---------------------------------------------------------------------------------------------------
# Schema. Numbers are strict (no "1.5" strings, no booleans) and finite; unknown keys are refused.

Real = Annotated[float, Field(strict=True, allow_inf_nan=False)]
PositiveReal = Annotated[float, Field(strict=True, allow_inf_nan=False, gt=0.0)]
NonNegativeReal = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0.0)]
Vec3 = Annotated[list[Real], Field(min_length=3, max_length=3)]
Size3 = Annotated[list[PositiveReal], Field(min_length=3, max_length=3)]

COLLISION_CLEARANCE_M = 0.25  # DESIGN.md: the vehicle centre within 0.25 m of an obstacle surface


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class _ObstacleBase(_Strict):
    center: Vec3
    velocity_mps: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0])  # constant; zero = static

    @property
    def center_ned(self) -> np.ndarray:
        return np.array(self.center, dtype=float)

    @property
    def velocity_ned(self) -> np.ndarray:
        return np.array(self.velocity_mps, dtype=float)

    @property
    def moving(self) -> bool:
        return any(v != 0.0 for v in self.velocity_mps)


class Box(_ObstacleBase):
    kind: Literal["box"]
    size: Size3  # along the box's own x, y, z axes, metres
    yaw_rad: Real = 0.0


class Cylinder(_ObstacleBase):
    kind: Literal["cylinder"]  # upright: its axis is NED z
    radius_m: PositiveReal
    height_m: PositiveReal


class Sphere(_ObstacleBase):
    kind: Literal["sphere"]
    radius_m: PositiveReal


class Hoop(_ObstacleBase):
    """A ring to fly through: a torus standing upright, its axis horizontal along yaw_rad
    (yaw 0: the axis points north, so the vehicle passes it flying north or south)."""

    kind: Literal["hoop"]
    radius_m: PositiveReal  # from the axis to the centre of the tube
    tube_m: PositiveReal  # radius of the tube
    yaw_rad: Real = 0.0

    @model_validator(mode="after")
    def _tube_inside_ring(self) -> Hoop:
        if self.tube_m >= self.radius_m:
            raise ValueError(
                f"tube_m ({self.tube_m}) must be smaller than radius_m ({self.radius_m}), or the hoop has no hole"
            )
        return self


class Mesh(_ObstacleBase):
    """A triangle mesh from an .obj, .stl or .ply file, placed at `center` and turned by `yaw_rad`.
    The file's coordinates are NED unless `file_frame: ENU` says they are ENU (Gazebo, most CAD)."""

    kind: Literal["mesh"]
    file: Annotated[str, Field(strict=True, min_length=1)]  # relative to the mission file
    yaw_rad: Real = 0.0
    scale: PositiveReal = 1.0
    file_frame: Literal["NED", "ENU"] = "NED"

    @field_validator("file")
    @classmethod
    def _mesh_suffix(cls, value: str) -> str:
        if Path(value).suffix.lower() not in MESH_SUFFIXES:
            raise ValueError(f"a mesh file must be one of {', '.join(MESH_SUFFIXES)}, got {value!r}")
        return value


MESH_SUFFIXES = (".obj", ".stl", ".ply")

Obstacle = Annotated[Union[Box, Cylinder, Sphere, Hoop, Mesh], Field(discriminator="kind")]  # noqa: UP007


class ReferenceSpec(_Strict):
    kind: Literal["polyline", "spline"]
    points: Annotated[list[Vec3], Field(min_length=2)]
    speed_mps: PositiveReal

    @field_validator("points")
    @classmethod
    def _no_consecutive_duplicates(cls, points: list[list[float]]) -> list[list[float]]:
        for i in range(1, len(points)):
            if math.dist(points[i - 1], points[i]) < 1e-3:
                raise ValueError(
                    f"points {i - 1} and {i} are the same point ({points[i]}); consecutive points must differ"
                )
        return points


class VehicleSpec(_Strict):
    max_speed_mps: PositiveReal = 1.5  # the paper's limits
    max_accel_mps2: PositiveReal = 2.0


class SensorSpec(_Strict):
    rate_hz: PositiveReal = 10.0
    range_noise_m: NonNegativeReal = 0.0  # standard deviation of the range noise
    dropout: Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0.0, lt=1.0)] = 0.0


class Mission(_Strict):
    """A validated mission. Positions are NED metres; build numpy arrays with the `*_ned` properties."""

    name: Annotated[str, Field(strict=True, pattern=r"^[A-Za-z0-9_-]+$")]
    description: Annotated[str, Field(strict=True)] = ""
    frame: Literal["NED"]
    start: Vec3
    reference: ReferenceSpec
    goal_radius_m: PositiveReal
    timeout_s: PositiveReal
    obstacles: list[Obstacle] = Field(default_factory=list)
    vehicle: VehicleSpec = Field(default_factory=VehicleSpec)
    sensor: SensorSpec = Field(default_factory=SensorSpec)
    # Where the file was read from: mesh paths are relative to it. Not part of the file format.
    base_dir: Path | None = Field(default=None, exclude=True)

    @field_validator("start")
    @classmethod
    def _start_above_ground(cls, start: list[float]) -> list[float]:
        if start[2] >= 0.0:
            raise ValueError(f"z = {start[2]} is on or below the ground; NED z points down (2 m altitude is z = -2.0)")
        return start

    @model_validator(mode="after")
    def _consistent(self) -> Mission:
        for i, p in enumerate(self.reference.points):
            if p[2] >= 0.0:
                raise _FieldError(
                    ("reference", "points", i, 2),
                    f"z = {p[2]} is on or below the ground; NED z points down (2 m altitude is z = -2.0)",
                )
        if self.reference.speed_mps > self.vehicle.max_speed_mps:
            raise _FieldError(
                ("reference", "speed_mps"),
                f"{self.reference.speed_mps} m/s is faster than vehicle.max_speed_mps "
                f"({self.vehicle.max_speed_mps} m/s); the vehicle could not keep up",
            )
        if math.dist(self.start, self.reference.points[-1]) <= self.goal_radius_m:
            raise _FieldError(
                ("goal_radius_m",),
                f"the start is already within goal_radius_m ({self.goal_radius_m} m) of the last reference "
                "point, so the mission would succeed without flying",
            )
        return self

    # Arrays, NED metres.
    @property
    def start_ned(self) -> np.ndarray:
        return np.array(self.start, dtype=float)

    @property
    def goal_ned(self) -> np.ndarray:
        return np.array(self.reference.points[-1], dtype=float)

    @property
    def reference_points_ned(self) -> np.ndarray:
        return np.array(self.reference.points, dtype=float)

    def mesh_path(self, obstacle: Mesh) -> Path:
        """The mesh file of a mesh obstacle, resolved against the mission file's folder."""
        path = Path(obstacle.file)
        return path if path.is_absolute() or self.base_dir is None else self.base_dir / path


class _FieldError(ValueError):
    """Raised inside a model validator to blame one field (pydantic would blame the whole model)."""

    def __init__(self, loc: tuple[str | int, ...], message: str):
        super().__init__(message)
        self.loc = loc
        self.message = message


# ---------------------------------------------------------------------------------------------------
# Loading


def load_mission(path: str | Path) -> Mission:
    """Read and validate a mission file. Raises `MissionError` naming the file, field and line."""
    path = Path(path)
    source = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise MissionError(source, [Problem("", "no such mission file")]) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise MissionError(source, [Problem("", f"cannot read the mission file: {exc}")]) from None
    return parse_mission(text, source=source, base_dir=path.parent)


def parse_mission(text: str, source: str = "<mission>", base_dir: str | Path | None = None) -> Mission:
    """Validate mission YAML text. `base_dir` resolves relative mesh paths (default: the current folder)."""
    data, lines = _parse_yaml(text, source)
    if not isinstance(data, dict):
        raise MissionError(
            source, [Problem("", f"a mission file must be a YAML mapping of keys, got {_kind(data)}", 1)]
        )
    try:
        mission = Mission.model_validate({**data, "base_dir": Path(base_dir) if base_dir is not None else Path(".")})
    except ValidationError as exc:
        raise MissionError(source, _problems_from_validation(exc, data, lines)) from None
    _check_mesh_files(mission, source, lines)
    return mission


def check_mesh_file(path: Path) -> tuple[int, int]:
    """Read a mesh with Open3D; return (vertices, triangles). Raises ValueError if it is not a usable mesh."""
    if not path.is_file():
        raise ValueError(f"mesh file {str(path)!r} does not exist")
    try:
        with path.open("rb"):
            pass
    except OSError as exc:
        raise ValueError(f"mesh file {str(path)!r} cannot be read: {exc}") from None
    import open3d as o3d  # heavy: only when a mission has a mesh

    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh = o3d.io.read_triangle_mesh(str(path))
    vertices = np.asarray(mesh.vertices)
    triangles = np.asarray(mesh.triangles)
    if len(triangles) == 0 or len(vertices) == 0:
        raise ValueError(f"mesh file {str(path)!r} is not a readable .obj/.stl/.ply triangle mesh (no triangles in it)")
    if not np.all(np.isfinite(vertices)):
        raise ValueError(f"mesh file {str(path)!r} has NaN or infinite vertex coordinates")
    return len(vertices), len(triangles)


def _check_mesh_files(mission: Mission, source: str, lines: dict[tuple, int]) -> None:
    problems = []
    for i, obstacle in enumerate(mission.obstacles):
        if isinstance(obstacle, Mesh):
            try:
                check_mesh_file(mission.mesh_path(obstacle))
            except ValueError as exc:
                loc = ("obstacles", i, "file")
                problems.append(Problem(_dotted(loc), str(exc), lines.get(loc)))
    if problems:
        raise MissionError(source, problems)


class _LineLoader(yaml.SafeLoader):
    """A safe loader that refuses duplicate keys (PyYAML silently keeps the last one)."""


def _construct_mapping(loader: _LineLoader, node: yaml.MappingNode, deep: bool = False) -> dict:
    seen: dict[Any, int] = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=True)
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r} (first at line {seen[key]})", key_node.start_mark
            )
        seen[key] = key_node.start_mark.line + 1
    return loader.construct_mapping(node, deep=deep)


_LineLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def _parse_yaml(text: str, source: str) -> tuple[Any, dict[tuple, int]]:
    """Parse YAML; return the data and the 1-based line of every key and list item, by path."""
    loader = _LineLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            raise MissionError(source, [Problem("", "the mission file is empty")])
        data = loader.construct_document(node)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        what = exc.problem or exc.context or "invalid YAML"
        line, col = (mark.line + 1, mark.column + 1) if mark else (None, None)
        what = what if what.startswith("duplicate key") else f"YAML syntax error: {what}"
        raise MissionError(source, [Problem("", what, line, col)]) from None
    except yaml.YAMLError as exc:
        raise MissionError(source, [Problem("", f"YAML syntax error: {exc}")]) from None
    finally:
        loader.dispose()
    lines: dict[tuple, int] = {}
    _record_lines(node, (), lines)
    return data, lines


def _record_lines(node: yaml.Node, path: tuple, lines: dict[tuple, int]) -> None:
    lines[path] = node.start_mark.line + 1
    if isinstance(node, yaml.MappingNode):
        for key_node, value_node in node.value:
            key = key_node.value
            lines[path + (key,)] = key_node.start_mark.line + 1
            _record_lines(value_node, path + (key,), lines)
            lines[path + (key,)] = key_node.start_mark.line + 1  # the key's line, not its value's
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            _record_lines(item, path + (i,), lines)


_ALLOWED_KEYS = {
    (): Mission,
    ("reference",): ReferenceSpec,
    ("vehicle",): VehicleSpec,
    ("sensor",): SensorSpec,
}
_OBSTACLE_MODELS = {"box": Box, "cylinder": Cylinder, "sphere": Sphere, "hoop": Hoop, "mesh": Mesh}


def _problems_from_validation(exc: ValidationError, data: dict, lines: dict[tuple, int]) -> list[Problem]:
    problems = []
    # Unknown keys first: a misspelt key also shows up as a missing one, and the typo is the cause.
    errors = sorted(exc.errors(include_url=False), key=lambda e: e["type"] != "extra_forbidden")
    for err in errors:
        ctx_error = (err.get("ctx") or {}).get("error")
        loc = tuple(err["loc"])
        if isinstance(ctx_error, _FieldError):
            loc, message = ctx_error.loc, ctx_error.message
        else:
            loc = _data_path(loc, data)
            message = _describe(err, loc, data)
        problems.append(Problem(_dotted(loc), message, _line_of(loc, lines)))
    return problems


def _data_path(loc: tuple, data: Any) -> tuple:
    """Pydantic's error location, less the union tags it inserts (e.g. 'box'), as a path into the data."""
    path: list[Any] = []
    node = data
    for part in loc:
        if isinstance(node, dict) and part in node:
            path.append(part)
            node = node[part]
        elif isinstance(node, list) and isinstance(part, int) and 0 <= part < len(node):
            path.append(part)
            node = node[part]
        elif isinstance(part, str) and isinstance(node, dict) and node.get("kind") == part:
            continue  # the discriminated union's tag
        else:
            path.append(part)  # a missing field, or below a value that is not a container
            node = None
    return tuple(path)


def _describe(err: dict, loc: tuple, data: dict) -> str:
    kind = err["type"]
    got = err.get("input")
    if kind == "extra_forbidden":
        allowed = _allowed_keys(loc[:-1], data)
        close = difflib.get_close_matches(str(loc[-1]), allowed, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        return f"unknown key {loc[-1]!r}{hint}" + (f"; expected one of: {', '.join(allowed)}" if allowed else "")
    if kind == "missing":
        return "required but missing"
    if kind == "finite_number":
        return f"expected a finite number, got {got!r}"
    if kind in ("float_type", "float_parsing"):
        return f"expected a number, got {_kind(got)} {got!r}"
    if kind in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
        bound = {"greater_than": "> ", "greater_than_equal": ">= ", "less_than": "< ", "less_than_equal": "<= "}[kind]
        limit = next(iter(err["ctx"].values()))
        return f"expected a number {bound}{limit:g}, got {got!r}"
    if kind in ("too_short", "too_long"):
        ctx = err["ctx"]
        if loc and loc[-1] == "points" and kind == "too_short":
            return f"expected at least 2 reference points, got {ctx['actual_length']}"
        if ctx.get("min_length") == 3 or ctx.get("max_length") == 3:
            return f"expected 3 numbers [x, y, z], got {ctx['actual_length']}"
        return err["msg"]
    if kind == "literal_error":
        return f"expected {err['ctx']['expected']}, got {got!r}"
    if kind == "union_tag_invalid":
        return f"unknown obstacle kind {err['ctx']['tag']!r}; expected one of: {', '.join(_OBSTACLE_MODELS)}"
    if kind == "union_tag_not_found":
        return f"an obstacle needs a 'kind': one of {', '.join(_OBSTACLE_MODELS)}"
    if kind == "string_pattern_mismatch":
        return f"expected letters, digits, '_' and '-' only, got {got!r}"
    if kind in ("list_type", "dict_type", "model_type", "model_attributes_type", "string_type"):
        want = {"list_type": "a list", "string_type": "a string"}.get(kind, "a mapping of keys")
        return f"expected {want}, got {_kind(got)} {got!r}"
    if kind == "value_error":
        return str(err["ctx"]["error"])
    return f"{err['msg']} (got {got!r})"


def _allowed_keys(parent: tuple, data: dict) -> list[str]:
    model = _ALLOWED_KEYS.get(parent)
    if model is None and len(parent) == 2 and parent[0] == "obstacles":
        obstacle = data.get("obstacles", [None] * (parent[1] + 1))[parent[1]]
        model = _OBSTACLE_MODELS.get(obstacle.get("kind")) if isinstance(obstacle, dict) else None
    if model is None:
        return []
    return [name for name in model.model_fields if name != "base_dir"]


def _line_of(loc: tuple, lines: dict[tuple, int]) -> int | None:
    for n in range(len(loc), -1, -1):
        if loc[:n] in lines:
            return lines[loc[:n]]
    return None


def _dotted(loc: Iterable) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def _kind(value: Any) -> str:
    if value is None:
        return "nothing"
    return {
        bool: "a boolean",
        str: "a string",
        int: "an integer",
        float: "a number",
        list: "a list",
        dict: "a mapping",
    }.get(type(value), type(value).__name__)
