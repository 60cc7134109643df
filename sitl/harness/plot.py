"""Top and side views of a mission: obstacles, reference, start and goal, and optionally flown paths.

What a user looks at before flying a new mission (`dualtrack show`), and the figure behind every flight
and bench report. Plots are an edge: NED is converted to map coordinates here, with the functions of
`perception.frames`, and nowhere else.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; no display on a companion computer or in CI
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection, PolyCollection  # noqa: E402
from matplotlib.patches import Circle, Polygon  # noqa: E402

from flight.mission import Mission  # noqa: E402
from perception.frames import ned_to_plot_side, ned_to_plot_top  # noqa: E402
from policies.reference import Reference  # noqa: E402
from sitl.world import World  # noqa: E402

_STATIC_COLOUR = "#7f8c8d"
_MOVING_COLOUR = "#e67e22"
_POLICY_COLOURS = {"trt": "#2471a3", "cva": "#c0392b"}


@dataclass(frozen=True)
class FlownPath:
    """A flown path to draw over the mission: positions (K, 3) NED, and optionally the acting policy
    per sample ("trt" / "cva"), which colours the line."""

    label: str
    positions_ned: np.ndarray
    policy: Sequence[str] | None = None
    colour: str = "#16a085"


def _triangles_2d(vertices: np.ndarray, triangles: np.ndarray, project) -> np.ndarray:
    return project(vertices)[triangles]  # (F, 3, 2)


def _draw_obstacles(ax, world: World, project, t_s: float, end_t_s: float) -> None:
    for obstacle, vertices, triangles in world.meshes_at(t_s):
        colour = _MOVING_COLOUR if obstacle.moving else _STATIC_COLOUR
        ax.add_collection(
            PolyCollection(
                _triangles_2d(vertices, triangles, project),
                facecolors=colour,
                edgecolors=colour,
                linewidths=0.2,
                alpha=0.85,
                zorder=1,
            )
        )
        if obstacle.moving:
            ghost = _convex_hull_2d(project(obstacle.vertices_at(end_t_s)))
            ax.add_patch(Polygon(ghost, closed=True, fill=False, edgecolor=colour, lw=1.0, ls="--", zorder=1))
            a = project(np.asarray(obstacle.spec.center))
            b = project(np.asarray(obstacle.spec.center) + obstacle.velocity_ned * end_t_s)
            ax.annotate("", xy=b, xytext=a, arrowprops={"arrowstyle": "->", "color": "black", "lw": 1.2}, zorder=6)


def _cross(a: np.ndarray, b: np.ndarray) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def _convex_hull_2d(points: np.ndarray) -> np.ndarray:
    """Andrew's monotone chain: the hull (H, 2) of points (N, 2), counter-clockwise."""
    pts = np.unique(np.round(points, 9), axis=0)
    if len(pts) < 3:
        return pts

    def half(seq):
        out: list = []
        for p in seq:
            while len(out) >= 2 and _cross(out[-1] - out[-2], p - out[-2]) <= 0:
                out.pop()
            out.append(p)
        return out[:-1]

    return np.array(half(pts) + half(pts[::-1]))


def _draw_path(ax, path: FlownPath, project) -> None:
    xy = project(path.positions_ned)
    if path.policy is None or len(xy) < 2:
        ax.plot(xy[:, 0], xy[:, 1], color=path.colour, lw=1.4, label=path.label, zorder=3)
        return
    segments = np.stack([xy[:-1], xy[1:]], axis=1)
    colours = [_POLICY_COLOURS.get(p, path.colour) for p in path.policy[:-1]]
    ax.add_collection(LineCollection(segments, colors=colours, linewidths=1.6, zorder=3))
    for name, colour in _POLICY_COLOURS.items():
        if name in path.policy:
            ax.plot([], [], color=colour, lw=1.6, label=f"{path.label}: pi_{name}")


def _exaggerated(ax) -> bool:
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    bbox = ax.get_window_extent()
    return abs((bbox.height / (y1 - y0)) / (bbox.width / (x1 - x0)) - 1.0) > 0.05


def _side_axis(reference: Reference) -> int:
    """The horizontal NED axis (0 north, 1 east) along which the reference spreads most."""
    extent = np.ptp(reference.sample()[:, :2], axis=0)
    return int(np.argmax(extent))


def plot_mission(
    mission: Mission,
    out: str | Path,
    *,
    world: World | None = None,
    reference: Reference | None = None,
    paths: Sequence[FlownPath] = (),
    title: str | None = None,
) -> Path:
    """Write a PNG with a top view and a side view of the mission (and any flown paths)."""
    world = world if world is not None else World.from_mission(mission)
    reference = reference if reference is not None else Reference.from_mission(mission)
    side_axis = _side_axis(reference)
    views = [
        ("Top view", ned_to_plot_top, "East [m]", "North [m]"),
        (
            "Side view",
            lambda p: ned_to_plot_side(p, side_axis),
            ("North [m]", "East [m]")[side_axis],
            "Altitude [m]",
        ),
    ]
    end_t = reference.duration_s
    fig, axes = plt.subplots(1, 2, figsize=(14, 6.2), gridspec_kw={"width_ratios": [1.15, 1.0]})
    ref_line = reference.sample()
    for ax, (name, project, xlabel, ylabel) in zip(axes, views, strict=True):
        _draw_obstacles(ax, world, project, 0.0, end_t)
        xy = project(ref_line)
        ax.plot(
            xy[:, 0], xy[:, 1], "--", color="#1b2631", lw=1.3, label=f"reference ({mission.reference.kind})", zorder=2
        )
        pts = project(mission.reference_points_ned)
        ax.plot(pts[:, 0], pts[:, 1], ".", color="#1b2631", ms=4, zorder=2)
        for path in paths:
            _draw_path(ax, path, project)
        s = project(mission.start_ned)
        g = project(mission.goal_ned)
        home = project(mission.start_ned * np.array([1.0, 1.0, 0.0]))
        ax.plot(*s, "o", color="#27ae60", ms=9, label="start", zorder=5)
        ax.add_patch(Circle(g, mission.goal_radius_m, color="#8e44ad", alpha=0.35, zorder=5))
        ax.plot(*g, "*", color="#8e44ad", ms=13, label=f"goal (r = {mission.goal_radius_m} m)", zorder=5)
        if name == "Side view":
            ax.axhline(0.0, color="#5d4037", lw=1.5, zorder=0)
            ax.plot(*home, "^", color="#27ae60", ms=7, label="home (take-off)", zorder=5)
        ax.set_title(name)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        if name == "Top view":
            ax.set_aspect("equal", adjustable="datalim")
        ax.autoscale_view()
        ax.grid(True, lw=0.3, alpha=0.6)
    # The side view keeps the ground in sight; its vertical scale may differ from the horizontal one.
    lo, hi = axes[1].get_ylim()
    axes[1].set_ylim(min(lo, -0.3), hi + 0.8)
    axes[1].set_title("Side view (vertical scale exaggerated)" if _exaggerated(axes[1]) else "Side view")
    handles, labels = axes[1].get_legend_handles_labels()
    for colour, label in ((_STATIC_COLOUR, "obstacle"), (_MOVING_COLOUR, "moving obstacle (arrow: to the end)")):
        if label == "obstacle" or any(o.moving for o in world.obstacles):
            handles.append(plt.Rectangle((0, 0), 1, 1, color=colour))
            labels.append(label)
    axes[1].legend(handles, labels, loc="upper right", fontsize=8, framealpha=0.85)
    heading = (
        title
        or f"{mission.name}: {len(mission.obstacles)} obstacles, reference {reference.length_m:.1f} m "
        f"at {mission.reference.speed_mps} m/s ({reference.duration_s:.0f} s), NED frame"
    )
    fig.suptitle(heading + (f"\n{mission.description}" if mission.description and not title else ""), fontsize=11)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
