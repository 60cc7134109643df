"""`--learned-only` (the policies issue, part 5): the paper's method as trained, with nothing hand-written
changing a policy's command; and the bench's count of the steps where the guard or the governor did.

Real flights in the in-process bench (the shipped ONNX policies, Open3D ray casting), and the command line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from flight.mission import load_mission
from policies.brain import Brain, BrainConfig, is_learned_only, learned_only
from policies.reference import Reference
from sitl.harness.bench import AgentMaker, BenchMission, run_bench
from tests.conftest import REPO

DUALTRACK = str(Path(sys.executable).parent / "dualtrack")
MISSION = REPO / "missions" / "five_obstacles.yaml"


def test_learned_only_is_the_decision_core_without_any_hand_written_layer():
    config = learned_only(BrainConfig())
    assert config.guard is None and config.governor is None and config.observation.rejoin_lead_m is None
    assert is_learned_only(config) and not is_learned_only(BrainConfig())
    # what stays: the method itself and the refusals
    default = BrainConfig()
    assert (config.lookahead_w, config.heuristic, config.stale_cloud_s) == (
        default.lookahead_w,
        default.heuristic,
        default.stale_cloud_s,
    )
    mission = load_mission(MISSION)
    brain = AgentMaker(["dual"], None, mission, config).make("dual", mission, Reference.from_mission(mission))
    assert isinstance(brain, Brain) and brain.config.guard is None and brain.config.governor is None


def test_the_bench_counts_the_steps_hand_written_layers_changed_and_learned_only_has_none():
    mission = load_mission(MISSION)
    missions = [BenchMission(mission, str(MISSION), False)]
    default = run_bench(missions, ["dual"], AgentMaker(["dual"], None, mission))
    bare = run_bench(
        missions, ["dual", "single"], AgentMaker(["dual", "single"], None, mission, learned_only(BrainConfig()))
    )
    assert default.learned_only is False and bare.learned_only is True
    (shipped,) = default.runs
    assert shipped.steps > 100
    assert 0 < shipped.guarded_steps + shipped.governed_steps <= shipped.steps  # the default's layers act here
    for run in bare.runs:
        assert run.steps > 100
        assert run.guarded_steps == run.governed_steps == 0, run.metrics["agent"]
    # who flew: every control step is counted under its acting policy, and the last one is named
    dual_bare, single_bare = bare.runs
    assert sum(n for _, n in dual_bare.acting_steps) == dual_bare.steps
    assert {label for label, _ in dual_bare.acting_steps} <= {"trt", "cva", "hold"}
    assert dict(dual_bare.acting_steps).get("trt", 0) > 0 and dual_bare.acting_at_end in ("trt", "cva", "hold")
    assert sum(n for _, n in single_bare.acting_steps) == single_bare.steps
    # the layers' work shows in the flight: the same mission, another trajectory
    assert bare.runs[0].metrics["M_dev_m"] != shipped.metrics["M_dev_m"]


def test_the_command_line_flies_learned_only_and_says_so(tmp_path):
    out = tmp_path / "bench.json"
    proc = subprocess.run(
        [
            DUALTRACK,
            "bench",
            str(MISSION),
            "--agents",
            "dual",
            "--learned-only",
            "--jobs",
            "1",
            "--json",
            str(out),
            "--report",
            str(tmp_path / "report"),
            "--no-progress",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    (extra,) = json.loads(out.read_text())["extra"]
    assert extra["steps"] > 100 and extra["guarded_steps"] == extra["governed_steps"] == 0
    assert sum(extra["acting_steps"].values()) == extra["steps"] and extra["acting_at_end"] in extra["acting_steps"]
    assert "guard 0% governor 0% of steps" in proc.stdout
    assert "**Learned only**" in (tmp_path / "report" / "results.md").read_text()
