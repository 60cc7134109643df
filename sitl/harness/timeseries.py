"""Time series of a flight, beside its trajectory: what a user asks when a run braked, swerved or failed.

One figure, five panels on one time axis (seconds from the start of tracking): the velocity command and
the vehicle's velocity on each NED axis (three panels), the clearance to the nearest obstacle surface
(with the collision threshold) and the deviation from the reference, and a strip of who commanded the
vehicle at each decision: the acting policy, and the steps whose command the brake guard or the deviation
governor changed. A run that failed is marked where it failed (a red line) and why (the panel's title).

`TimeSeries` is plain arrays, so that a flight log (`dualtrack fly`: flight/cli/fly.py), a bench episode
or a replay can fill it. Plots are an edge: NED is drawn as N, E, D here, nothing else is converted.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from flight.mission import COLLISION_CLEARANCE_M  # noqa: E402

POLICY_COLOURS = {"trt": "#2471a3", "cva": "#c0392b", "hold": "#7f8c8d"}
OTHER_COLOUR = "#8e44ad"
GUARD_COLOUR = "#e67e22"
GOVERNOR_COLOUR = "#16a085"
FAIL_COLOUR = "#c0392b"


@dataclass(frozen=True)
class TimeSeries:
    """One flight, per decision (M of them), times in seconds from the start of tracking.

    command_ned (M, 3) m/s: the velocity setpoint sent; velocity_ned (M, 3) m/s: the vehicle's velocity
    (the logged telemetry, or the truth); acting (M,): the acting policy's label; guarded, governed (M,)
    bool: a hand-written layer changed that step's command; deviation_m (M,): |p(t) - q(t)|, the tracking
    error to the reference's point at that time; clearance_m (M,) or None: the distance to the nearest
    obstacle surface (the ground truth's; None when there is none, as in a real flight); path_distance_m
    (M,) or None: the distance to the reference's path (M_dev is its largest); failure: None for a run that
    succeeded, else why it failed (for example "collision"), and failure_t_s when (None: at the end)."""

    t_s: np.ndarray
    command_ned: np.ndarray
    velocity_ned: np.ndarray
    acting: tuple[str, ...]
    guarded: np.ndarray
    governed: np.ndarray
    deviation_m: np.ndarray
    clearance_m: np.ndarray | None = None
    path_distance_m: np.ndarray | None = None
    failure: str | None = None
    failure_t_s: float | None = None

    def __post_init__(self) -> None:
        m = len(self.t_s)
        shapes = [
            (self.command_ned, (m, 3)),
            (self.velocity_ned, (m, 3)),
            (self.guarded, (m,)),
            (self.governed, (m,)),
            (self.deviation_m, (m,)),
        ]
        shapes += [(a, (m,)) for a in (self.clearance_m, self.path_distance_m) if a is not None]
        if any(np.shape(a) != s for a, s in shapes) or len(self.acting) != m:
            raise ValueError(f"TimeSeries: every series needs one value per decision ({m})")


def timeseries_figure(series: TimeSeries, title: str = "") -> plt.Figure:
    """The figure (matplotlib), for a caller that draws more on it or a test that reads it back."""
    t = np.asarray(series.t_s, dtype=float)
    fig, axes = plt.subplots(
        6, 1, figsize=(11, 11), sharex=True, gridspec_kw={"height_ratios": [1, 1, 1, 1, 1, 0.45]}, layout="constrained"
    )
    for k, (ax, axis) in enumerate(zip(axes[:3], "NED", strict=True)):
        ax.plot(t, series.command_ned[:, k], color="#34495e", lw=1.2, ls="--", label="command")
        ax.plot(t, series.velocity_ned[:, k], color="#2980b9", lw=1.2, label="velocity")
        ax.set_ylabel(f"v_{axis} (m/s)")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8, ncols=2)

    ax = axes[3]
    if series.clearance_m is not None:
        clearance = np.where(np.isfinite(series.clearance_m), series.clearance_m, np.nan)
        ax.plot(t, clearance, color="#27ae60", lw=1.2, label="clearance")
        ax.axhline(
            COLLISION_CLEARANCE_M, color=FAIL_COLOUR, lw=0.8, ls=":", label=f"collision ({COLLISION_CLEARANCE_M} m)"
        )
        ax.legend(loc="upper right", fontsize=8, ncols=2)
    else:
        ax.text(0.5, 0.5, "no ground truth: no clearance", transform=ax.transAxes, ha="center", va="center")
    ax.set_ylabel("clearance (m)")
    ax.grid(alpha=0.3)

    ax = axes[4]
    ax.plot(t, series.deviation_m, color="#d35400", lw=1.2, label="from q(t), the reference's point now")
    if series.path_distance_m is not None:
        ax.plot(t, series.path_distance_m, color="#8e44ad", lw=1.2, label="from the path (M_dev: its largest)")
    ax.legend(loc="upper right", fontsize=8, ncols=2)
    ax.set_ylabel("deviation (m)")
    ax.grid(alpha=0.3)

    ax = axes[5]
    _who_strip(ax, t, series)
    ax.set_xlabel("time from the start of tracking (s)")

    status = "SUCCESS" if series.failure is None else f"FAILED: {series.failure}"
    if series.failure is not None:
        at = series.failure_t_s if series.failure_t_s is not None else (float(t[-1]) if len(t) else 0.0)
        for a in axes:
            a.axvline(at, color=FAIL_COLOUR, lw=1.5)
        axes[0].annotate(
            f"{series.failure} at {at:.2f} s",
            (at, 1.0),
            xycoords=("data", "axes fraction"),
            xytext=(-4, -4),
            textcoords="offset points",
            ha="right",
            va="top",
            color=FAIL_COLOUR,
            fontsize=9,
        )
    fig.suptitle(f"{title}{' ' if title else ''}{status}", fontsize=11)
    return fig


def _who_strip(ax, t: np.ndarray, series: TimeSeries) -> None:
    """Who commanded each step: the acting policy (row 0), the guard (row 1), the governor (row 2)."""
    if len(t) > 1:
        width = np.append(np.diff(t), np.median(np.diff(t)))
    else:
        width = np.full(len(t), 0.04)
    colours = [POLICY_COLOURS.get(a, OTHER_COLOUR) for a in series.acting]
    ax.bar(t, 0.8, width=width, bottom=2.1, color=colours, align="edge", linewidth=0)
    guarded, governed = np.asarray(series.guarded, bool), np.asarray(series.governed, bool)
    ax.bar(t[guarded], 0.8, width=width[guarded], bottom=1.1, color=GUARD_COLOUR, align="edge", linewidth=0)
    ax.bar(t[governed], 0.8, width=width[governed], bottom=0.1, color=GOVERNOR_COLOUR, align="edge", linewidth=0)
    ax.set_yticks([0.5, 1.5, 2.5])
    ax.set_yticklabels(
        [
            f"governor {governed.mean():.0%}" if len(t) else "governor",
            f"guard {guarded.mean():.0%}" if len(t) else "guard",
            "policy",
        ],
        fontsize=8,
    )
    ax.set_ylim(0.0, 3.0)
    labels = sorted(set(series.acting), key=lambda a: (a not in POLICY_COLOURS, a))
    handles = [plt.Rectangle((0, 0), 1, 1, color=POLICY_COLOURS.get(a, OTHER_COLOUR)) for a in labels]
    if handles:
        ax.legend(handles, labels, loc="upper right", fontsize=8, ncols=len(labels))


def plot_timeseries(series: TimeSeries, out_png: str | Path, title: str = "") -> Path:
    """Write the figure to `out_png` (PNG) and return its path."""
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig = timeseries_figure(series, title)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
