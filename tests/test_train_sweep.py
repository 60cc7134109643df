"""`dualtrack train KIND --seeds ...` (the distributed bench issue, part 3): three seeds of pi_trt trained
side by side by one command, on local worker processes and on a Ray instance (whose runs send their files
home: no shared filesystem is assumed), resumable, with one summary table; a grid of configurations.

Real training (TD3, torch) on a smoke-sized configuration: a few hundred transitions, tiny networks."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import yaml

DUALTRACK = str(Path(sys.executable).parent / "dualtrack")
TINY = {
    "td3": {
        "total_timesteps": 400,
        "learning_starts": 100,
        "buffer_size": 4000,
        "batch_size": 32,
        "hidden_sizes": [16, 16],
        "checkpoint_every": 200,
        "checkpoint_buffer": 1000,
        "eval_every": 200,
        "eval_episodes": 2,
        "log_every": 200,
    },
    "env": {"num_envs": 2, "line_length_m": [2.0, 3.0]},
}


def train(tmp_path: Path, *options: str, timeout: int = 600) -> subprocess.CompletedProcess:
    config = tmp_path / "tiny.yaml"
    if not config.exists():
        config.write_text(yaml.safe_dump(TINY))
    return subprocess.run(
        [DUALTRACK, "train", "trt", "--config", str(config), "--no-progress", *options],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def rows(out: Path) -> list[dict]:
    return json.loads((out / "sweep.json").read_text())["runs"]


def test_three_seeds_train_side_by_side_resume_and_summarise(tmp_path):
    out = tmp_path / "sweep"
    proc = train(tmp_path, "--seeds", "0,1,2", "--jobs", "2", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "3 runs of trt on 2 processes" in proc.stdout
    first = rows(out)
    assert [r["run"] for r in first] == ["seed-0", "seed-1", "seed-2"]
    for r in first:
        assert r["status"] == "done" and r["steps"] == 400 and r["wall_s"] > 0
        assert 0.0 <= r["success"] <= 1.0 and r["M_dev_m"] >= 0.0 and r["eval_episodes"] == 2
        folder = out / r["run"]
        for name in ("checkpoint.pt", "progress.json", "eval.csv", "train.log", "config.json"):
            assert (folder / name).is_file(), (r["run"], name)
        assert json.loads((folder / "config.json").read_text())["td3"]["seed"] == r["seed"]
    assert len({r["mean_error_m"] for r in first}) == 3  # three seeds, three different runs
    table = (out / "sweep.md").read_text()
    assert table.count("| seed-") == 3 and "held-out success" in table and "M_dev" in table
    assert "± " in table  # the mean and spread over the seeds

    # Without --resume a sweep never overwrites a run's checkpoint.
    proc = train(tmp_path, "--seeds", "0,1,2", "--out", str(out))
    assert proc.returncode == 2 and "holds a checkpoint" in proc.stderr

    # --resume refuses to continue a checkpoint under a configuration it was not trained with.
    edited = tmp_path / "edited.yaml"
    edited.write_text(yaml.safe_dump({**TINY, "td3": {**TINY["td3"], "batch_size": 64}}))
    proc = train(tmp_path, "--seeds", "0,1,2", "--out", str(out), "--resume", "--config", str(edited))
    assert proc.returncode == 2 and "trained with another configuration (td3: batch_size)" in proc.stderr

    # --resume continues each run from its checkpoint, to the new length.
    proc = train(tmp_path, "--seeds", "0,1,2", "--jobs", "2", "--out", str(out), "--steps", "600", "--resume")
    assert proc.returncode == 0, proc.stderr
    assert [r["steps"] for r in rows(out)] == [600, 600, 600]
    for r in rows(out):
        assert "resumed from" in (out / r["run"] / "train.log").read_text()

    # The same two seeds on Ray: the files come home from the workers' own folders, and a run is the same
    # run wherever it trains (torch on one thread, every generator seeded by the run's seed).
    ray_out = tmp_path / "ray"
    proc = train(tmp_path, "--seeds", "0,1", "--ray", "local", "--jobs", "2", "--out", str(ray_out))
    assert proc.returncode == 0, proc.stderr
    on_ray = rows(ray_out)
    for mine, local in zip(on_ray, first[:2], strict=True):
        assert (ray_out / mine["run"] / "checkpoint.pt").is_file()
        assert (ray_out / mine["run"] / "train.log").is_file()
        for key in ("steps", "success", "collided", "mean_error_m", "M_dev_m"):
            assert mine[key] == local[key], (mine["run"], key)


def test_a_grid_trains_every_point_and_bad_grids_are_refused(tmp_path):
    grid = tmp_path / "grid.yaml"
    grid.write_text("td3.learning_rate: [1.0e-3, 3.0e-4]\n")
    out = tmp_path / "grid-out"
    proc = train(tmp_path, "--grid", str(grid), "--seeds", "0", "--jobs", "2", "--out", str(out), "--steps", "200")
    assert proc.returncode == 0, proc.stderr
    got = rows(out)
    assert [(r["run"], r["overrides"]) for r in got] == [
        ("g0-seed-0", {"td3.learning_rate": 1.0e-3}),
        ("g1-seed-0", {"td3.learning_rate": 3.0e-4}),
    ]
    assert json.loads((out / "g1-seed-0" / "config.json").read_text())["td3"]["learning_rate"] == 3.0e-4

    for text, message in (
        ("td3.no_such_key: [1]\n", "no_such_key: unknown key"),
        ("td3.learning_rate: ['fast']\n", "expected a number"),
        ("td3.learning_rate: []\n", "non-empty list"),
        ("nothing\n", "expected a mapping"),
        ("model.size: [1]\n", "expected td3.KEY or env.KEY"),
        ("td3.batch_size: [32]\ntd3.batch_size: [64]\n", "duplicate key"),  # read as every input file is
        ("td3.batch_size: !!binary aGk=\n", "tags are not allowed"),
    ):
        grid.write_text(text)
        proc = train(tmp_path, "--grid", str(grid), "--out", str(tmp_path / "bad"))
        assert proc.returncode == 2, (text, proc.stderr)
        assert message in proc.stderr, (text, proc.stderr)
    for seeds in ("", "a,b", "-3", "1-", "5-3", "0-999999999"):  # the last refused before it is expanded
        proc = train(tmp_path, "--seeds", seeds, "--out", str(tmp_path / "bad"))
        assert proc.returncode == 2 and "--seeds" in proc.stderr, (seeds, proc.stderr)
    assert not (tmp_path / "bad").exists()  # nothing started
