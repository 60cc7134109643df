"""Export a trained actor to one ONNX file with the metadata the runtime checks (DESIGN.md, "Policy files").

The file holds the graph and its weights (`external_data=False`), input "obs" (1, obs_dim) float32 and
output "action" (1, 3) float32 in [-1, 1]. `metadata_props` (all strings):

    dualtrack.kind              trt | cva | single
    dualtrack.obs_layout        ObservationConfig.layout_name(kind), e.g. trt-e6-v-c
    dualtrack.obs_version       ObservationConfig.version
    dualtrack.obs_dim           e.g. 21
    dualtrack.act_dim           3
    dualtrack.action_scale_mps  the velocity change of a unit action per step, e.g. 0.08
    dualtrack.train_config      JSON: the training configuration (TD3 and environment)
    dualtrack.git_commit        `git rev-parse HEAD` at export time ("unknown" outside a git checkout)
    dualtrack.git_dirty         "true" when the working tree had uncommitted changes at export time

Training-side code (torch, git): the flight process never imports it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import onnx
import torch

from flight.exit_codes import EXIT_BAD_INPUT, EXIT_OK
from policies.observations import ACT_DIM, KINDS, ObservationConfig
from policies.training.provenance import git_commit

META_PREFIX = "dualtrack."
META_KEYS = (
    "kind",
    "obs_layout",
    "obs_version",
    "obs_dim",
    "act_dim",
    "action_scale_mps",
    "train_config",
    "git_commit",
    "git_dirty",
)


def policy_metadata(kind: str, config: ObservationConfig, train_config: dict) -> dict[str, str]:
    """The metadata_props of a policy file (keys without the prefix), as strings."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")
    commit, dirty = git_commit()
    return {
        "kind": kind,
        "obs_layout": config.layout_name(kind),
        "obs_version": config.version,
        "obs_dim": str(config.obs_dim(kind)),
        "act_dim": str(ACT_DIM),
        "action_scale_mps": repr(float(config.action_scale_mps)),
        "train_config": json.dumps(train_config, sort_keys=True, default=str),
        "git_commit": commit,
        "git_dirty": "true" if dirty else "false",
    }


def export_actor(
    actor: torch.nn.Module, path: str | Path, kind: str, config: ObservationConfig, train_config: dict
) -> Path:
    """Write `actor` (obs (B, obs_dim) -> action (B, 3)) to one ONNX file at path, with its metadata."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    obs_dim = config.obs_dim(kind)
    actor = actor.eval()
    dummy = torch.zeros(1, obs_dim, dtype=torch.float32)
    with torch.no_grad():
        if tuple(actor(dummy).shape) != (1, ACT_DIM):
            raise ValueError(f"the actor must map (1, {obs_dim}) to (1, {ACT_DIM})")
        torch.onnx.export(
            actor,
            (dummy,),
            str(path),
            input_names=["obs"],
            output_names=["action"],
            external_data=False,
            dynamo=True,
            verbose=False,
        )
    model = onnx.load(str(path))
    del model.metadata_props[:]
    for key, value in policy_metadata(kind, config, train_config).items():
        entry = model.metadata_props.add()
        entry.key, entry.value = META_PREFIX + key, value
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def export_checkpoint(checkpoint: str | Path, path: str | Path) -> Path:
    """Export the actor of a TD3 checkpoint (policies/training/td3.py) with the configuration it was trained on."""
    from policies.training.td3 import _obs_config_from_meta, load_actor

    actor, meta = load_actor(checkpoint)
    config = _obs_config_from_meta(meta)
    return export_actor(
        actor, path, meta["kind"], config, {"td3": meta["td3"], "env": meta["env"], "code": meta.get("code", [])}
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="export a TD3 checkpoint's actor to ONNX")
    parser.add_argument("checkpoint", help="a training checkpoint (checkpoint.pt or best.pt)")
    parser.add_argument("out", help="the ONNX file to write")
    args = parser.parse_args(argv)
    if not Path(args.checkpoint).exists():
        print(f"error: no checkpoint {args.checkpoint}", file=sys.stderr)
        return EXIT_BAD_INPUT
    out = export_checkpoint(args.checkpoint, args.out)
    print(f"wrote {out}")
    return EXIT_OK


if __name__ == "__main__":
    np.set_printoptions(precision=4)
    sys.exit(main())
