"""A training configuration: the YAML file of `dualtrack train` (policies/configs/KIND.yaml), read with its
keys and types checked, and overrides (a sweep's grid points) applied by dotted key.

Two sections, `td3:` (policies.training.td3.TD3Config) and `env:` (policies.training.envs.EnvConfig, with
`reward:` and `observation:` inside); a key that is not a field of those dataclasses, or a value of the wrong
type, is a ConfigError naming the file and the key. The file is read as every input file is
(flight.safe_yaml: bounded size, depth and aliases; no tags, no duplicate keys). Light to import: torch
loads only when a configuration is built.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path


class ConfigError(ValueError):
    """A training configuration that cannot be used; the message names the file and the key."""


def load_train_config(path: str | Path, kind: str, overrides: dict | None = None):
    """(TD3Config, EnvConfig) from a YAML file, with `overrides` ({"td3.key" or "env.reward.key": value})
    applied first; ConfigError naming the file and key on any problem."""
    return build_train_config(read_train_data(path), kind, str(path), overrides)


def read_train_data(path: str | Path) -> dict:
    """A training configuration file's mapping, read and parsed; ConfigError on a file that is not one."""
    data = read_yaml(path, ConfigError, "training configuration") or {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping with td3: and env:")
    return data


def read_yaml(path: str | Path, error: type[Exception], what: str):
    """A YAML file written by people (a configuration, a sweep's grid), read with the bounds of every input
    file (flight.safe_yaml: size, depth, aliases, tags, duplicate keys); `error` with the file and one
    bounded line when it is refused."""
    from flight.safe_yaml import SafeYamlError, bounded_path, load_file

    try:
        return load_file(path, what=what)
    except SafeYamlError as exc:
        raise error(f"{bounded_path(path)}: {exc}") from None


def build_train_config(data: dict, kind: str, where: str, overrides: dict | None = None):
    """(TD3Config, EnvConfig) from a configuration mapping (see read_train_data), overrides applied."""
    from policies.training.envs import EnvConfig
    from policies.training.td3 import TD3Config

    data = _with_overrides(data, overrides or {}, where)
    unknown = set(data) - {"td3", "env"}
    if unknown:
        raise ConfigError(f"{where}: unknown section(s) {sorted(unknown)}; expected td3, env")
    td3 = _build(TD3Config, data.get("td3") or {}, f"{where}: td3")
    env_data = dict(data.get("env") or {})
    if env_data.get("kind", kind) != kind:
        raise ConfigError(f"{where}: env.kind is {env_data['kind']!r} but the command trains {kind!r}")
    env_data["kind"] = kind
    env = _build(EnvConfig, env_data, f"{where}: env")
    return td3, env


def _with_overrides(data: dict, overrides: dict, where: str) -> dict:
    """A deep copy of data with each dotted key of overrides set (its sections created when absent)."""
    import copy

    out = copy.deepcopy(data)
    for dotted, value in overrides.items():
        parts = str(dotted).split(".")
        if len(parts) < 2 or parts[0] not in ("td3", "env") or not all(parts):
            raise ConfigError(f"{where}: override {dotted!r}: expected td3.KEY or env.KEY (env.reward.KEY, ...)")
        node = out
        for part in parts[:-1]:
            child = node.get(part)
            if child is None:
                child = node[part] = {}
            if not isinstance(child, dict):
                raise ConfigError(f"{where}: override {dotted!r}: {part} is not a section")
            node = child
        node[parts[-1]] = value
    return out


def _build(cls, data, where: str):
    """A frozen dataclass `cls` from a mapping, checking keys and types (nested dataclasses recurse)."""
    from perception.encoding import EncodingConfig
    from policies.observations import ObservationConfig
    from policies.training.envs import RewardConfig

    nested = {"reward": RewardConfig, "observation": ObservationConfig, "encoding": EncodingConfig}
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for key, value in data.items():
        if key not in fields:
            raise ConfigError(f"{where}.{key}: unknown key; expected one of: {', '.join(fields)}")
        if key in nested:
            kwargs[key] = _build(nested[key], value, f"{where}.{key}")
        else:
            kwargs[key] = _coerce(value, hints[key], f"{where}.{key}")
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from exc


def _coerce(value, hint, where: str):
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        return _coerce(value, next(a for a in args if a is not type(None)), where)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        args = typing.get_args(hint)
        item = args[0] if args else float
        if len(args) > 1 and args[1] is not Ellipsis and len(value) != len(args):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_coerce(v, item, where) for v in value)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    return value
