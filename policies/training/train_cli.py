"""`dualtrack train trt|cva|single`: reproduce a shipped policy from its YAML configuration.

    dualtrack train trt [--config FILE] [--steps N] [--seed S] [--out DIR] [--resume]
    dualtrack train trt --seeds 0,1,2 [--grid FILE] [--jobs N | --ray ADDRESS] ...   (a sweep: sweep.py)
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
from pathlib import Path

from flight.exit_codes import EXIT_BAD_INPUT, EXIT_OK
from policies.training.config import ConfigError, load_train_config

# Light imports only: `dualtrack --help` must not wait for torch, Open3D or the simulator.
KINDS = ("trt", "cva", "single")  # policies.observations.KINDS

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"


def add_train_parser(subparsers) -> argparse.ArgumentParser:
    """Add the `train` command to an argparse subparsers object; its func is `run_train`."""
    p = subparsers.add_parser("train", help="train a policy (TD3) from its YAML configuration")
    p.add_argument("kind", choices=KINDS, help="which policy: trt (tracker), cva (avoider) or single")
    p.add_argument("--config", help="YAML configuration (default policies/configs/KIND.yaml)")
    p.add_argument("--steps", type=int, help="environment transitions in all (overrides td3.total_timesteps)")
    p.add_argument("--seed", type=int, help="seed (overrides td3.seed)")
    p.add_argument(
        "--seeds", metavar="LIST", help="a sweep: train these seeds side by side, e.g. 0,1,2 (training/sweep.py)"
    )
    p.add_argument("--grid", metavar="FILE", help="a sweep over every combination of a grid file's values")
    p.add_argument(
        "--jobs", type=int, metavar="N", help="a sweep's local worker processes (default one per core, one per run)"
    )
    p.add_argument(
        "--ray",
        metavar="ADDRESS",
        help="a sweep's runs as Ray tasks: local, auto or the head's HOST:PORT (the [cluster] extra; docs/cluster.md)",
    )
    p.add_argument("--out", help="output folder (default runs/train/KIND)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_train)
    return p


def run_train(args: argparse.Namespace) -> int:
    """Run `train` from parsed arguments; 0 when done, 2 on a bad configuration or option."""
    from policies.training.td3 import train

    config_path = Path(args.config) if args.config else CONFIG_DIR / f"{args.kind}.yaml"
    sweep = getattr(args, "seeds", None) is not None or getattr(args, "grid", None) is not None
    if sweep:
        if args.seed is not None:
            print("error: --seed names one run; a sweep takes --seeds", file=sys.stderr)
            return EXIT_BAD_INPUT
        from policies.training.sweep import sweep_command

        return sweep_command(args, config_path)
    if getattr(args, "jobs", None) is not None or getattr(args, "ray", None) is not None:
        print("error: --jobs and --ray spread a sweep: give --seeds or --grid", file=sys.stderr)
        return EXIT_BAD_INPUT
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
