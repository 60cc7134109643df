"""Mission files: the YAML format of DESIGN.md, loaded and validated in one place.

A mission names a start, a reference trajectory, a goal radius, a timeout and the obstacles of its world,
all in PX4 local NED (z down: 2 m altitude is z = -2.0). `load_mission` is the only way a mission enters
dualtrack: the SITL vehicle, the bench, the flight process and the plots all call it, so a file that
loads here flies everywhere, and a file that does not gets one `MissionError` that names the file, the
field, the line and what was expected. Commands exit with status 2 on it.

Hostile files are refused cheaply, before anything expensive (docs/missions.md, "Limits"): the bounded
reading and YAML caps of flight/safe_yaml.py, then bounds on every number, list and string of the
schema, on the reference's length, and on the world's size (obstacles, triangles, mesh files). A
MissionError's message is one line of at most MAX_MESSAGE_CHARS characters.
"""

from __future__ import annotations

import difflib
import math
import os
import stat
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from flight import safe_yaml
from flight.safe_yaml import SafeYamlError, bounded_path, one_line, short_repr
from flight.sensors import PAPER, PRESETS, merged_sensor, parse_sensor_option, with_preset
from perception.frames import enu_to_ned, yaw_matrix_ned

# ---------------------------------------------------------------------------------------------------
# Limits (docs/missions.md, "Limits"). The YAML caps (file size, nodes, aliases, depth) are safe_yaml's.

MAX_FILE_BYTES = safe_yaml.MAX_FILE_BYTES  # 1 MiB
MAX_COORDINATE_M = 10_000.0  # |x|, |y|, |z| of every position: start, reference points, obstacle centres
MAX_SIZE_M = 10_000.0  # every length: sizes, radii, heights, goal_radius_m
MAX_SPEED_MPS = 100.0  # vehicle.max_speed_mps, and every component of an obstacle's velocity
MAX_ACCEL_MPS2 = 100.0
MAX_TIMEOUT_S = 86_400.0  # one day
MAX_YAW_RAD = 100.0  # about 16 turns; more is a typo
MAX_MESH_SCALE = 1_000.0
MAX_RATE_HZ = 100.0
MAX_RANGE_NOISE_M = 10.0
MAX_CHANNELS = 256  # sensor.channels: the most of any LiDAR sold (Ouster's and Hesai's 128, twice)
MAX_COLUMNS = 4_096  # sensor.columns (Ouster's 2048 mode, twice)
MAX_RAYS = 524_288  # channels x columns: an OS0-128 in its 2048 mode is 262,144
MAX_RANGE_M = 1_000.0  # sensor.max_range_m
MAX_MIN_RANGE_M = 10.0  # sensor.min_range_m
MAX_MOUNT_OFFSET_M = 10.0  # |each coordinate| of sensor.mount.translation_m
MAX_REFERENCE_POINTS = 10_000
MAX_REFERENCE_LENGTH_M = 2_000.0  # the sum of the chords: a polyline's length, a lower bound of a spline's
MAX_OBSTACLES = 1_000
MAX_WORLD_TRIANGLES = 2_000_000  # the world's meshes, as sitl/world.py tessellates them (about 150 MB)
MAX_MESH_FILE_BYTES = 64 << 20  # each mesh file
MAX_MESH_FILES_BYTES = 256 << 20  # all of a mission's mesh files together
MAX_NAME_CHARS = 128
MAX_DESCRIPTION_CHARS = 1_000
MAX_PATH_CHARS = 1_024  # a mesh file's name
MAX_MESSAGE_CHARS = 500  # a MissionError's message: one line
MAX_PROBLEM_CHARS = 300  # one problem in it
MAX_PROBLEMS_SHOWN = 3  # then "and K more problems"

# Triangles of each kind of obstacle in sitl/world.py (round ones at its fixed resolution).
_TRIANGLES = {"box": 12, "cylinder": 4 * 96, "sphere": 9_024, "hoop": 2 * 96 * 24}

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
        """One line of at most MAX_MESSAGE_CHARS: the first problems, each "FILE:LINE:COL: FIELD: MESSAGE"
        (at most MAX_PROBLEM_CHARS), joined by " | ", then "| and K more problems"."""
        source = bounded_path(self.source)
        parts: list[str] = []
        used = 0
        for p in self.problems[:MAX_PROBLEMS_SHOWN]:
            where = source
            if p.line is not None:
                where += f":{p.line}"
                if p.column is not None:
                    where += f":{p.column}"
            field = f" {one_line(p.field, 80)}:" if p.field else ""
            part = one_line(f"{where}:{field} {one_line(p.message)}", MAX_PROBLEM_CHARS)
            if parts and used + 3 + len(part) > MAX_MESSAGE_CHARS - 30:
                break
            parts.append(part)
            used += len(part) + (3 if len(parts) > 1 else 0)
        more = len(self.problems) - len(parts)
        if more:
            parts.append(f"and {more} more problem{'s' if more > 1 else ''}")
        return one_line(" | ".join(parts), MAX_MESSAGE_CHARS)


# ---------------------------------------------------------------------------------------------------
# Schema. Numbers are strict (no "1.5" strings, no booleans) and finite; unknown keys are refused.

# Every number is also bounded (the Limits above), so that no file can make anything downstream huge.


def _real(**bounds) -> Any:
    return Annotated[float, Field(strict=True, allow_inf_nan=False, **bounds)]


Coordinate = _real(ge=-MAX_COORDINATE_M, le=MAX_COORDINATE_M)
Length = _real(gt=0.0, le=MAX_SIZE_M)
Yaw = _real(ge=-MAX_YAW_RAD, le=MAX_YAW_RAD)
SpeedComponent = _real(ge=-MAX_SPEED_MPS, le=MAX_SPEED_MPS)
Speed = _real(gt=0.0, le=MAX_SPEED_MPS)
Accel = _real(gt=0.0, le=MAX_ACCEL_MPS2)
Timeout = _real(gt=0.0, le=MAX_TIMEOUT_S)
MeshScale = _real(gt=0.0, le=MAX_MESH_SCALE)
RateHz = _real(gt=0.0, le=MAX_RATE_HZ)
RangeNoise = _real(ge=0.0, le=MAX_RANGE_NOISE_M)
Vec3 = Annotated[list[Coordinate], Field(min_length=3, max_length=3)]
Elevation = _real(ge=-90.0, le=90.0)
MountOffset = _real(ge=-MAX_MOUNT_OFFSET_M, le=MAX_MOUNT_OFFSET_M)
MountAngle = _real(ge=-360.0, le=360.0)
MinRange = _real(ge=0.0, le=MAX_MIN_RANGE_M)
MaxRange = _real(gt=0.0, le=MAX_RANGE_M)
SensorPreset = Literal[tuple(PRESETS)]  # type: ignore[valid-type]
Velocity3 = Annotated[list[SpeedComponent], Field(min_length=3, max_length=3)]
Size3 = Annotated[list[Length], Field(min_length=3, max_length=3)]

COLLISION_CLEARANCE_M = 0.25  # DESIGN.md: the vehicle centre within 0.25 m of an obstacle surface


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class _ObstacleBase(_Strict):
    center: Vec3
    velocity_mps: Velocity3 = Field(default_factory=lambda: [0.0, 0.0, 0.0])  # constant; zero = static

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
    yaw_rad: Yaw = 0.0


class Cylinder(_ObstacleBase):
    kind: Literal["cylinder"]  # upright: its axis is NED z
    radius_m: Length
    height_m: Length


class Sphere(_ObstacleBase):
    kind: Literal["sphere"]
    radius_m: Length


class Hoop(_ObstacleBase):
    """A ring to fly through: a torus standing upright, its axis horizontal along yaw_rad
    (yaw 0: the axis points north, so the vehicle passes it flying north or south)."""

    kind: Literal["hoop"]
    radius_m: Length  # from the axis to the centre of the tube
    tube_m: Length  # radius of the tube
    yaw_rad: Yaw = 0.0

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
    file: Annotated[str, Field(strict=True, min_length=1, max_length=MAX_PATH_CHARS)]  # relative to the mission file
    yaw_rad: Yaw = 0.0
    scale: MeshScale = 1.0
    file_frame: Literal["NED", "ENU"] = "NED"

    @field_validator("file")
    @classmethod
    def _mesh_suffix(cls, value: str) -> str:
        if Path(value).suffix.lower() not in MESH_SUFFIXES:
            raise ValueError(f"a mesh file must be one of {', '.join(MESH_SUFFIXES)}, got {short_repr(value)}")
        return value


MESH_SUFFIXES = (".obj", ".stl", ".ply")

Obstacle = Annotated[Union[Box, Cylinder, Sphere, Hoop, Mesh], Field(discriminator="kind")]  # noqa: UP007


class ReferenceSpec(_Strict):
    kind: Literal["polyline", "spline"]
    points: Annotated[list[Vec3], Field(min_length=2, max_length=MAX_REFERENCE_POINTS)]
    speed_mps: Speed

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
    max_speed_mps: Speed = 1.5  # the paper's limits
    max_accel_mps2: Accel = 2.0


class MountSpec(_Strict):
    """Where the LiDAR sits: its origin in the body frame (FRD, metres) and the sensor-to-body rotation as
    roll, pitch, yaw in degrees (ZYX, as PX4's Euler angles). [180, 0, 0] is a sensor mounted upside down."""

    translation_m: Annotated[list[MountOffset], Field(min_length=3, max_length=3)] = [0.0, 0.0, 0.0]
    rpy_deg: Annotated[list[MountAngle], Field(min_length=3, max_length=3)] = [0.0, 0.0, 0.0]


class SensorSpec(_Strict):
    """The LiDAR (flight/sensors.py): a preset of a real sensor, or its keys one by one; the keys given
    override the preset's. The default is the paper's sensor."""

    preset: SensorPreset | None = None
    rate_hz: RateHz = PAPER["rate_hz"]
    range_noise_m: RangeNoise = 0.0  # standard deviation of the range noise
    dropout: Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0.0, lt=1.0)] = 0.0
    channels: Annotated[int, Field(strict=True, ge=1, le=MAX_CHANNELS)] = PAPER["channels"]
    vertical_min_deg: Elevation = PAPER["vertical_min_deg"]  # the lowest beam
    vertical_max_deg: Elevation = PAPER["vertical_max_deg"]  # the highest beam
    columns: Annotated[int, Field(strict=True, ge=1, le=MAX_COLUMNS)] = PAPER["columns"]  # over 360 deg
    min_range_m: MinRange = PAPER["min_range_m"]
    max_range_m: MaxRange = PAPER["max_range_m"]
    mount: MountSpec = Field(default_factory=MountSpec)

    @model_validator(mode="before")
    @classmethod
    def _preset(cls, data: Any) -> Any:
        return with_preset(data) if isinstance(data, dict) else data

    @model_validator(mode="after")
    def _consistent(self) -> SensorSpec:
        if self.min_range_m >= self.max_range_m:
            raise _FieldError(
                ("sensor", "min_range_m"), f"{self.min_range_m:g} m is not below max_range_m {self.max_range_m:g} m"
            )
        if self.channels > 1 and self.vertical_min_deg >= self.vertical_max_deg:
            raise _FieldError(
                ("sensor", "vertical_min_deg"),
                f"{self.vertical_min_deg:g} deg is not below vertical_max_deg {self.vertical_max_deg:g} deg "
                f"({self.channels} channels)",
            )
        if self.channels == 1 and self.vertical_min_deg != self.vertical_max_deg:
            raise _FieldError(
                ("sensor", "channels"), "one channel has one elevation: vertical_min_deg = vertical_max_deg"
            )
        if self.n_rays > MAX_RAYS:
            raise _FieldError(
                ("sensor", "channels"),
                f"{self.channels} x {self.columns} rays a scan: more than the limit of {MAX_RAYS:,}",
            )
        return self

    @property
    def n_rays(self) -> int:
        return self.channels * self.columns


class Mission(_Strict):
    """A validated mission. Positions are NED metres; build numpy arrays with the `*_ned` properties."""

    name: Annotated[str, Field(strict=True, max_length=MAX_NAME_CHARS, pattern=r"^[A-Za-z0-9_-]+$")]
    description: Annotated[str, Field(strict=True, max_length=MAX_DESCRIPTION_CHARS)] = ""
    frame: Literal["NED"]
    start: Vec3
    reference: ReferenceSpec
    goal_radius_m: Length
    timeout_s: Timeout
    obstacles: Annotated[list[Obstacle], Field(max_length=MAX_OBSTACLES)] = Field(default_factory=list)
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
        chords = math.fsum(
            math.dist(a, b) for a, b in zip(self.reference.points, self.reference.points[1:], strict=False)
        )
        if chords > MAX_REFERENCE_LENGTH_M:  # before anything samples it: a spline is tabulated every 2 cm
            raise _FieldError(
                ("reference", "points"),
                f"the reference is {chords:.0f} m long (the sum of the distances between its points); "
                f"at most {MAX_REFERENCE_LENGTH_M:g} m",
            )
        if chords > self.vehicle.max_speed_mps * self.timeout_s:
            raise _FieldError(
                ("reference", "points"),
                f"the reference is {chords:.1f} m long, more than the vehicle can fly in timeout_s "
                f"({self.timeout_s:g} s) at vehicle.max_speed_mps ({self.vehicle.max_speed_mps:g} m/s): "
                f"{self.vehicle.max_speed_mps * self.timeout_s:.1f} m",
            )
        triangles = sum(_TRIANGLES.get(o.kind, 0) for o in self.obstacles)
        if triangles > MAX_WORLD_TRIANGLES:
            raise _FieldError(
                ("obstacles",),
                f"the obstacles make a world of {triangles:,} triangles (a sphere is {_TRIANGLES['sphere']:,}, "
                f"a hoop {_TRIANGLES['hoop']:,}); at most {MAX_WORLD_TRIANGLES:,}",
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

    # The exact text this Mission was validated from (parse_mission / load_mission), for the flight log's
    # provenance: what was checked is what is logged, the file is never read again. Kept in the instance's
    # __dict__ outside the fields, so that it is neither validated, serialised nor compared (pydantic's
    # __eq__ compares fields only); a Mission built otherwise has none.
    @property
    def source_text(self) -> str | None:
        """The YAML text parse_mission validated into this Mission, or None (built from data, or a copy
        with fields changed)."""
        return self.__dict__.get("_source_text")

    def model_copy(self, *, update: Mapping[str, Any] | None = None, deep: bool = False) -> Mission:
        copy = super().model_copy(update=update, deep=deep)
        if update:  # no longer what the text says
            copy.__dict__.pop("_source_text", None)
        return copy


class _FieldError(ValueError):
    """Raised inside a model validator to blame one field (pydantic would blame the whole model)."""

    def __init__(self, loc: tuple[str | int, ...], message: str):
        super().__init__(message)
        self.loc = loc
        self.message = message


# ---------------------------------------------------------------------------------------------------
# Loading


def load_mission(path: str | Path) -> Mission:
    """Read and validate a mission file. Raises `MissionError` naming the file, field and line.

    The file must be a regular file of at most MAX_FILE_BYTES of UTF-8 text; no more than that is ever
    read (a FIFO or /dev/zero is refused, not read)."""
    source = str(path)
    try:
        text = safe_yaml.read_text(path, MAX_FILE_BYTES, what="mission file")
    except SafeYamlError as exc:
        raise MissionError(source, [Problem("", exc.message, exc.line, exc.column)]) from None
    return parse_mission(text, source=source, base_dir=Path(path).parent)


def parse_mission(text: str, source: str = "<mission>", base_dir: str | Path | None = None) -> Mission:
    """Validate mission YAML text. `base_dir` resolves relative mesh paths (default: the current folder).
    Raises MissionError, and nothing else, for any text (the Limits of docs/missions.md)."""
    data, lines = _parse_yaml(text, source)
    if not isinstance(data, dict):
        raise MissionError(
            source, [Problem("", f"a mission file must be a YAML mapping of keys, got {_kind(data)}", 1)]
        )
    try:
        try:
            mission = Mission.model_validate(
                {**data, "base_dir": Path(base_dir) if base_dir is not None else Path(".")}
            )
        except ValidationError as exc:
            raise MissionError(source, _problems_from_validation(exc, data, lines)) from None
        _check_mesh_files(mission, source, lines)
        object.__setattr__(mission, "_source_text", text)  # what was validated: Mission.source_text
    except (MemoryError, RecursionError, OverflowError) as exc:  # the caps should make these impossible
        raise MissionError(source, [Problem("", f"the mission is too large to check ({type(exc).__name__})")]) from None
    return mission


class _SensorOnly(_Strict):
    sensor: SensorSpec


def with_sensor(mission: Mission, option: str | None) -> Mission:
    """The mission flown with `--sensor OPTION` (flight/sensors.py: a preset, key=value items, or both; a
    preset replaces the mission's scan, keeping its range noise, dropout and mount). None or "" is the mission as
    it is. MissionError from "--sensor", one line, if the option or the sensor it makes is bad."""
    if not option:
        return mission
    try:
        given = parse_sensor_option(option)
    except ValueError as exc:
        raise MissionError("--sensor", [Problem("", str(exc))]) from None
    section = merged_sensor(mission.sensor.model_dump(), given)
    try:
        sensor = _SensorOnly.model_validate({"sensor": section}).sensor
    except ValidationError as exc:
        raise MissionError("--sensor", _problems_from_validation(exc, {"sensor": section}, {})) from None
    return mission.model_copy(update={"sensor": sensor})


def brain_config(mission: Mission, base=None):
    """The decision core's configuration for a mission (policies.brain.BrainConfig): `base` (default
    BrainConfig()) under the mission's speed limit, with the near field's memory for its sensor
    (perception.near_field: on for a sensor blinder near than the level frame's crop). The one place the
    flight process, `dualtrack fly`'s checks, replay and the bench make it: they decide alike."""
    import dataclasses

    from perception.near_field import near_field_for
    from policies.brain import BrainConfig

    base = base or BrainConfig()
    return dataclasses.replace(
        base,
        max_speed_mps=mission.vehicle.max_speed_mps,
        near_field=near_field_for(mission.sensor.min_range_m, base.level.min_range_m),
    )


def blind_rows(sensor: SensorSpec) -> list[tuple[float, float]]:
    """The elevation rows of the policy's range image (perception.encoding: 5 rows over [-30, +30] deg in
    the level frame) that none of `sensor`'s beams reaches with the vehicle level, as (lowest, highest)
    degrees, lowest first; [] when it sees every row. An obstacle only in those rows is not seen: the cells
    read "nothing within range" (docs/companion.md, "Sensors"). The beams are `channels` elevations from
    vertical_min_deg to vertical_max_deg at 360 azimuths (or `columns`, if fewer), turned by the mount."""
    import math

    import numpy as np

    from perception.cloud import SensorMount
    from perception.encoding import EncodingConfig, rows_seen
    from perception.frames import quat_wxyz_to_matrix

    elevations = np.deg2rad(np.linspace(sensor.vertical_min_deg, sensor.vertical_max_deg, sensor.channels))
    azimuths = np.linspace(0.0, 2.0 * math.pi, min(sensor.columns, 360), endpoint=False)
    el, az = np.meshgrid(elevations, azimuths, indexing="ij")
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), -np.sin(el)], axis=-1).reshape(-1, 3)
    mount = SensorMount.from_rpy_deg(sensor.mount.translation_m, sensor.mount.rpy_deg)
    d = d @ quat_wxyz_to_matrix(mount.quaternion_wxyz).T  # sensor FRD to body FRD = level, the vehicle level
    config = EncodingConfig()
    seen = rows_seen(np.arcsin(np.clip(-d[:, 2], -1.0, 1.0)), config)
    lo, hi = math.degrees(config.elevation_min_rad), math.degrees(config.elevation_max_rad)
    h = (hi - lo) / config.n_elevation_bins
    bands: list[tuple[float, float]] = []
    for i in np.flatnonzero(~seen):
        low, high = lo + i * h, lo + (i + 1) * h
        if bands and abs(bands[-1][1] - low) < 1e-9:  # adjacent blind rows make one band
            bands[-1] = (bands[-1][0], high)
        else:
            bands.append((low, high))
    return [(round(float(a), 6), round(float(b), 6)) for a, b in bands]


def blind_rows_text(bands: list[tuple[float, float]]) -> str:
    """`blind_rows` in words: "" when none, else "blind from -30 to -18 deg and from +18 to +30 deg"."""
    if not bands:
        return ""
    return "blind " + " and ".join(f"from {a:+g} to {b:+g} deg" for a, b in bands)


def check_mesh_file(path: Path, max_bytes: int = MAX_MESH_FILE_BYTES) -> tuple[int, int]:
    """Read a mesh with Open3D; return (vertices, triangles). Raises ValueError if it is not a usable mesh:
    not a regular file, larger than max_bytes, a header that announces more than the file holds (checked
    before Open3D reads it: Open3D sizes its arrays from the header), more than MAX_WORLD_TRIANGLES
    triangles, not finite, or triangles that name vertices it does not have.

    Without Open3D (the flight-only install, `pip install '.[flight]'`) only the checks before Open3D are
    made (a regular file, its size, its header); the triangles are not read, and (0, 0) comes back, which
    counts nothing towards MAX_WORLD_TRIANGLES. The flight process never uses the obstacles; the simulator,
    which has Open3D, checks them fully when it loads the mission."""
    name = short_repr(str(path), 160)
    try:
        info = os.stat(path)
    except FileNotFoundError:
        raise ValueError(f"mesh file {name} does not exist") from None
    except (OSError, ValueError) as exc:
        raise ValueError(f"mesh file {name} cannot be read: {getattr(exc, 'strerror', None) or exc}") from None
    if not stat.S_ISREG(info.st_mode):
        raise ValueError(f"mesh file {name} does not exist (as a regular file)")
    if info.st_size > max_bytes:
        raise ValueError(f"mesh file {name} is {info.st_size:,} bytes; at most {max_bytes:,}")
    try:
        with open(path, "rb") as f:
            _check_mesh_header(f, Path(path).suffix.lower(), info.st_size, name)
    except OSError as exc:
        raise ValueError(f"mesh file {name} cannot be read: {exc.strerror or exc}") from None
    try:
        vertices, triangles = _read_mesh(path)
    except ImportError:  # no Open3D: the checks above are all (the docstring)
        return 0, 0
    if len(triangles) == 0 or len(vertices) == 0:
        raise ValueError(f"mesh file {name} is not a readable .obj/.stl/.ply triangle mesh (no triangles in it)")
    if len(triangles) > MAX_WORLD_TRIANGLES:
        raise ValueError(f"mesh file {name} has {len(triangles):,} triangles; at most {MAX_WORLD_TRIANGLES:,}")
    if not np.all(np.isfinite(vertices)):
        raise ValueError(f"mesh file {name} has NaN or infinite vertex coordinates")
    if np.max(np.abs(vertices)) > MAX_COORDINATE_M:
        raise ValueError(f"mesh file {name} has vertex coordinates beyond {MAX_COORDINATE_M:g} m")
    if triangles.min() < 0 or triangles.max() >= len(vertices):
        raise ValueError(f"mesh file {name} has triangles with vertex indices beyond its {len(vertices):,} vertices")
    return len(vertices), len(triangles)


def _read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3), triangles (T, 3) vertex indices) of a mesh file, as Open3D reads it (ImportError
    without Open3D, which is imported here only: it is heavy, and absent from the flight-only install)."""
    import open3d as o3d

    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh = o3d.io.read_triangle_mesh(str(path))
    return np.array(mesh.vertices), np.array(mesh.triangles)  # copies: nothing refers into the mesh


def placed_mesh(obstacle: Mesh, mission: Mission) -> tuple[np.ndarray, np.ndarray]:
    """A mesh obstacle's triangles where the mission puts them at t = 0: (vertices (V, 3), NED metres;
    triangles (T, 3), vertex indices). The file's vertices are scaled, turned from ENU to NED where its
    file_frame says ENU (the triangles' vertex order reversed: the swap mirrors, and the normals stay
    outward), yawed about NED z and moved to the obstacle's centre. The one placement of a mesh: the
    simulator's world (sitl/world.py) and the flight log's scene (flight/log/scene.py) both draw these.
    Reading the file needs Open3D: ImportError without it."""
    vertices, triangles = _read_mesh(mission.mesh_path(obstacle))
    vertices = vertices * obstacle.scale
    if obstacle.file_frame == "ENU":
        vertices = enu_to_ned(vertices)
        triangles = triangles[:, ::-1]  # the ENU -> NED swap mirrors; keep the normals outward
    vertices = vertices @ yaw_matrix_ned(obstacle.yaw_rad).T
    return vertices + np.asarray(obstacle.center, dtype=float), triangles


MAX_PLY_HEADER_BYTES = 64 << 10
_PLY_SIZES = {
    **dict.fromkeys(("char", "uchar", "int8", "uint8"), 1),
    **dict.fromkeys(("short", "ushort", "int16", "uint16"), 2),
    **dict.fromkeys(("int", "uint", "int32", "uint32", "float", "float32"), 4),
    **dict.fromkeys(("double", "float64"), 8),
}
_STL_HEADER_BYTES = 84  # 80 bytes of header, the triangle count (uint32, little-endian)
_STL_TRIANGLE_BYTES = 50  # normal, 3 vertices (12 float32), 2 bytes of attributes


def _check_mesh_header(f, suffix: str, size: int, name: str) -> None:
    """Refuse a mesh file whose header announces more than the file can hold, before Open3D sizes its
    arrays from the header: a PLY's element counts (binary: count x record size; ASCII: at least 2 bytes a
    value), a binary STL's triangle count (exactly (size - 84) / 50, unless it starts "solid": ASCII STL).
    OBJ and ASCII STL have no counts: what Open3D makes of them grows with the file (an OBJ's face lines
    are counted first: more than MAX_WORLD_TRIANGLES is refused before Open3D reads it)."""
    if suffix == ".stl":
        head = f.read(_STL_HEADER_BYTES)
        if len(head) < _STL_HEADER_BYTES:
            raise ValueError(f"mesh file {name} is not a binary STL ({size:,} bytes; the header alone is 84)")
        count = int.from_bytes(head[80:84], "little")
        fits = (size - _STL_HEADER_BYTES) // _STL_TRIANGLE_BYTES
        if count * _STL_TRIANGLE_BYTES + _STL_HEADER_BYTES != size and not head.startswith(b"solid"):
            raise ValueError(  # (text that starts "solid" is ASCII STL: what Open3D makes of it grows with the file)
                f"mesh file {name} is not a readable .obj/.stl/.ply triangle mesh: it says it has {count:,} "
                f"triangles; its {size:,} bytes hold {fits:,} "
                "(binary STL: 84 bytes, then 50 a triangle)"
            )
    elif suffix == ".ply":
        _check_ply_header(f.read(MAX_PLY_HEADER_BYTES), size, name)
    elif suffix == ".obj":  # a face is a triangle at least: count the lines that start with "f" first
        faces, last = 0, b"\n"
        while chunk := f.read(1 << 20):
            faces += (last + chunk).count(b"\nf ") + (last + chunk).count(b"\nf\t")
            last = chunk[-1:]
        if faces > MAX_WORLD_TRIANGLES:
            raise ValueError(f"mesh file {name} has {faces:,} faces; at most {MAX_WORLD_TRIANGLES:,} triangles")


def _check_ply_header(head: bytes, size: int, name: str) -> None:
    def bad(why: str) -> ValueError:
        return ValueError(f"mesh file {name} is not a usable PLY file: {short_repr(why, 120)}")

    end = head.find(b"end_header")
    if end < 0 or head[end:].split(b"\n", 1)[0].strip() != b"end_header" or b"\n" not in head[end:]:
        raise bad(f"no end_header line in its first {MAX_PLY_HEADER_BYTES:,} bytes")
    data_bytes = size - (end + head[end:].index(b"\n") + 1)
    try:
        lines = head[:end].decode("ascii").splitlines()
    except UnicodeDecodeError:
        raise bad("its header is not ASCII text") from None
    if not lines or lines[0].strip() != "ply":
        raise bad("it does not start with a 'ply' line")
    fmt = None
    elements: list[list] = []  # [name, count, bytes of a record at least]
    for line in lines[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format" and len(words) == 3 and fmt is None:
            fmt = words[1]
            if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise bad(f"unknown format {fmt!r}")
        elif words[0] == "element" and len(words) == 3 and words[2].isdigit():
            elements.append([words[1], int(words[2]), 0])
        elif words[0] == "property" and elements and len(words) == 3 and words[1] in _PLY_SIZES:
            elements[-1][2] += 2 if fmt == "ascii" else _PLY_SIZES[words[1]]
        elif (
            words[0] == "property"
            and elements
            and len(words) == 5
            and words[1] == "list"
            and words[2] in _PLY_SIZES
            and words[3] in _PLY_SIZES
        ):  # a list of no items holds its count alone
            elements[-1][2] += 2 if fmt == "ascii" else _PLY_SIZES[words[2]]
        else:
            raise bad(f"header line {line.strip()!r}")
    if fmt is None:
        raise bad("no format line")
    need = sum(count * max(record, 1) for _, count, record in elements)
    if need > data_bytes:
        counts = ", ".join(
            f"{count:,} {element if element.isidentifier() and len(element) <= 20 else short_repr(element, 20)}"
            for element, count, _ in elements[:4]
        )
        raise ValueError(
            f"mesh file {name} says it has {counts}, which take at least {need:,} bytes "
            f"({'2 a value as text' if fmt == 'ascii' else 'the record sizes of its header'}); "
            f"it has {max(data_bytes, 0):,} after its header"
        )


def _check_mesh_files(mission: Mission, source: str, lines: dict[tuple, int]) -> None:
    problems = []
    total_bytes = 0
    triangles = sum(_TRIANGLES.get(o.kind, 0) for o in mission.obstacles)
    for i, obstacle in enumerate(mission.obstacles):
        if isinstance(obstacle, Mesh):
            loc = ("obstacles", i, "file")
            path = mission.mesh_path(obstacle)
            try:
                total_bytes += os.stat(path).st_size
            except (OSError, ValueError):
                pass  # check_mesh_file says why
            if total_bytes > MAX_MESH_FILES_BYTES:
                problems.append(
                    Problem(
                        _dotted(loc),
                        f"the mesh files are more than {MAX_MESH_FILES_BYTES:,} bytes together",
                        lines.get(loc),
                    )
                )
                break
            try:
                triangles += check_mesh_file(path)[1]
            except ValueError as exc:
                problems.append(Problem(_dotted(loc), str(exc), lines.get(loc)))
                continue
            if triangles > MAX_WORLD_TRIANGLES:
                problems.append(
                    Problem(
                        _dotted(loc),
                        f"with this mesh the world has {triangles:,} triangles; at most {MAX_WORLD_TRIANGLES:,}",
                        lines.get(loc),
                    )
                )
                break
    if problems:
        raise MissionError(source, problems)


def _parse_yaml(text: str, source: str) -> tuple[Any, dict[tuple, int]]:
    """Parse YAML under flight/safe_yaml.py's caps; return the data and the 1-based line of every key and
    list item, by path. The caps are counted while the node tree is composed, before any data is built."""
    try:
        node = safe_yaml.compose(text)
        if node is None:
            raise MissionError(source, [Problem("", "the mission file is empty")])
        data = safe_yaml.construct(node)
    except SafeYamlError as exc:
        raise MissionError(source, [Problem("", exc.message, exc.line, exc.column)]) from None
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
    ("sensor", "mount"): MountSpec,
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
        close = difflib.get_close_matches(str(loc[-1])[:100], allowed, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        expected = f"; expected one of: {', '.join(allowed)}" if allowed else ""
        return f"unknown key {short_repr(loc[-1])}{hint}{expected}"
    if kind == "missing":
        return "required but missing"
    if kind == "finite_number":
        return f"expected a finite number, got {short_repr(got)}"
    if kind in ("int_type", "int_parsing", "int_from_float"):
        return f"expected a whole number, got {_kind(got)} {short_repr(got)}"
    if kind in ("float_type", "float_parsing"):
        return f"expected a number, got {_kind(got)} {short_repr(got)}"
    if kind in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
        bound = {"greater_than": "> ", "greater_than_equal": ">= ", "less_than": "< ", "less_than_equal": "<= "}[kind]
        limit = next(iter(err["ctx"].values()))
        return f"expected a number {bound}{limit:g}, got {short_repr(got)}"
    if kind in ("too_short", "too_long"):
        ctx = err["ctx"]
        if loc and loc[-1] == "points" and kind == "too_short":
            return f"expected at least 2 reference points, got {ctx['actual_length']}"
        if ctx.get("min_length") == 3 or ctx.get("max_length") == 3:
            return f"expected 3 numbers [x, y, z], got {ctx['actual_length']}"
        return err["msg"]
    if kind == "string_too_long":
        return f"expected at most {err['ctx']['max_length']:,} characters, got {len(got):,}"
    if kind == "literal_error":
        return f"expected {err['ctx']['expected']}, got {short_repr(got)}"
    if kind == "union_tag_invalid":
        return f"unknown obstacle kind {short_repr(err['ctx']['tag'])}; expected one of: {', '.join(_OBSTACLE_MODELS)}"
    if kind == "union_tag_not_found":
        return f"an obstacle needs a 'kind': one of {', '.join(_OBSTACLE_MODELS)}"
    if kind == "string_pattern_mismatch":
        return f"expected letters, digits, '_' and '-' only, got {short_repr(got)}"
    if kind in ("list_type", "dict_type", "model_type", "model_attributes_type", "string_type"):
        want = {"list_type": "a list", "string_type": "a string"}.get(kind, "a mapping of keys")
        return f"expected {want}, got {_kind(got)} {short_repr(got)}"
    if kind == "value_error":
        return str(err["ctx"]["error"])
    return f"{err['msg']} (got {short_repr(got)})"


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
