"""The LiDAR a mission flies with: named presets of real sensors, and the `--sensor` option's text.

A mission's `sensor:` section (flight/mission.py, docs/missions.md) describes the scan: `channels` beams
evenly spaced from `vertical_min_deg` to `vertical_max_deg` (both included), `columns` azimuths evenly
spaced over 360 deg, returns between `min_range_m` and `max_range_m`, `rate_hz` scans a second, and where
it sits on the body (`mount`). A `preset` fills every key the section does not give itself.

The presets are the manufacturers' nominal figures (datasheets, 2024-2026), simulated as a grid of
instantaneous rays. The Livox Mid-360 scans a non-repeating rosette, not a grid: its preset is a grid of
the same field of view and about the same points a frame (200,000 points/s at 10 Hz). Ranges are the
figures for dark (10 %) targets where the datasheet gives one. The simulated returns are exact (add
`range_noise_m` and `dropout` to taste).

What the policy sees is defined over angles, not rays (perception/encoding.py: 36 azimuth x 5 elevation
cells over [-30, +30] deg in the level frame), so every preset feeds it; where a preset does not cover
that span, those cells read "nothing within range" (docs/companion.md, "Sensors").

Pure data and parsing: no I/O.
"""

from __future__ import annotations

# The paper's sensor is the default (a mission with no `sensor:` section): 60 beams at the centres of the
# 1 deg bins of [-30, +30] deg, 360 columns, 0.12-4 m, 10 Hz.
PAPER = {
    "channels": 60,
    "vertical_min_deg": -29.5,
    "vertical_max_deg": 29.5,
    "columns": 360,
    "min_range_m": 0.12,
    "max_range_m": 4.0,
    "rate_hz": 10.0,
}


def _ouster(channels: int, half_fov_deg: float, min_range_m: float, max_range_m: float) -> dict:
    # Ouster's 1024 x 10 mode (its default); 512 x 20 and 2048 x 10 are the others.
    return {
        "channels": channels,
        "vertical_min_deg": -half_fov_deg,
        "vertical_max_deg": half_fov_deg,
        "columns": 1024,
        "min_range_m": min_range_m,
        "max_range_m": max_range_m,
        "rate_hz": 10.0,
    }


PRESETS: dict[str, dict] = {
    "paper": PAPER,
    "ouster-os0-32": _ouster(32, 45.0, 0.3, 35.0),
    "ouster-os0-64": _ouster(64, 45.0, 0.3, 35.0),
    "ouster-os0-128": _ouster(128, 45.0, 0.3, 35.0),
    "ouster-os1-64": _ouster(64, 22.5, 0.5, 90.0),
    "livox-mid360": {
        "channels": 60,
        "vertical_min_deg": -7.0,
        "vertical_max_deg": 52.0,
        "columns": 360,
        "min_range_m": 0.1,
        "max_range_m": 40.0,
        "rate_hz": 10.0,
    },
    "velodyne-vlp16": {
        "channels": 16,
        "vertical_min_deg": -15.0,
        "vertical_max_deg": 15.0,
        "columns": 1800,  # 0.2 deg at 10 Hz
        "min_range_m": 0.5,
        "max_range_m": 100.0,
        "rate_hz": 10.0,
    },
}

INT_KEYS = ("channels", "columns")
VECTOR_KEYS = {"mount_translation_m": ("mount", "translation_m"), "mount_rpy_deg": ("mount", "rpy_deg")}
MAX_SPEC_CHARS = 1_000


def with_preset(data: dict) -> dict:
    """A `sensor:` section with its preset's values filled in under the keys it does not give."""
    preset = data.get("preset")
    if isinstance(preset, str) and preset in PRESETS:
        return {**PRESETS[preset], **data}
    return data


def parse_sensor_option(text: str) -> dict:
    """`--sensor`'s text as `sensor:` keys: `PRESET`, `key=value,...` or `PRESET,key=value,...`, where a key
    is one of the section's numbers (channels=64, max_range_m=20, ...) or mount_translation_m=X:Y:Z,
    mount_rpy_deg=R:P:Y. ValueError, one line, for text that is not of that form (the values themselves
    are checked with the mission)."""
    if len(text) > MAX_SPEC_CHARS:
        raise ValueError(f"longer than {MAX_SPEC_CHARS} characters")
    out: dict = {}
    for i, part in enumerate(p.strip() for p in text.split(",")):
        if not part:
            raise ValueError(f"an empty item in {text!r}")
        if "=" not in part:
            if i != 0:
                raise ValueError(f"{part!r} is not key=value (a preset comes first)")
            out["preset"] = part
            continue
        key, value = (s.strip() for s in part.split("=", 1))
        if key in out or (key in VECTOR_KEYS and VECTOR_KEYS[key][1] in out.get("mount", {})):
            raise ValueError(f"{key!r} given twice")
        try:
            if key in VECTOR_KEYS:
                numbers = [float(v) for v in value.split(":")]
                out.setdefault("mount", {})[VECTOR_KEYS[key][1]] = numbers
            elif key == "preset":
                out[key] = value
            elif key in INT_KEYS:
                out[key] = int(value)
            else:
                out[key] = float(value)
        except ValueError:
            raise ValueError(f"{key}={value!r} is not a number") from None
    return out


def merged_sensor(section: dict, option: dict) -> dict:
    """The `sensor:` section that `--sensor` makes of a mission's: a preset in the option replaces the
    section's scan (keeping its range noise, dropout and mount: where the sensor is bolted on); without
    one, the option's keys replace the section's."""
    if "preset" in option:
        kept = {k: section[k] for k in ("range_noise_m", "dropout", "mount") if k in section}
        return {**kept, **option}
    merged = {**section, **option}
    if "mount" in option and "mount" in section:
        merged["mount"] = {**section["mount"], **option["mount"]}
    return merged


ALWAYS_WRITTEN = ("rate_hz", "range_noise_m", "dropout")  # the section as the shipped mission files write it
DEFAULT_MOUNT = {"translation_m": [0.0, 0.0, 0.0], "rpy_deg": [0.0, 0.0, 0.0]}


def sensor_section(values: dict) -> dict:
    """The shortest `sensor:` section that reads back as `values` (a SensorSpec's model_dump()): its rate,
    noise and dropout, its preset if it has one, and the keys that differ from the preset's (or from the
    paper's sensor), the mount only if it is not the default."""
    preset = values.get("preset")
    baseline = PRESETS.get(preset, PAPER) if preset else PAPER
    out = {k: values[k] for k in ALWAYS_WRITTEN}
    if preset:
        out = {"preset": preset, **out}
    out.update({k: values[k] for k in baseline if k not in out and values[k] != baseline[k]})
    if values.get("mount", DEFAULT_MOUNT) != DEFAULT_MOUNT:
        out["mount"] = values["mount"]
    return out
