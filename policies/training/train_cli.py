"""`dualtrack train trt|cva|single`: reproduce a shipped policy from its YAML configuration.

    dualtrack train trt [--config FILE] [--steps N] [--seed S] [--out DIR] [--resume]
    python -m policies.training.train_cli trt ...            (the same, without the dualtrack entry point)

The configuration (default policies/configs/KIND.yaml) has two sections, `td3:` (policies.training.td3.TD3Config)
and `env:` (policies.training.envs.EnvConfig, with `reward:` and `observation:` inside); keys that are not fields
of those dataclasses, or values of the wrong type, are refused with exit status 2 before anything runs.
--steps and --seed override td3.total_timesteps and td3.seed. Output in DIR (default runs/train/KIND):
checkpoint.pt, episodes.csv, eval.csv, progress.json, curves.png, config.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import types
import typing
from pathlib import Path

import yaml

from flight.exit_codes import EXIT_BAD_INPUT, EXIT_OK

# Light imports only: `dualtrack --help` must not wait for torch, Open3D or the simulator.
KINDS = ("trt", "cva", "single")  # policies.observations.KINDS

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"


class ConfigError(ValueError):
    """A training configuration that cannot be used; the message names the file and the key."""


def add_train_parser(subparsers) -> argparse.ArgumentParser:
    """Add the `train` command to an argparse subparsers object; its func is `run_train`."""
    p = subparsers.add_parser("train", help="train a policy (TD3) from its YAML configuration")
    p.add_argument("kind", choices=KINDS, help="which policy: trt (tracker), cva (avoider) or single")
    p.add_argument("--config", help="YAML configuration (default policies/configs/KIND.yaml)")
    p.add_argument("--steps", type=int, help="environment transitions in all (overrides td3.total_timesteps)")
    p.add_argument("--seed", type=int, help="seed (overrides td3.seed)")
    p.add_argument("--out", help="output folder (default runs/train/KIND)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_train)
    return p


def load_train_config(path: str | Path, kind: str):
    """(TD3Config, EnvConfig) from a YAML file; ConfigError naming the file and key on any problem."""
    from policies.training.envs import EnvConfig
    from policies.training.td3 import TD3Config

    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror})") from exc
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({exc})") from exc
    data = data or {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping with td3: and env:")
    unknown = set(data) - {"td3", "env"}
    if unknown:
        raise ConfigError(f"{path}: unknown section(s) {sorted(unknown)}; expected td3, env")
    td3 = _build(TD3Config, data.get("td3") or {}, f"{path}: td3")
    env_data = dict(data.get("env") or {})
    if env_data.get("kind", kind) != kind:
        raise ConfigError(f"{path}: env.kind is {env_data['kind']!r} but the command trains {kind!r}")
    env_data["kind"] = kind
    env = _build(EnvConfig, env_data, f"{path}: env")
    return td3, env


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


def run_train(args: argparse.Namespace) -> int:
    """Run `train` from parsed arguments; 0 when done, 2 on a bad configuration or option."""
    from policies.training.td3 import train

    config_path = Path(args.config) if args.config else CONFIG_DIR / f"{args.kind}.yaml"
    try:
        td3, env = load_train_config(config_path, args.kind)
        if args.steps is not None:
            if args.steps <= 0:
                raise ConfigError(f"--steps must be positive, got {args.steps}")
            td3 = dataclasses.replace(td3, total_timesteps=args.steps)
        if args.seed is not None:
            td3 = dataclasses.replace(td3, seed=args.seed)
    except ConfigError as exc:
        print(f"error: invalid training configuration\n{exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    out = Path(args.out) if args.out else Path("runs/train") / args.kind
    if args.resume and not (out / "checkpoint.pt").exists():
        print(f"error: --resume: no checkpoint in {out}", file=sys.stderr)
        return EXIT_BAD_INPUT
    init_checkpoint = None
    if td3.init_from is not None and not args.resume:
        try:
            from policies.training.td3 import check_init_from

            init_checkpoint = check_init_from(td3.init_from, env)
        except (FileNotFoundError, ValueError) as exc:
            print(f"error: invalid training configuration\n{config_path}: td3.init_from: {exc}", file=sys.stderr)
            return EXIT_BAD_INPUT
    progress = not getattr(args, "no_progress", False)
    summary = train(td3, env, out, resume=args.resume, progress=progress, init_checkpoint=init_checkpoint)
    print(f"done: {summary['step']} transitions in {summary['wall_s']:.0f} s; checkpoint {out / 'checkpoint.pt'}")
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m policies.training.train_cli")
    sub = parser.add_subparsers(dest="command", required=True)
    add_train_parser(sub)
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in KINDS:  # `python -m policies.training.train_cli trt ...` without the word "train"
        argv = ["train", *argv]
    args = parser.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
