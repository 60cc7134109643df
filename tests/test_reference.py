"""The reference trajectory: a C2 spline through its points, flown at constant speed, and the distance
queries behind M_dev and the pi_trt reward."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flight.mission import load_mission
from policies.reference import NaturalCubicSpline, Reference
from tests.conftest import MISSIONS_DIR

WAYPOINTS = np.array([[0, 0, -2], [4, 3, -2.5], [8, -1, -3], [12, 2, -2], [15, 0, -2.2]], dtype=float)


def test_spline_passes_through_its_points():
    spline = NaturalCubicSpline(WAYPOINTS)
    np.testing.assert_allclose(spline.evaluate(spline.knots), WAYPOINTS, atol=1e-12)
    ref = Reference(WAYPOINTS, "spline", 1.0)
    assert np.max(ref.distance_to_path(WAYPOINTS)) < 1e-9
    np.testing.assert_allclose(ref.position(0.0), WAYPOINTS[0])
    np.testing.assert_allclose(ref.position(ref.duration_s), WAYPOINTS[-1], atol=1e-9)


@pytest.mark.parametrize("order", [0, 1, 2])
def test_spline_is_c2_at_every_interior_knot(order):
    spline = NaturalCubicSpline(WAYPOINTS)
    inner = spline.knots[1:-1]
    left = spline.evaluate(inner, order=order, side="left")
    right = spline.evaluate(inner, order=order, side="right")
    np.testing.assert_allclose(left, right, atol=1e-9)
    # Not trivially: the third derivative does jump, and the curve does bend.
    assert np.max(np.abs(spline.evaluate(inner, order=2))) > 0.05


def test_spline_derivatives_match_finite_differences():
    spline = NaturalCubicSpline(WAYPOINTS)
    u = np.linspace(0.3, spline.length_param - 0.3, 50)
    h = 1e-5
    d1 = (spline.evaluate(u + h) - spline.evaluate(u - h)) / (2 * h)
    d2 = (spline.evaluate(u + h, 1) - spline.evaluate(u - h, 1)) / (2 * h)
    np.testing.assert_allclose(spline.evaluate(u, 1), d1, atol=1e-6)
    np.testing.assert_allclose(spline.evaluate(u, 2), d2, atol=1e-5)


def test_natural_ends_have_zero_curvature():
    spline = NaturalCubicSpline(WAYPOINTS)
    ends = spline.evaluate(np.array([0.0, spline.length_param]), order=2)
    np.testing.assert_allclose(ends, 0.0, atol=1e-12)


def test_two_point_spline_is_the_segment():
    ref = Reference(np.array([[0, 0, -2], [3, 4, -2]]), "spline", 0.5)
    assert ref.length_m == pytest.approx(5.0, abs=1e-9)
    assert ref.duration_s == pytest.approx(10.0, abs=1e-8)
    np.testing.assert_allclose(ref.position(5.0), [1.5, 2.0, -2.0], atol=1e-9)


@pytest.mark.parametrize("kind", ["polyline", "spline"])
def test_time_parametrisation_flies_at_the_mission_speed(kind):
    ref = Reference(WAYPOINTS, kind, 0.8)
    t = np.arange(0.0, ref.duration_s, 0.01)
    step = np.linalg.norm(np.diff(ref.position(t), axis=0), axis=1) / 0.01
    # The spline's speed is even to 10 ppm (chords are a hair shorter than arcs); the polyline's is
    # exact, except for the one chord per corner that cuts it.
    assert np.all(step <= 0.8 * (1 + 1e-6))
    if kind == "spline":
        assert np.all(np.abs(step - 0.8) < 0.8 * 1e-5)
    else:
        assert np.sum(np.abs(step - 0.8) > 1e-9) <= len(WAYPOINTS) - 2


def test_spline_length_of_a_circle():
    angles = np.linspace(0.0, math.pi, 25)
    pts = np.stack([3 * np.cos(angles), 3 * np.sin(angles), -2 * np.ones_like(angles)], axis=1)
    ref = Reference(pts, "spline", 1.0)
    assert ref.length_m == pytest.approx(3 * math.pi, rel=2e-4)
    radius = np.linalg.norm(ref.sample(0.05)[:, :2], axis=1)
    assert np.max(np.abs(radius - 3.0)) < 3e-3


def test_polyline_position_lookahead_and_clamping():
    ref = Reference(np.array([[0, 0, -2], [10, 0, -2], [10, 5, -2]]), "polyline", 2.0)
    assert ref.length_m == 15.0 and ref.duration_s == 7.5
    np.testing.assert_allclose(ref.position(6.0), [10, 2, -2])
    np.testing.assert_allclose(ref.position(-3.0), [0, 0, -2])  # waits at the start
    np.testing.assert_allclose(ref.position(100.0), [10, 5, -2])  # stays at the goal
    np.testing.assert_allclose(ref.lookahead(4.0, m=3, step_s=0.5), [[8, 0, -2], [9, 0, -2], [10, 0, -2], [10, 1, -2]])
    np.testing.assert_allclose(ref.velocity(1.0), [2, 0, 0])
    np.testing.assert_allclose(ref.velocity(np.array([-1.0, 7.0, 9.0])), [[0, 0, 0], [0, 2, 0], [0, 0, 0]])
    np.testing.assert_allclose(ref.tangent_at_arc_length(12.0), [0, 1, 0])


def test_distance_to_the_whole_path():
    ref = Reference(np.array([[0, 0, -2], [10, 0, -2], [10, 5, -2]]), "polyline", 1.0)
    q = np.array([[5, 3, -2], [5, -2, -4], [-3, 4, -2], [12, 7, -2], [9, 1, -2], [10, 2.5, -2]])
    expected = [3.0, math.hypot(2, 2), 5.0, math.hypot(2, 2), 1.0, 0.0]
    np.testing.assert_allclose(ref.distance_to_path(q), expected, atol=1e-12)
    d, s = ref.nearest(np.array([11.0, 3.0, -2.0]))
    assert d == pytest.approx(1.0) and s == pytest.approx(13.0)


def test_distance_to_window_only_sees_that_part_of_the_path():
    ref = Reference(np.array([[0, 0, -2], [10, 0, -2], [10, 5, -2]]), "polyline", 1.0)
    q = np.array([10.0, 4.0, -2.0])  # on the last leg
    assert ref.distance_to_path(q) == pytest.approx(0.0)
    assert ref.distance_to_window(q, 0.0, 5.0) == pytest.approx(math.hypot(5, 4))
    assert ref.distance_to_window(q, 8.0, 12.0) == pytest.approx(math.hypot(0, 2))
    assert ref.distance_to_window(q, 3.0, 3.0) == pytest.approx(math.hypot(7, 4))  # a single point


def test_reference_from_every_shipped_mission():
    for path in sorted(MISSIONS_DIR.glob("*.yaml")):
        m = load_mission(path)
        ref = Reference.from_mission(m)
        assert ref.length_m > 0.5
        np.testing.assert_allclose(ref.position(0.0), m.reference_points_ned[0], atol=1e-9)
        np.testing.assert_allclose(ref.position(ref.duration_s + 1), m.goal_ned, atol=1e-6)


def test_bad_reference_input_is_refused():
    with pytest.raises(ValueError, match="N >= 2"):
        Reference(np.zeros((1, 3)))
    with pytest.raises(ValueError, match="finite"):
        Reference(np.array([[0, 0, -2], [np.nan, 0, -2]]))
    with pytest.raises(ValueError, match="must differ"):
        Reference(np.array([[0, 0, -2], [0, 0, -2]]), "spline")
    with pytest.raises(ValueError, match="speed_mps"):
        Reference(WAYPOINTS, "polyline", 0.0)


coords = st.floats(-20, 20, allow_nan=False)
point = st.tuples(coords, coords, st.floats(-6, -0.5)).map(np.array)


@settings(max_examples=60, deadline=None)
@given(
    st.lists(point, min_size=2, max_size=6, unique_by=lambda p: tuple(np.round(p, 1))),
    st.lists(point, min_size=1, max_size=8),
    st.sampled_from(["polyline", "spline"]),
)
def test_nearest_distance_properties(waypoints, queries, kind):
    pts = np.array(waypoints)
    if np.any(np.linalg.norm(np.diff(pts, axis=0), axis=1) < 0.05):
        return  # consecutive points must differ (the mission loader refuses them)
    ref = Reference(pts, kind, 1.0)
    q = np.array(queries)
    d = ref.distance_to_path(q)
    on_path = ref.sample(0.5)
    brute = np.min(np.linalg.norm(q[:, None, :] - on_path[None, :, :], axis=2), axis=1)
    assert np.all(d >= 0.0)
    # The nearest point of the path is at least as near as any sample (to the 0.1 mm of the dense table).
    assert np.all(d <= brute + 1e-4)
    assert np.all(d >= brute - 0.5)  # and samples 0.5 m apart are never much farther
    assert np.max(ref.distance_to_path(on_path)) < 1e-4
