"""sitl.harness.evaluate_worlds: the decision core's acceptance run on generated worlds, end to end on one
world with real ONNX stand-in policies, and its refusals of bad input."""

from __future__ import annotations

import json

import pytest

from policies.observations import ObservationConfig
from sitl.harness.evaluate_worlds import main, world_spec
from sitl.harness.stats import summarize, wilson
from tests.policy_standins import standin_policies

METRIC_KEYS = {
    "success", "collided", "L_traj_m", "T_exec_s", "M_dev_m", "min_clearance_m", "switches",
    "step_ms_p50", "step_ms_p99", "mission", "agent", "seed",
}  # fmt: skip


def test_one_world_writes_every_metric_of_every_run(tmp_path, capsys):
    standin_policies(tmp_path, ObservationConfig())
    out = tmp_path / "worlds.json"
    args = ["--worlds", "1", "--agents", "dual", "--models", str(tmp_path), "--json", str(out), "--no-progress"]
    assert main(args) == 0
    data = json.loads(out.read_text())
    (run,) = data["runs"]
    assert METRIC_KEYS <= set(run) and run["agent"] == "dual" and run["kind"] == "forest"
    assert run["end_reason"] in ("goal", "collision", "timeout")
    assert data["summaries"]["dual"]["runs"] == 1
    assert "| dual (look-ahead w = 15) | 1 |" in capsys.readouterr().out


def test_bad_input_exits_2(tmp_path):
    assert main(["--worlds", "1", "--agents", "dual,optimus", "--no-progress"]) == 2
    assert main(["--worlds", "1", "--agents", "dual", "--models", str(tmp_path), "--no-progress"]) == 2  # no files


def test_worlds_alternate_kinds_and_rates_have_wilson_intervals():
    assert [world_spec(i, 1000) for i in range(3)] == [
        ("forest", {"seed": 1000}),
        ("mixed", {"seed": 1000}),
        ("forest", {"seed": 1001}),
    ]
    lo, hi = wilson(190, 200)
    assert lo == pytest.approx(0.910, abs=1e-3) and hi == pytest.approx(0.973, abs=1e-3)
    s = summarize(
        [
            {"success": True, "collided": False, "end_reason": "goal", "M_dev_m": 0.2, "T_exec_s": 20.0,
             "switches": 2, "step_ms_p50": 1.0, "step_ms_p99": 2.0},
            {"success": False, "collided": False, "end_reason": "timeout", "M_dev_m": 3.0, "T_exec_s": 60.0,
             "switches": 9, "step_ms_p50": 1.0, "step_ms_p99": 4.0},
        ]
    )  # fmt: skip
    assert s["success"] == 0.5 and s["stuck"] == 0.5 and s["M_dev_m"] == 0.2 and s["switches"] == 5.5


def test_mcnemar_one_sided_is_the_binomial_tail_of_the_discordant_pairs():
    from sitl.harness.stats import mcnemar_one_sided

    assert mcnemar_one_sided(0, 0) == 1.0  # no discordant pair: nothing shows either ahead
    assert mcnemar_one_sided(8, 0) == pytest.approx(0.5**8)
    assert mcnemar_one_sided(5, 1) == pytest.approx(7 / 64)  # P(X >= 5), X ~ B(6, 1/2)
    assert mcnemar_one_sided(1, 5) == pytest.approx(63 / 64)
    assert mcnemar_one_sided(3, 3) > 0.5  # level: not ahead
    with pytest.raises(ValueError):
        mcnemar_one_sided(-1, 2)


def test_paired_successes_match_runs_by_mission_and_seed():
    from sitl.harness.stats import paired_successes

    def run(mission, seed, success):
        return {"mission": mission, "seed": seed, "success": success}

    a = [run("w1", 0, True), run("w2", 0, True), run("w3", 0, False), run("w4", 0, True), run("w9", 0, True)]
    b = [run("w2", 0, False), run("w1", 0, True), run("w3", 0, True), run("w4", 0, False), run("w4", 1, False)]
    assert paired_successes(a, b) == (4, 2, 1)  # w9 and (w4, seed 1) have no partner
