"""Evaluate a policy file (ONNX, through policies.runtime as flight loads it) on held-out training episodes.

    python -m policies.training.evaluate policies/models/trt.onnx --kind trt --stage 1 --episodes 50 --seed 20000

Held-out: the episodes are drawn from `--seed`, a seed range training never uses (training seeds its
environments from td3.seed and td3.seed + 7919 * step; evaluation during training uses td3.eval_seed).
Prints one JSON object: the summary of policies.training.envs.evaluate (mean |e(t)|, following share, success...),
plus the environment configuration used. Exit status 2 on a bad file.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

import numpy as np

from flight.exit_codes import EXIT_BAD_INPUT, EXIT_OK
from policies.observations import KINDS, ObservationConfig
from policies.runtime import PolicyLoadError, PolicyModel
from policies.training.envs import EnvConfig, evaluate


def evaluate_file(
    path: str, kind: str, stage: int, episodes: int, seed: int, vehicle: str = "simple", num_envs: int = 4
) -> dict:
    """Summary of `episodes` held-out episodes of curriculum stage `stage` flown by the policy file on
    the `vehicle` model (simple | jsbsim)."""
    model = PolicyModel.load(path, kind, ObservationConfig())
    env_cfg = EnvConfig(kind=kind, num_envs=num_envs, stage=stage, vehicle=vehicle)

    def act(obs: np.ndarray) -> np.ndarray:
        return np.stack([model.act(o) for o in obs])

    summary, per_episode = evaluate(act, env_cfg, episodes, seed, stage)
    return {
        "policy": str(path),
        "kind": kind,
        "stage": stage,
        "seed": seed,
        "vehicle": vehicle,
        **summary,
        "env": json.loads(json.dumps(dataclasses.asdict(env_cfg), default=str)),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m policies.training.evaluate", description=__doc__.splitlines()[0])
    p.add_argument("policy", help="ONNX policy file")
    p.add_argument("--kind", choices=KINDS, required=True, help="which policy the file is")
    p.add_argument("--stage", type=int, default=1, help="curriculum stage of the episodes (default %(default)s)")
    p.add_argument("--episodes", type=int, default=50, help="held-out episodes (default %(default)s)")
    p.add_argument("--seed", type=int, default=20_000, help="the episodes' first seed (default %(default)s)")
    p.add_argument(
        "--vehicle", choices=("simple", "jsbsim"), default="simple", help="vehicle model (default %(default)s)"
    )
    args = p.parse_args(argv)
    try:
        result = evaluate_file(args.policy, args.kind, args.stage, args.episodes, args.seed, args.vehicle)
    except PolicyLoadError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(json.dumps(result, indent=2))
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
