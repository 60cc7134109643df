"""`dualtrack bench` (sitl/harness/bench.py) and its report (sitl/harness/report.py), called in-process through
`flight.cli.main.main`, on real flights: short line missions, the real LiDAR and perception, the baselines,
and the dual and single agents on stand-in ONNX policies (tests/policy_standins.py) passed with --models,
so that the tests do not wait for training."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib.image
import pytest

from flight.cli.main import main
from policies.observations import ObservationConfig
from sitl.harness.metrics import RUN_KEYS
from tests.conftest import BROKEN_DIR
from tests.policy_standins import standin_policies, standin_single

CYLINDER = "[{kind: cylinder, center: [3.5, 0, -2.5], radius_m: 0.3, height_m: 5.0}]"
TIMING_KEYS = ("step_ms_p50", "step_ms_p99", "wall_s", "realtime_factor")


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> Path:
    """A folder with stand-in trt.onnx, cva.onnx and single.onnx."""
    folder = tmp_path_factory.mktemp("models")
    config = ObservationConfig()
    standin_policies(folder, config)
    standin_single(folder, config)
    return folder


def line(folder: Path, name: str = "line", length_m: float = 6.0, obstacles: str = "[]") -> Path:
    """A mission file: a straight line north at 2 m altitude from (0, 0), flown at 1 m/s."""
    path = folder / f"{name}.yaml"
    path.write_text(
        f"name: {name}\nframe: NED\nstart: [0, 0, -2]\n"
        f"reference: {{kind: polyline, points: [[0, 0, -2], [{length_m}, 0, -2]], speed_mps: 1.0}}\n"
        f"goal_radius_m: 0.3\ntimeout_s: 20\nobstacles: {obstacles}\n",
        encoding="utf-8",
    )
    return path


def bench(capsys, *args) -> tuple[int, str, str]:
    code = main(["bench", *map(str, args)])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_runs_have_exactly_the_contract_keys(tmp_path, models, capsys):
    out = tmp_path / "bench.json"
    code, printed, _ = bench(
        capsys, line(tmp_path), "--agents", "dual,single,optim,apf", "--models", models, "--json", out, "--no-progress"
    )
    assert code == 0
    doc = json.loads(out.read_text())
    assert set(doc) == {"runs", "extra"}
    runs, extra = doc["runs"], doc["extra"]
    assert [r["agent"] for r in runs] == ["dual", "single", "optim", "apf"]
    for run, info in zip(runs, extra, strict=True):
        assert tuple(run) == RUN_KEYS  # exactly the DESIGN.md keys plus mission, agent, seed
        assert run["mission"] == "line" and run["seed"] == 0
        assert (info["mission"], info["agent"], info["seed"]) == (run["mission"], run["agent"], run["seed"])
        assert run["success"] and not run["collided"] and info["end_reason"] == "goal", (run, info)
        assert run["min_clearance_m"] is None  # no obstacles
        assert run["step_ms_p50"] > 0.0 and info["realtime_factor"] > 1.0
    assert "realtime factor" in printed and str(out) in printed


def test_baselines_pass_an_obstacle_on_the_line(tmp_path, capsys):
    out = tmp_path / "bench.json"
    mission = line(tmp_path, length_m=7.0, obstacles=CYLINDER)
    assert bench(capsys, mission, "--agents", "apf,optim", "--json", out, "--no-progress")[0] == 0
    runs = {r["agent"]: r for r in json.loads(out.read_text())["runs"]}
    assert set(runs) == {"apf", "optim"}
    for name, run in runs.items():
        assert run["success"] and not run["collided"], (name, run)
        assert run["min_clearance_m"] > 0.25
        assert run["M_dev_m"] > 0.3  # it left the line to get round


def _without_timings(doc: dict) -> dict:
    return {key: [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in rows] for key, rows in doc.items()}


def test_same_command_same_json(tmp_path, models, capsys):
    mission = line(tmp_path, obstacles=CYLINDER.replace("3.5, 0,", "3.5, 0.8,"))
    texts = []
    for i in range(2):
        out = tmp_path / f"bench{i}.json"
        args = ("--agents", "dual,apf", "--seeds", "2", "--models", models, "--json", out, "--no-progress")
        assert bench(capsys, mission, *args)[0] == 0
        texts.append(out.read_text())
    a, b = (json.loads(t) for t in texts)
    assert _without_timings(a) == _without_timings(b)
    # Byte for byte, but for the lines of the timings.
    untimed = [[line for line in t.splitlines() if not any(f'"{k}"' in line for k in TIMING_KEYS)] for t in texts]
    assert untimed[0] == untimed[1]
    assert [(r["agent"], r["seed"]) for r in a["runs"]] == [("dual", 0), ("dual", 1), ("apf", 0), ("apf", 1)]
    # Seed 1 starts from a jittered spawn and flies another path.
    assert a["runs"][2]["L_traj_m"] != a["runs"][3]["L_traj_m"]


@pytest.mark.parametrize(
    "case, expected",
    [
        ("missing_path", "no such mission file"),
        ("broken_mission", "unknown_key.yaml"),
        ("bad_generate", "density"),
        ("bad_count", "count"),
        ("unknown_agent", "unknown agent 'rrt'"),
        ("missing_model", "cva.onnx"),
    ],
)
def test_bad_input_exits_2_and_flies_nothing(tmp_path, models, capsys, case, expected):
    good = line(tmp_path)
    out = tmp_path / "bench.json"
    args: list = [good, "--agents", "apf,dual", "--models", models, "--json", out, "--no-progress"]
    if case == "missing_path":
        args.insert(0, tmp_path / "nowhere.yaml")
    elif case == "broken_mission":
        args.insert(1, BROKEN_DIR / "unknown_key.yaml")  # after a good one: all are loaded first
    elif case == "bad_generate":
        args += ["--generate", "forest:density=lots"]
    elif case == "bad_count":
        args += ["--generate", "forest:count=0"]
    elif case == "unknown_agent":
        args[2] = "apf,rrt"
    elif case == "missing_model":
        (tmp_path / "models").mkdir()
        (tmp_path / "models" / "trt.onnx").write_bytes((models / "trt.onnx").read_bytes())
        args[4] = tmp_path / "models"  # trt.onnx but no cva.onnx
    code, printed, err = bench(capsys, *args)
    assert code == 2
    assert expected in err and "error" in err, err
    assert not out.exists() and printed == ""  # nothing flown, nothing written


def test_report_writes_tables_and_figures(tmp_path, models, capsys):
    # A tiny mission named as a paper scenario gets the paper's rows beside ours; "line" does not.
    paper = line(tmp_path, name="five_obstacles", obstacles=CYLINDER.replace("3.5, 0,", "3.5, 0.4,"))
    report = tmp_path / "report"
    args = ("--agents", "dual,apf", "--models", models, "--report", report, "--no-progress")
    code, printed, _ = bench(capsys, paper, line(tmp_path), *args)
    assert code == 0
    text = (report / "results.md").read_text()
    head = "| agent | success | L_traj m | T_exec s | M_dev m | min clearance m | switches | step ms p50 / p99 |"
    assert head in text
    assert text.count("| dual | 1/1 |") + text.count("| dual | 0/1 |") == 2
    assert text.count("| apf | 1/1 |") + text.count("| apf | 0/1 |") == 2
    assert text.count("| paper: dual | - | 17.55 | 30.0 | 1.68 |") == 1  # five_obstacles only
    assert "| paper: single | - | - | - | - |" in text and "| paper: optim | - | 24.78 | 63.0 | 4.21 |" in text
    # the dual agent against the paper's, from the table's own row, and the count at the top
    dual_row = next(row for row in text.split("## five_obstacles")[1].splitlines() if row.startswith("| dual |"))
    reached, m_dev = dual_row.split("|")[2].strip(), float(dual_row.split("|")[5])
    below = m_dev < 1.68 and reached == "1/1"
    assert f"M_dev {m_dev:.2f} m against 1.68 m, {'below' if m_dev < 1.68 else 'not below'} it" in text
    assert f"below the paper's dual agent in {int(below)} of the 1 flown" in text
    assert text.count("The dual agent against the paper's") == 1  # not for "line", which is no paper scenario
    assert "Realtime factor" in text and "realtime factor" in printed
    for name in ("five_obstacles", "line"):
        assert f"![{name}]({name}.png)" in text
        image = matplotlib.image.imread(report / f"{name}.png")
        assert 400 <= image.shape[0] <= 500 and 850 <= image.shape[1] <= 950


def test_generate_count_flies_several_worlds(tmp_path, capsys):
    out = tmp_path / "bench.json"
    code, _, err = bench(capsys, "--generate", "forest:count=2,seed=5,length=8", "--agents", "apf", "--json", out)
    assert code == 0
    doc = json.loads(out.read_text())
    assert [r["mission"] for r in doc["runs"]] == ["forest_length8_seed5", "forest_length8_seed6"]
    assert [e["source"] for e in doc["extra"]] == [
        "forest:density=4.0,length=8.0,radius=0.3,width=8.0,seed=5",
        "forest:density=4.0,length=8.0,radius=0.3,width=8.0,seed=6",
    ]
    assert "2/2" in err  # the progress bar, on stderr


def test_report_figures_failures_draws_only_failed_generated_worlds(tmp_path, capsys):
    """`--report-figures failures`: a generated world that the first agent flew gets no figure and a "-"
    in the table; the `--report-figures all` default draws every world."""
    spec = "forest:count=2,seed=5,length=8"
    for figures, expect_png in (("failures", False), ("all", True)):
        report = tmp_path / figures
        args = ("--agents", "apf", "--report", report, "--report-figures", figures, "--no-progress")
        code, _, _ = bench(capsys, "--generate", spec, *args)
        assert code == 0
        text = (report / "results.md").read_text()
        doc_rows = [line for line in text.splitlines() if line.startswith("| forest_length8_seed")]
        assert len(doc_rows) == 2
        for row in doc_rows:
            name = row.split("|")[1].strip()
            succeeded = "| 1/1 |" in row
            drawn = expect_png or not succeeded
            assert (report / f"{name}.png").exists() == drawn
            assert row.rstrip().endswith(f"[png]({name}.png) |" if drawn else "| - |")


def test_report_compares_the_first_agent_with_each_other_on_the_same_worlds(tmp_path, capsys):
    """The paired comparison counts, per other agent, the generated worlds only the first agent flew to
    the goal and those only the other did, as the per-world rows show, with the exact McNemar p."""
    from sitl.harness.stats import mcnemar_one_sided

    report = tmp_path / "report"
    args = ("--generate", "forest:count=3,seed=5,length=8", "--agents", "apf,optim", "--report", report)
    code, _, _ = bench(capsys, *args, "--no-progress")
    assert code == 0
    text = (report / "results.md").read_text()
    rows = [line.split("|") for line in text.splitlines() if line.startswith("| forest_length8_seed")]
    assert len(rows) == 3
    apf = [cells[3].strip() == "1/1" for cells in rows]
    optim = [cells[4].strip() == "1/1" for cells in rows]
    wins = sum(a and not o for a, o in zip(apf, optim, strict=True))
    losses = sum(o and not a for a, o in zip(apf, optim, strict=True))
    assert "| apf against | paired runs | only apf succeeded | only the other succeeded |" in text
    assert f"| optim | 3 | {wins} | {losses} | {mcnemar_one_sided(wins, losses):.3g} |" in text
    # one agent: nothing to compare
    code, _, _ = bench(
        capsys,
        "--generate",
        "forest:count=1,seed=5,length=8",
        "--agents",
        "apf",
        "--report",
        tmp_path / "one",
        "--no-progress",
    )
    assert code == 0 and "against" not in (tmp_path / "one" / "results.md").read_text()


def test_no_governor_flag_flies_the_ungoverned_dual_agent_and_says_so(tmp_path, capsys):
    """`--no-governor` flies the shipped dual agent without the deviation governor (the decision core as
    shipped before it), and the report says so; a box on the line makes the governor act, so the default
    (governed) run differs from the ungoverned one."""
    mission = line(tmp_path, obstacles="[{kind: box, center: [3.0, 0.0, -2.0], size: [0.8, 0.8, 2.5]}]")
    flown = {}
    for flag in ((), ("--no-governor",)):
        out, report = tmp_path / f"bench{len(flag)}.json", tmp_path / f"report{len(flag)}"
        code, _, _ = bench(
            capsys, mission, "--agents", "dual", *flag, "--json", out, "--report", report, "--no-progress"
        )
        assert code == 0
        flown[flag] = json.loads(out.read_text())["runs"][0]
        said = "without the deviation governor" in (report / "results.md").read_text()
        assert said == bool(flag)
    ungoverned, governed = flown[("--no-governor",)], flown[()]
    assert governed["success"] and not governed["collided"]
    assert ungoverned["success"] and not ungoverned["collided"]
    assert governed["M_dev_m"] < ungoverned["M_dev_m"]
