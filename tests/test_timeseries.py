"""sitl.harness.timeseries: the figure of a flight over time, and a failed run marked where and why."""

from __future__ import annotations

import numpy as np
import pytest

from sitl.harness.timeseries import TimeSeries, plot_timeseries, timeseries_figure


def series(failure=None, failure_t_s=None, clearance=True) -> TimeSeries:
    t = np.arange(100) * 0.04
    command = np.stack([np.ones(100), np.sin(t), np.zeros(100)], axis=1)
    acting = tuple("cva" if 40 <= k < 60 else "trt" for k in range(100))
    guarded = np.zeros(100, bool)
    guarded[55:58] = True
    return TimeSeries(
        t_s=t,
        command_ned=command,
        velocity_ned=0.9 * command,
        acting=acting,
        guarded=guarded,
        governed=np.zeros(100, bool),
        deviation_m=np.abs(np.sin(t)),
        path_distance_m=0.5 * np.abs(np.sin(t)),
        clearance_m=np.linspace(2.0, 0.2, 100) if clearance else None,
        failure=failure,
        failure_t_s=failure_t_s,
    )


def red_lines(ax) -> list[float]:
    return [line.get_xdata()[0] for line in ax.get_lines() if line.get_color() == "#c0392b" and line.get_lw() == 1.5]


def test_a_successful_run_draws_every_panel_and_who_acted():
    fig = timeseries_figure(series(), "m:")
    axes = fig.get_axes()
    assert [a.get_ylabel() for a in axes[:5]] == [
        "v_N (m/s)",
        "v_E (m/s)",
        "v_D (m/s)",
        "clearance (m)",
        "deviation (m)",
    ]
    assert fig._suptitle.get_text() == "m: SUCCESS"
    assert not any(red_lines(a) for a in axes)
    strip = axes[5]
    assert [t.get_text() for t in strip.get_yticklabels()] == ["governor 0%", "guard 3%", "policy"]
    assert sorted(t.get_text() for t in strip.get_legend().get_texts()) == ["cva", "trt"]


def test_a_failed_run_is_marked_where_and_why():
    fig = timeseries_figure(series("collided", 3.2))
    assert fig._suptitle.get_text() == "FAILED: collided"
    assert all(red_lines(a) == [3.2] for a in fig.get_axes())
    assert "collided at 3.20 s" in [t.get_text() for t in fig.get_axes()[0].texts]
    # no time given: at the last sample (a timeout)
    assert red_lines(timeseries_figure(series("did not reach the goal")).get_axes()[4]) == [pytest.approx(3.96)]


def test_without_ground_truth_there_is_no_clearance_and_a_png_is_written(tmp_path):
    fig = timeseries_figure(series(clearance=False))
    assert "no ground truth" in fig.get_axes()[3].texts[0].get_text()
    out = plot_timeseries(series(clearance=False), tmp_path / "a" / "series.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_series_of_different_lengths_are_refused():
    good = series()
    with pytest.raises(ValueError, match="one value per decision"):
        TimeSeries(**{**good.__dict__, "deviation_m": good.deviation_m[:-1]})
