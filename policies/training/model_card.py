"""Write a shipped policy's model card from its training run and its evaluations:

    python -m policies.training.model_card --onnx policies/models/cva.onnx --run runs/train/cva \
        [--worlds runs/eval/worlds.json] [--status "..."] [--config policies/configs/cva.yaml]

The card (`<onnx stem>.md` beside the file) gives what DESIGN.md and the issue ask of one: the layout
and network (from the file's own metadata, so the card cannot disagree with the file), the training
(transitions, wall time, throughput, machine, curriculum, randomisation, the configuration file), the
learning curves (copied beside the card as `<stem>_curves.png`), the held-out evaluations recorded
during training (`eval.csv`), and, with --worlds, the agent's results on generated worlds
(`python -m sitl.harness.evaluate_worlds --json`). The status paragraph says, in words, what the file is
good for; it is the one part written by hand.
"""

from __future__ import annotations

import argparse
import csv
import json
import platform
import shutil
import sys
from pathlib import Path

import onnx

from flight.exit_codes import EXIT_BAD_INPUT, EXIT_OK
from policies.training.export import META_PREFIX

NAMES = {"trt": "pi_trt, the trajectory tracker", "cva": "pi_cva, the collision avoider", "single": "the single agent"}


def _meta(path: Path) -> dict[str, str]:
    model = onnx.load(str(path))
    return {p.key[len(META_PREFIX) :]: p.value for p in model.metadata_props if p.key.startswith(META_PREFIX)}


def _read_csv(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with path.open() as f:
        return list(csv.DictReader(f))


def cpu_model() -> str:
    """This machine's CPU model, from /proc/cpuinfo (platform.processor(), or "unknown CPU", elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def randomisation(env: dict) -> str:
    """The episode randomisation of a training configuration (EnvConfig's fields), in words."""
    parts = [
        f"time constant {env.get('time_constant_s')} s",
        f"command delay {env.get('command_delay_steps')} periods",
        f"acceleration limit {env.get('accel_limit_mps2')} m/s²",
        f"wind {env.get('wind_mps')} m/s in {env.get('wind_probability', 0):.0%} of episodes "
        f"(gusts in {env.get('turbulence_probability', 0):.0%} of those)",
        f"range noise {env.get('range_noise_m')} m, dropout {env.get('dropout')}",
    ]
    if env.get("kind") != "trt":
        parts += [
            f"sectors lost {env.get('sector_loss')} in {env.get('sector_loss_probability', 0):.0%} of episodes",
            f"a crossing obstacle at {env.get('moving_speed_mps')} m/s in {env.get('moving_probability', 0):.0%} "
            "of worlds from stage 2",
            f"3D structures in {env.get('structure_share', 0):.0%} of the last stage's worlds",
            f"heuristic `{env.get('heuristic_form', 'azimuth')}`",
        ]
    return "; ".join(parts)


def code_line(code: list[dict], meta: dict) -> str:
    """The commits that trained the model (at the start and at each resume) and exported it, each marked
    when its tree had uncommitted changes."""

    def one(commit: str, dirty) -> str:
        return f"`{str(commit)[:7]}`" + (" (with uncommitted changes)" if dirty in (True, "true") else "")

    trained = ", ".join(
        f"{one(c.get('git_commit', '?'), c.get('git_dirty'))} from step {c.get('step', 0):,}" for c in code
    )
    return (
        f"trained at {trained or 'an unrecorded commit'}; exported at "
        f"{one(meta.get('git_commit', '?'), meta.get('git_dirty'))}"
    )


def card(onnx_path: Path, run: Path, worlds: Path | None, status: str, config_file: str) -> str:
    meta = _meta(onnx_path)
    train = json.loads(meta.get("train_config", "{}"))
    td3, env = train.get("td3", {}), train.get("env", {})
    progress = json.loads((run / "progress.json").read_text())
    kind = meta.get("kind", "?")
    size_kb = onnx_path.stat().st_size / 1024
    hidden = td3.get("hidden_sizes", [])
    obs_dim = meta.get("obs_dim", "?")
    wall_min = progress["wall_s"] / 60.0
    lines = [
        f"# {NAMES.get(kind, kind)} (`{onnx_path.name}`): model card",
        "",
        status.strip(),
        "",
        "| field | value |",
        "| --- | --- |",
        f"| kind | `{kind}` |",
        f"| observation | `{meta.get('obs_layout', '?')}`, version `{meta.get('obs_version', '?')}`, {obs_dim} inputs "
        "(see `docs/decision-core.md`) |",
        "| action | 3 outputs in [-1, 1], each a change of the velocity command scaled by "
        f"{meta.get('action_scale_mps', '?')} m/s per 0.04 s step |",
        f"| network | MLP {obs_dim} → {' → '.join(str(h) for h in hidden)} → 3, ReLU, tanh output; "
        f"{size_kb:.0f} KB ONNX, onnxruntime with one thread |",
        f"| algorithm | TD3 (`policies/training/td3.py`), configuration `{config_file}`, seed {td3.get('seed', '?')}, "
        f"gamma {td3.get('gamma', '?')}, {td3.get('updates_per_transition', '?')} updates per transition, "
        f"exploration noise {td3.get('exploration_noise', '?')} |",
        f"| training | {progress['step']:,} transitions ({progress['updates']:,} updates, "
        f"{progress.get('episodes', 0):,} episodes; {td3.get('demo_transitions', 0):,} demonstration transitions "
        f"before) in {wall_min:.0f} min of wall time, {progress['step'] / max(progress['wall_s'], 1e-9):.0f} "
        f"transitions/s, collector `{td3.get('collector', 'inline')}`, on {cpu_model()} ({platform.machine()} "
        "Linux, 2 cores) |",
        f"| curriculum | stages begin at {td3.get('stage_starts', [])} transitions (`policies/training/envs.py`) |",
        f"| randomisation | {randomisation(env)} |",
        f"| reward | `{json.dumps(env.get('reward', {}))}` |",
        f"| code | {code_line(train.get('code', []), meta)} |",
        f"| reproduce | `dualtrack train {kind} --config {config_file} --seed {td3.get('seed', '?')}` at the "
        "training commit (a run never resumed is bit-identical on the same machine and library versions: "
        "tests/test_policies.py) |",
        f"| curves | `{onnx_path.stem}_curves.png` |",
        "",
        "## Evaluation: held-out episodes during training",
        "Episodes of the training curriculum from a seed range training never uses (`td3.eval_seed`), the",
        f"deterministic actor, every {td3.get('eval_every', 20000):,} transitions (the last five):",
        "",
        "| transitions | stage | episodes | success | collided | final goal error m | mean \\|e\\| m |",
        "| ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for row in _read_csv(run / "eval.csv")[-5:]:
        lines.append(
            f"| {int(row['step']):,} | {row['stage']} | {row['episodes']} | {float(row['success']):.0%} "
            f"| {float(row['collided']):.0%} | {float(row['final_goal_error_m']):.2f} "
            f"| {float(row['mean_error_m']):.2f} |"
        )
    if worlds is not None:
        data = json.loads(worlds.read_text())
        args = data.get("args", {})
        lines += [
            "",
            "## Evaluation: generated worlds",
            f"`python -m sitl.harness.evaluate_worlds --worlds {args.get('worlds')} --agents {args.get('agents')}"
            f" --first-seed {args.get('first_seed')} --switch {args.get('switch')}"
            f" --lookahead-w {args.get('lookahead_w')}` on the `{args.get('fdm')}` model:",
            "",
        ]
        from sitl.harness.evaluate_worlds import table

        lines.append(table(data["summaries"]))
    lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--onnx", required=True, help="the exported policy the card describes")
    parser.add_argument("--run", required=True, help="the training run's folder (progress.json, eval.csv, curves.png)")
    parser.add_argument("--worlds", default=None, help="evaluate_worlds JSON of an agent with this policy")
    parser.add_argument("--status", default="", help="what the file is good for, in words")
    parser.add_argument("--config", default=None, help="the configuration file that reproduces it")
    args = parser.parse_args(argv)
    onnx_path, run = Path(args.onnx), Path(args.run)
    if not onnx_path.exists() or not (run / "progress.json").exists():
        print(f"error: need {onnx_path} and {run / 'progress.json'}", file=sys.stderr)
        return EXIT_BAD_INPUT
    kind = _meta(onnx_path).get("kind", "?")
    text = card(onnx_path, run, Path(args.worlds) if args.worlds else None, args.status,
                args.config or f"policies/configs/{kind}.yaml")  # fmt: skip
    if (run / "curves.png").exists():
        shutil.copyfile(run / "curves.png", onnx_path.with_name(f"{onnx_path.stem}_curves.png"))
    out = onnx_path.with_suffix(".md")
    out.write_text(text)
    print(f"wrote {out}")
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
