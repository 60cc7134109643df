"""The Foxglove layout for a dualtrack flight log, built with foxglove-sdk's typed layouts (`foxglove.layouts`)
and written to docs/foxglove/dualtrack-flight.json (import it in Foxglove: Layouts, Import from file).

    .venv/bin/python deploy/foxglove_layout.py            # writes the file
    .venv/bin/python deploy/foxglove_layout.py --check    # exit 1 when the file is not what this builds

What it shows (docs/companion.md, "After a flight"):
- the 3D panel riding along with the vehicle (follow base_link, a transform every tick), the world in the
  `enu` frame, the scene (obstacles, the reference, the moving obstacles in their own frames), the cloud of
  each scan where it was captured, the vehicle's pose;
- the acting policy, whether the guard or the governor changed its command, and the phase, over time;
- command and velocity per axis, the collision heuristic and the cloud's age, the tick's work and lateness
  (plots; the deviation from the reference is in `dualtrack fly`'s timeseries.png, from the ground truth);
- the Log panel on /log: every event, with its level.
Every topic and message path in it is one the flight log writes (tests/test_fly.py checks them against a
flight's log; tests/test_foxglove.py that the file is what this builds).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import foxglove.layouts as fl

OUT = Path(__file__).resolve().parent.parent / "docs" / "foxglove" / "dualtrack-flight.json"


def _plot(title_paths: list[tuple[str, str]], y_label: str) -> fl.PlotPanel:
    return fl.PlotPanel(
        config=fl.PlotConfig(
            paths=[
                fl.PlotSeries(value=path, label=label, timestamp_method="receiveTime") for label, path in title_paths
            ],
            y_axis_label=y_label,
            show_legend=True,
            legend_display="top",
        )
    )


def build() -> fl.Layout:
    three_d = fl.ThreeDeePanel(
        config=fl.ThreeDeeConfig(
            follow_tf="base_link",
            follow_mode="follow-position",
            topics={
                "/scene": fl.BaseRendererSceneUpdateTopicSettings(visible=True),
                "/lidar/points": fl.BaseRendererPointCloudTopicSettings(
                    visible=True, point_size=3.0, color_mode="colormap", color_field="z", decay_time=0.0
                ),
                "/vehicle/pose": fl.BaseRendererPoseTopicSettings(visible=True),
            },
        )
    )
    acting = fl.StateTransitionsPanel(
        config=fl.StateTransitionsConfig(
            paths=[
                fl.StateTransitionsSeries(value="/brain/decision.acting", label="acting policy"),
                fl.StateTransitionsSeries(value="/brain/decision.guarded", label="guard acted"),
                fl.StateTransitionsSeries(value="/brain/decision.governed", label="governor acted"),
                fl.StateTransitionsSeries(value="/telemetry.phase", label="phase"),
            ],
            show_legend=True,
        )
    )
    velocity = _plot(
        [
            ("command north", "/brain/decision.velocity_ned[0]"),
            ("command east", "/brain/decision.velocity_ned[1]"),
            ("command down", "/brain/decision.velocity_ned[2]"),
            ("velocity north", "/telemetry.velocity_ned[0]"),
            ("velocity east", "/telemetry.velocity_ned[1]"),
            ("velocity down", "/telemetry.velocity_ned[2]"),
        ],
        "m/s",
    )
    heuristic = _plot(
        [
            ("collision heuristic S_col", "/brain/decision.heuristic"),
            ("cloud age (s)", "/brain/decision.cloud_age_s"),
        ],
        "S_col, s",
    )
    timing = _plot(
        [("tick work (ms)", "/loop/timing.work_ms"), ("tick lateness (ms)", "/loop/timing.lateness_ms")], "ms"
    )
    log = fl.LogPanel(config=fl.LogConfig(topic_to_render="/log", show_level=True, show_time=True))
    return fl.Layout(
        content=fl.SplitContainer(
            direction="row",
            items=[
                fl.SplitItem(proportion=3, content=three_d),
                fl.SplitItem(
                    proportion=2,
                    content=fl.SplitContainer(
                        direction="column",
                        items=[
                            fl.SplitItem(proportion=1, content=acting),
                            fl.SplitItem(proportion=2, content=velocity),
                            fl.SplitItem(proportion=1, content=heuristic),
                            fl.SplitItem(proportion=1, content=timing),
                            fl.SplitItem(proportion=2, content=log),
                        ],
                    ),
                ),
            ],
        )
    )


def render() -> str:
    import json

    return json.dumps(json.loads(build().to_json()), indent=2, sort_keys=True) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 when the committed layout is not this one")
    parser.add_argument("--out", type=Path, default=OUT, help="where to write it (default %(default)s)")
    args = parser.parse_args(argv)
    text = render()
    if args.check:
        same = args.out.exists() and args.out.read_text(encoding="utf-8") == text
        print(f"{args.out}: {'up to date' if same else 'differs from deploy/foxglove_layout.py: regenerate it'}")
        return 0 if same else 1
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text, encoding="utf-8")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
