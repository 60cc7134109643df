"""`dualtrack bench --report DIR`: `DIR/results.md` and one figure per mission, `DIR/<mission>.png`.

results.md holds the bench's realtime factor, then:
- per mission file, a table laid out as the paper's: one row per agent, with success (n/N), L_traj m,
  T_exec s, M_dev m, min clearance m, switches and the step time p50 / p99 ms (means over the seeds, of
  every run, successful or not; "-" where no run has a value: no obstacles, no timed step). For the
  paper's six scenarios (`sitl.harness.paper_worlds.PAPER_SCENARIOS`, recognised by the mission's name, which is
  the scenario's name there) the paper's rows follow ours: "paper: dual", "paper: single" and "paper:
  optim" from `paper_table` in missions/data/paper-worlds.yaml. The paper's table gives L_traj, T_exec
  and M_dev only, for its dual agent and its "SOTA" optimisation baseline (which failed the warehouse);
  everything it does not give is "-", the whole single-agent row among it. Below each such table, the
  dual agent's M_dev against the paper's dual agent; at the top, in how many of the scenarios flown it
  reached the goal in every run with a mean M_dev below the paper's.
- for the generated worlds, one summary over all of them per agent (`sitl.harness.stats.summarize`:
  success and collision rates with their 95 % Wilson intervals, the share of runs stuck, i.e. timed out,
  and the mean M_dev and T_exec of the successful runs), the first agent listed against each other on
  the same worlds and seeds (the worlds only one of the two flew to the goal, and the one-sided exact
  McNemar p-value that the first is ahead), then a line per world with its spec, each agent's successes
  and a link to its figure.

Figures (about 900 x 450 px at 100 dpi): a top view and a side view of the obstacles (at t = 0), the
reference, the start and the goal, and each agent's flown path of seed 0 from the start point to its end
(the true position at every control step): the dual agent's coloured by the policy in control (pi_trt,
pi_cva, hold), every other agent in a colour of its own. The views are those of `sitl.harness.plot` (the same
projections, obstacles and path drawing as `dualtrack show`), on a smaller canvas with a shared legend.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from flight.mission import Mission
from perception.frames import ned_to_plot_side, ned_to_plot_top
from policies.reference import Reference
from sitl.harness.bench import BenchMission, BenchResult, BenchRun, FlownTrack
from sitl.harness.paper_worlds import PAPER_SCENARIOS, paper_table
from sitl.harness.plot import FlownPath, _draw_obstacles, _draw_path, _side_axis, plt
from sitl.harness.stats import mcnemar_one_sided, paired_successes, summarize
from sitl.world import World

FIGSIZE_IN = (9.0, 4.5)  # at DPI: 900 x 450 px
DPI = 100
HOLD_COLOUR = "#f39c12"  # steps where no policy acted (no cloud yet, stale cloud): the dual path's third colour
AGENT_COLOURS = {
    "single": "#17becf",
    "optim": "#9a7d0a",
    "apf": "#e377c2",
    "optim-guarded": "#c9a227",
    "apf-guarded": "#f4a6d7",
}
PAPER_ROWS = (("paper: dual", "dual"), ("paper: single", "single"), ("paper: optim", "sota"))
DASH = "-"


# ---------------------------------------------------------------------------------------------------
# Tables


def _mean(values) -> float | None:
    kept = [float(v) for v in values if v is not None]
    return float(np.mean(kept)) if kept else None


def _fmt(value: float | None, digits: int) -> str:
    return DASH if value is None else f"{value:.{digits}f}"


TABLE_HEAD = (
    "| agent | success | L_traj m | T_exec s | M_dev m | min clearance m | switches | step ms p50 / p99 |\n"
    "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"
)


def agent_row(label: str, runs: Sequence[dict]) -> str:
    """One table row: successes n/N and the means over `runs` (metric dicts) of the other columns."""
    m = {k: _mean(r[k] for r in runs) for k in ("L_traj_m", "T_exec_s", "M_dev_m", "min_clearance_m", "switches")}
    p50, p99 = _mean(r["step_ms_p50"] for r in runs), _mean(r["step_ms_p99"] for r in runs)
    steps = DASH if p50 is None else f"{p50:.2f} / {_fmt(p99, 2)}"
    return (
        f"| {label} | {sum(bool(r['success']) for r in runs)}/{len(runs)} | {_fmt(m['L_traj_m'], 2)} "
        f"| {_fmt(m['T_exec_s'], 1)} | {_fmt(m['M_dev_m'], 2)} | {_fmt(m['min_clearance_m'], 2)} "
        f"| {_fmt(m['switches'], 1)} | {steps} |"
    )


def paper_row(label: str, values: Sequence[float] | None) -> str:
    """A row of the paper's table: [L_traj_m, T_exec_s, M_dev_m] or None (not given)."""
    length, t_exec, m_dev = values if values else (None, None, None)
    return f"| {label} | {DASH} | {_fmt(length, 2)} | {_fmt(t_exec, 1)} | {_fmt(m_dev, 2)} | {DASH} | {DASH} | {DASH} |"


def mission_table(result: BenchResult, mission: str, paper: dict | None = None) -> str:
    """The Markdown table of one mission: our agents, then the paper's rows when `paper` (the scenario's
    entry of paper_table) is given."""
    lines = [TABLE_HEAD]
    for agent in result.agents:
        lines.append(agent_row(agent, _runs(result, mission, agent)))
    if paper is not None:
        lines += [paper_row(label, paper.get(key)) for label, key in PAPER_ROWS]
    return "\n".join(lines)


def paper_verdict(result: BenchResult, mission: str, scenario: dict | None) -> tuple[str, bool] | None:
    """The dual agent's M_dev in a paper scenario against the paper's dual agent: (a sentence, whether
    every run reached the goal with a mean M_dev below the paper's); None when the bench flew no dual
    agent or the paper gives no dual row. The mean is the table's, over every run."""
    paper_dual = (scenario or {}).get("dual")
    runs = _runs(result, mission, "dual")
    if not paper_dual or not runs:
        return None
    ours, theirs = _mean(r["M_dev_m"] for r in runs), float(paper_dual[2])
    reached = sum(bool(r["success"]) for r in runs)
    if ours is None:
        return f"The dual agent has no M_dev here (the paper's: {theirs:.2f} m).", False
    side = "below" if ours < theirs else "not below"
    below = ours < theirs and reached == len(runs)
    sentence = (
        f"The dual agent against the paper's: M_dev {ours:.2f} m against {theirs:.2f} m, {side} it "
        f"({ours - theirs:+.2f} m); it reached the goal in {reached} of {len(runs)} runs."
    )
    return sentence, below


def _runs(result: BenchResult, mission: str, agent: str | None = None) -> list[dict]:
    return [
        r.metrics
        for r in result.runs
        if r.metrics["mission"] == mission and (agent is None or r.metrics["agent"] == agent)
    ]


def _generated_runs(result: BenchResult, agent: str) -> list[BenchRun]:
    """The runs of `agent` on the generated worlds, in flight order."""
    names = {m.name for m in result.missions if m.generated}
    return [r for r in result.runs if r.metrics["agent"] == agent and r.metrics["mission"] in names]


def _records(runs: Sequence[BenchRun]) -> list[dict]:
    return [{**r.metrics, "end_reason": r.end_reason} for r in runs]


def generated_summary(result: BenchResult) -> str:
    """The summary table over all generated worlds, a row per agent."""
    lines = [
        "| agent | runs | success (95 % CI) | collisions (95 % CI) | stuck | M_dev m (successful) "
        "| T_exec s (successful) |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for agent in result.agents:
        s = summarize(_records(_generated_runs(result, agent)))
        (s_lo, s_hi), (c_lo, c_hi) = s["success_ci95"], s["collided_ci95"]
        m_dev = DASH if np.isnan(s["M_dev_m"]) else f"{s['M_dev_m']:.2f}"
        t_exec = DASH if np.isnan(s["T_exec_s"]) else f"{s['T_exec_s']:.1f}"
        lines.append(
            f"| {agent} | {s['runs']} | {s['success']:.0%} ({s_lo:.0%}-{s_hi:.0%}) "
            f"| {s['collided']:.0%} ({c_lo:.0%}-{c_hi:.0%}) | {s['stuck']:.0%} | {m_dev} | {t_exec} |"
        )
    return "\n".join(lines)


def generated_comparison(result: BenchResult) -> str:
    """The first agent listed against each other one on the same generated worlds (and seeds): the
    worlds only it flew to the goal, those only the other did, and the one-sided exact McNemar p-value
    that it is ahead (`sitl.harness.stats.mcnemar_one_sided`). "" with fewer than two agents."""
    if len(result.agents) < 2:
        return ""
    by_agent = {agent: [r.metrics for r in _generated_runs(result, agent)] for agent in result.agents}
    first = result.agents[0]
    lines = [
        f"| {first} against | paired runs | only {first} succeeded | only the other succeeded "
        f"| p ({first} ahead, one-sided exact McNemar) |",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    for agent in result.agents[1:]:
        pairs, wins, losses = paired_successes(by_agent[first], by_agent[agent])
        lines.append(f"| {agent} | {pairs} | {wins} | {losses} | {mcnemar_one_sided(wins, losses):.3g} |")
    return "\n".join(lines)


def _has_figure(result: BenchResult, item: BenchMission, figures: str) -> bool:
    """Whether the report draws a mission's figure: always for a mission file; for a generated world
    with `figures` "all", or when a run of the first agent listed (the one under evaluation) failed it."""
    if not item.generated or figures == "all":
        return True
    return not all(bool(r["success"]) for r in _runs(result, item.name, result.agents[0]))


def generated_worlds_table(result: BenchResult, figures: str = "all") -> str:
    """A line per generated world: its spec, each agent's successes n/N, its figure ("-" when `figures`
    is "failures" and the first agent succeeded there: none was drawn)."""
    lines = [
        "| world | spec | " + " | ".join(result.agents) + " | figure |",
        "| --- | --- | " + " | ".join("---:" for _ in result.agents) + " | --- |",
    ]
    for item in (m for m in result.missions if m.generated):
        cells = []
        for agent in result.agents:
            runs = _runs(result, item.name, agent)
            cells.append(f"{sum(bool(r['success']) for r in runs)}/{len(runs)}")
        figure = f"[png]({item.name}.png)" if _has_figure(result, item, figures) else DASH
        lines.append(f"| {item.name} | `{item.source}` | " + " | ".join(cells) + f" | {figure} |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------------
# Figures


def plot_tracks(
    mission: Mission,
    tracks: dict[str, FlownTrack],
    out: str | Path,
    *,
    world: World | None = None,
    reference: Reference | None = None,
) -> Path:
    """A small PNG (FIGSIZE_IN at DPI) with a top and a side view of the mission and the agents' tracks
    (see the module docstring); tracks: agent name -> its flown track."""
    world = world if world is not None else World.from_mission(mission)
    reference = reference if reference is not None else Reference.from_mission(mission)
    side = _side_axis(reference)
    views = (
        ("Top view", ned_to_plot_top, "East [m]", "North [m]"),
        ("Side view", lambda p: ned_to_plot_side(p, side), ("North [m]", "East [m]")[side], "Altitude [m]"),
    )
    fig, axes = plt.subplots(1, 2, figsize=FIGSIZE_IN, gridspec_kw={"width_ratios": [1.0, 1.25]})
    ref_line = reference.sample()
    for ax, (name, project, xlabel, ylabel) in zip(axes, views, strict=True):
        _draw_obstacles(ax, world, project, 0.0, reference.duration_s)
        xy = project(ref_line)
        ax.plot(xy[:, 0], xy[:, 1], "--", color="#1b2631", lw=1.0, label="reference", zorder=2)
        for agent, track in tracks.items():
            if agent == "dual":
                path = FlownPath(agent, track.positions_ned, track.policy, colour=HOLD_COLOUR)
            else:
                path = FlownPath(agent, track.positions_ned, None, colour=AGENT_COLOURS.get(agent, "#16a085"))
            _draw_path(ax, path, project)
            if agent == "dual" and "hold" in track.policy:
                ax.plot([], [], color=HOLD_COLOUR, lw=1.6, label="dual: hold")
        s, g = project(mission.start_ned), project(mission.goal_ned)
        ax.plot(*s, "o", color="#27ae60", ms=6, label="start", zorder=5)
        ax.plot(*g, "*", color="#8e44ad", ms=9, label="goal", zorder=5)
        if name == "Side view":
            ax.axhline(0.0, color="#5d4037", lw=1.2, zorder=0)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel(xlabel, fontsize=8)
        ax.set_ylabel(ylabel, fontsize=8)
        ax.tick_params(labelsize=7)
        if name == "Top view":
            ax.set_aspect("equal", adjustable="datalim")
        ax.autoscale_view()
        ax.grid(True, lw=0.3, alpha=0.6)
    lo, hi = axes[1].get_ylim()
    axes[1].set_ylim(min(lo, -0.3), hi + 0.5)
    handles, labels = axes[1].get_legend_handles_labels()
    handles.append(plt.Rectangle((0, 0), 1, 1, color="#7f8c8d"))
    labels.append("obstacle")
    axes[1].legend(handles, labels, loc="upper right", fontsize=6, framealpha=0.85, ncol=2)
    fig.suptitle(f"{mission.name}: flown paths (seed 0), NED frame", fontsize=10)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=DPI)
    plt.close(fig)
    return out


# ---------------------------------------------------------------------------------------------------
# The report


def write_report(
    result: BenchResult, out_dir: str | Path, paper: dict | None = None, generated_figures: str = "all"
) -> Path:
    """Write out_dir/results.md and out_dir/<mission>.png for every mission; returns results.md's path.
    paper: the paper's table (default: paper_table() of missions/data/paper-worlds.yaml).
    generated_figures: "all", or "failures": a generated world gets a figure only when a run of the
    first agent listed (the one under evaluation) failed there (a hundred worlds' figures are a lot to
    commit)."""
    if generated_figures not in ("all", "failures"):
        raise ValueError(f"generated_figures must be 'all' or 'failures', got {generated_figures!r}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paper = paper_table() if paper is None else paper
    lines = _report_header(result)
    verdicts: list[bool] = []  # per paper scenario flown by the dual agent: reached, and M_dev below the paper's
    summary_at = len(lines)
    for item in result.missions:
        tracks = {a: result.tracks[(item.name, a)] for a in result.agents if (item.name, a) in result.tracks}
        if _has_figure(result, item, generated_figures):
            plot_tracks(item.mission, tracks, out_dir / f"{item.name}.png")
        if item.generated:
            continue
        section, verdict = _mission_section(result, item, paper)
        lines += section
        if verdict is not None:
            verdicts.append(verdict)
    if verdicts:
        lines[summary_at:summary_at] = [
            "",
            f"**The paper's scenarios**: the dual agent reached the goal in every run with a mean M_dev below "
            f"the paper's dual agent in {sum(verdicts)} of the {len(verdicts)} flown.",
        ]
    generated = [m for m in result.missions if m.generated]
    if generated:
        lines += _generated_section(result, generated, generated_figures)
    lines += _paper_step_time(paper)
    path = out_dir / "results.md"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def sensor_description(sensor) -> str:
    """A mission's LiDAR in words: its preset (or "custom"), beams, field of view, ranges and rate."""
    name = sensor.preset or ("the paper's" if sensor == type(sensor)() else "custom")
    mount = (
        ""
        if sensor.mount == type(sensor.mount)()
        else f", mounted at {sensor.mount.translation_m} m, {sensor.mount.rpy_deg} deg"
    )
    return (
        f"{name}: {sensor.channels} x {sensor.columns} rays over {sensor.vertical_min_deg:g} to "
        f"{sensor.vertical_max_deg:g} deg, {sensor.min_range_m:g}-{sensor.max_range_m:g} m, "
        f"{sensor.rate_hz:g} Hz{mount}"
    )


def _sensor_sentence(result: BenchResult) -> str:
    if not result.missions:
        return ""
    sensors = sorted({sensor_description(m.mission.sensor) for m in result.missions})
    paper = sensor_description(type(result.missions[0].mission.sensor)())
    return "" if sensors == [paper] else f" LiDAR: {'; '.join(sensors)}."


def _report_header(result: BenchResult) -> list[str]:
    """results.md's title, what was flown and the realtime factor."""
    return [
        "# Bench results",
        "",
        f"Agents {', '.join(result.agents)}; {result.seeds} seed{'s' if result.seeds > 1 else ''} per mission and "
        f"agent; the `{result.fdm}` vehicle model; {len(result.runs)} runs."
        + (
            " **Learned only** (`--learned-only`): the dual and single agents flew their policies as trained, "
            "with no brake guard, no slide and no deviation governor (not the default)."
            if getattr(result, "learned_only", False)
            else " The dual agent flew without the deviation governor and with its rejoin point uncapped "
            "(`--no-governor`: the decision core as shipped before the governor; not the default)."
            if not result.governor
            else ""
        )
        + (
            f" The switch judged S_col with the **{result.heuristic_form}** form of the collision heuristic "
            "(`--heuristic`)."
            if getattr(result, "heuristic_form", "azimuth") != "azimuth"
            else ""
        )
        + _sensor_sentence(result),
        "",
        f"Realtime factor: **{result.realtime_factor:.1f}x** ({result.simulated_s:.1f} simulated s, climbs "
        f"included, in {result.wall_s:.1f} wall s of flying).",
        "",
        "Columns are means over the seeds of all runs, successful or not (success: n of N). Metrics as in "
        "docs/DESIGN.md; the step time is the decision core's, raw cloud in, setpoint out.",
    ]


def _mission_section(result: BenchResult, item: BenchMission, paper: dict) -> tuple[list[str], bool | None]:
    """A mission file's section (its table, the paper's rows and verdict for a paper scenario, its figure),
    and the verdict (None: not a paper scenario, or none given)."""
    scenario = (paper.get(item.name) or {}) if item.name in PAPER_SCENARIOS else None
    about = f"`{item.source}`" + (f": {item.mission.description}" if item.mission.description else "")
    lines = ["", f"## {item.name}", "", about, "", mission_table(result, item.name, scenario)]
    verdict_ok = None
    if scenario is not None:
        failed = " The paper's optimisation baseline failed this scenario." if scenario.get("sota") is None else ""
        lines += [
            "",
            "The paper's rows: its table gives L_traj, T_exec and M_dev for its dual agent and its "
            f'"SOTA" optimisation baseline ("paper: optim") only; "-": not given (it has no single-agent '
            f"row).{failed}",
        ]
        verdict = paper_verdict(result, item.name, scenario)
        if verdict is not None:
            lines += ["", verdict[0]]
            verdict_ok = verdict[1]
    lines += ["", f"![{item.name}]({item.name}.png)"]
    return lines, verdict_ok


def _generated_section(result: BenchResult, generated: list[BenchMission], generated_figures: str) -> list[str]:
    """The generated worlds' section: the summary per agent, the paired comparison, a line per world."""
    lines = ["", f"## Generated worlds ({len(generated)})", "", generated_summary(result), ""]
    lines += [
        "Stuck: timed out, neither at the goal nor collided. M_dev and T_exec: means over the successful runs.",
        "",
    ]
    comparison = generated_comparison(result)
    if comparison:
        lines += [
            comparison,
            "",
            "Every agent flew the same worlds with the same seeds, so the runs pair up: only the pairs "
            "that one agent flew to the goal and the other did not tell which is ahead. p is the chance "
            "of at least that many such wins for the first agent if both were equally good (small: it "
            "is ahead beyond chance). Overlapping confidence intervals of the two rates above do not "
            "mean the difference is chance: that criterion ignores the pairing.",
            "",
        ]
    lines += [generated_worlds_table(result, generated_figures)]
    return lines


def _paper_step_time(paper: dict) -> list[str]:
    """The paper's compute time per step, when its table gives one."""
    step = paper.get("compute_time_per_step_s") or {}
    if not step:
        return []
    return [
        "",
        "The paper reports a compute time per step of "
        + ", ".join(f"{v * 1e3:g} ms ({'optim' if k == 'sota' else k})" for k, v in step.items())
        + " (one number each, not percentiles).",
    ]
