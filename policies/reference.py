"""The reference trajectory: a polyline or a C2 cubic spline through the mission's points, flown at
constant speed along its arc length.

Time t = 0 is the moment the vehicle reaches the mission's start (the reference clock starts then).
Before it the reference waits at its first point; after `duration_s` it stays at its last. This is pure
arithmetic on numpy arrays: the decision core, the SITL, the bench and the metrics share it.

The paper's pi_trt sees the errors to the current reference point q(t) and to the next m points
(`lookahead`); its reward uses d(t), the distance to the part of the path from t to t+m
(`distance_to_window`); the M_dev metric is the distance to the nearest point of the whole path
(`distance_to_path`).
"""

from __future__ import annotations

from typing import Literal, Protocol

import numpy as np

from perception.jit import jit


class _ReferenceSpec(Protocol):
    kind: Literal["polyline", "spline"]
    speed_mps: float


class MissionReference(Protocol):
    """What Reference.from_mission reads of a mission (flight.mission.Mission has it): the decision core
    does not import the companion's mission loader."""

    @property
    def reference(self) -> _ReferenceSpec: ...

    @property
    def reference_points_ned(self) -> np.ndarray: ...


# The spline is tabulated densely enough that the chord of a table step is within a few micrometres of
# the curve for any turn the vehicle can fly (radius >= v^2 / a_max = 0.5 m at 1 m/s, 2 m/s^2).
_TABLE_STEP_M = 0.02
_GAUSS_X, _GAUSS_W = np.polynomial.legendre.leggauss(5)


class NaturalCubicSpline:
    """A C2 cubic spline through points (N, 3), parametrised by cumulative chord length u, with natural
    end conditions (zero second derivative at both ends). With two points it is the straight segment."""

    def __init__(self, points: np.ndarray):
        points = np.asarray(points, dtype=float)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) < 2:
            raise ValueError(f"a spline needs (N >= 2, 3) points, got shape {points.shape}")
        chords = np.linalg.norm(np.diff(points, axis=0), axis=1)
        if np.any(chords <= 0.0):
            raise ValueError("consecutive spline points must differ")
        self.knots = np.concatenate([[0.0], np.cumsum(chords)])
        self.points = points
        h = chords
        n = len(points)
        # Second derivatives M at the knots: a tridiagonal system, M_0 = M_{n-1} = 0.
        m = np.zeros((n, 3))
        if n > 2:
            lower = h[1:-1]
            diag = 2.0 * (h[:-1] + h[1:])
            upper = h[1:-1]
            slopes = np.diff(points, axis=0) / h[:, None]
            rhs = 6.0 * (slopes[1:] - slopes[:-1])
            m[1:-1] = _solve_tridiagonal(lower, diag, upper, rhs)
        self._m = m
        self._h = h

    @property
    def length_param(self) -> float:
        return float(self.knots[-1])

    def evaluate(self, u: np.ndarray | float, order: int = 0, side: Literal["left", "right"] = "right") -> np.ndarray:
        """Position (order 0) or its derivative of order 1 or 2 with respect to u, at u (K,) -> (K, 3).
        At a knot, `side` picks the segment: "left" ends there, "right" starts there."""
        u = np.atleast_1d(np.asarray(u, dtype=float))
        idx = np.searchsorted(self.knots, u, side=side) - 1
        idx = np.clip(idx, 0, len(self._h) - 1)
        h = self._h[idx][:, None]
        u0 = self.knots[idx][:, None]
        a = (u[:, None] - u0) / h  # 0..1 within the segment
        b = 1.0 - a
        p0, p1 = self.points[idx], self.points[idx + 1]
        m0, m1 = self._m[idx], self._m[idx + 1]
        if order == 0:
            return b * p0 + a * p1 + ((b**3 - b) * m0 + (a**3 - a) * m1) * h**2 / 6.0
        if order == 1:
            return (p1 - p0) / h + ((1.0 - 3.0 * b**2) * m0 + (3.0 * a**2 - 1.0) * m1) * h / 6.0
        if order == 2:
            return b * m0 + a * m1
        raise ValueError(f"order must be 0, 1 or 2, got {order}")


def _solve_tridiagonal(lower: np.ndarray, diag: np.ndarray, upper: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Thomas algorithm for a diagonally dominant system; rhs (n, k)."""
    n = len(diag)
    c = np.zeros(n)
    d = np.zeros_like(rhs)
    c[0] = upper[0] / diag[0] if n > 1 else 0.0
    d[0] = rhs[0] / diag[0]
    for i in range(1, n):
        denom = diag[i] - lower[i - 1] * c[i - 1]
        c[i] = upper[i] / denom if i < n - 1 else 0.0
        d[i] = (rhs[i] - lower[i - 1] * d[i - 1]) / denom
    x = np.zeros_like(rhs)
    x[-1] = d[-1]
    for i in range(n - 2, -1, -1):
        x[i] = d[i] - c[i] * x[i + 1]
    return x


class Reference:
    """A reference trajectory flown at `speed_mps` along its arc length s, s = speed * t.

    Arrays are NED metres; times are seconds on the reference clock (0 at the start point).
    """

    def __init__(self, points: np.ndarray, kind: Literal["polyline", "spline"] = "polyline", speed_mps: float = 1.0):
        points = np.asarray(points, dtype=float)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) < 2:
            raise ValueError(f"a reference needs (N >= 2, 3) points, got shape {points.shape}")
        if not np.all(np.isfinite(points)):
            raise ValueError("reference points must be finite")
        if not speed_mps > 0.0:
            raise ValueError(f"speed_mps must be > 0, got {speed_mps}")
        self.kind = kind
        self.points = points
        self.speed_mps = float(speed_mps)
        if kind == "polyline":
            self._spline = None
            self._table_p = points
            self._table_s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
            self._table_u = self._table_s
        elif kind == "spline":
            self._spline = NaturalCubicSpline(points)
            self._table_u, self._table_s = self._arc_length_table(self._spline)
            self._table_p = self._spline.evaluate(self._table_u)
            self._table_duds = 1.0 / np.linalg.norm(self._spline.evaluate(self._table_u, order=1), axis=1)
        else:
            raise ValueError(f"kind must be 'polyline' or 'spline', got {kind!r}")
        if np.any(np.diff(self._table_s) <= 0.0):
            raise ValueError("consecutive reference points must differ")

    @classmethod
    def from_mission(cls, mission: MissionReference) -> Reference:
        spec = mission.reference
        return cls(mission.reference_points_ned, spec.kind, spec.speed_mps)

    @staticmethod
    def _arc_length_table(spline: NaturalCubicSpline) -> tuple[np.ndarray, np.ndarray]:
        us = []
        for i in range(len(spline.knots) - 1):
            u0, u1 = spline.knots[i], spline.knots[i + 1]
            steps = max(8, int(np.ceil((u1 - u0) / _TABLE_STEP_M)))
            us.append(np.linspace(u0, u1, steps, endpoint=False))
        u = np.concatenate(us + [spline.knots[-1:]])
        # Length of each table step by 5-point Gauss-Legendre quadrature of |dp/du|.
        lo, hi = u[:-1], u[1:]
        mid, half = (lo + hi) / 2.0, (hi - lo) / 2.0
        nodes = (mid[:, None] + half[:, None] * _GAUSS_X[None, :]).ravel()
        speed = np.linalg.norm(spline.evaluate(nodes, order=1), axis=1).reshape(len(lo), -1)
        seg = half * (speed @ _GAUSS_W)
        return u, np.concatenate([[0.0], np.cumsum(seg)])

    # ---- geometry ----------------------------------------------------------------------------------

    @property
    def length_m(self) -> float:
        """Path length along the reference, metres."""
        return float(self._table_s[-1])

    @property
    def duration_s(self) -> float:
        """Time to fly the whole reference at its speed, seconds."""
        return self.length_m / self.speed_mps

    @property
    def start(self) -> np.ndarray:
        return self.points[0].copy()

    @property
    def goal(self) -> np.ndarray:
        return self.points[-1].copy()

    def arc_length(self, t_s: np.ndarray | float) -> np.ndarray:
        """Arc length s (metres) reached at reference time t, clamped to [0, length]."""
        return np.clip(np.asarray(t_s, dtype=float) * self.speed_mps, 0.0, self.length_m)

    def position_at_arc_length(self, s_m: np.ndarray | float) -> np.ndarray:
        """Point on the path at arc length s: (3,) for a scalar, (K, 3) for (K,)."""
        s = np.asarray(s_m, dtype=float)
        flat = np.clip(np.atleast_1d(s), 0.0, self.length_m)
        if self._spline is None:
            out = np.stack([np.interp(flat, self._table_s, self._table_p[:, k]) for k in range(3)], axis=-1)
        else:
            out = self._spline.evaluate(self._u_of_s(flat))
        return out[0] if s.ndim == 0 else out

    def _u_of_s(self, s: np.ndarray) -> np.ndarray:
        """Spline parameter at arc length s: cubic Hermite between table nodes, with du/ds = 1/|p'(u)|
        there, so that the speed along the path is even to a few parts per million."""
        i = np.clip(np.searchsorted(self._table_s, s, side="right") - 1, 0, len(self._table_s) - 2)
        s0, s1 = self._table_s[i], self._table_s[i + 1]
        h = s1 - s0
        x = (s - s0) / h
        h00, h10, h01, h11 = 2 * x**3 - 3 * x**2 + 1, x**3 - 2 * x**2 + x, -2 * x**3 + 3 * x**2, x**3 - x**2
        return (
            h00 * self._table_u[i]
            + h10 * h * self._table_duds[i]
            + h01 * self._table_u[i + 1]
            + h11 * h * self._table_duds[i + 1]
        )

    def position(self, t_s: np.ndarray | float) -> np.ndarray:
        """q(t): the reference point at time t, (3,) or (K, 3)."""
        return self.position_at_arc_length(self.arc_length(t_s))

    def tangent_at_arc_length(self, s_m: np.ndarray | float) -> np.ndarray:
        """Unit tangent at arc length s, (3,) or (K, 3)."""
        s = np.asarray(s_m, dtype=float)
        flat = np.clip(np.atleast_1d(s), 0.0, self.length_m)
        if self._spline is None:
            seg = np.clip(np.searchsorted(self._table_s, flat, side="right") - 1, 0, len(self.points) - 2)
            d = self.points[seg + 1] - self.points[seg]
        else:
            d = self._spline.evaluate(self._u_of_s(flat), order=1)
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        return d[0] if s.ndim == 0 else d

    def velocity(self, t_s: np.ndarray | float) -> np.ndarray:
        """dq/dt: speed times the tangent while the reference moves, zero before 0 and after the end."""
        t = np.asarray(t_s, dtype=float)
        moving = (t >= 0.0) & (t < self.duration_s)
        v = self.tangent_at_arc_length(self.arc_length(t)) * self.speed_mps
        return v * (moving[..., None] if t.ndim else float(moving))

    def lookahead(self, t_s: float, m: int, step_s: float) -> np.ndarray:
        """q(t), q(t + step), ..., q(t + m * step): the (m + 1, 3) points pi_trt looks at."""
        return self.position(t_s + step_s * np.arange(m + 1))

    def sample(self, step_m: float | None = None) -> np.ndarray:
        """Points along the path (N, 3). Without a step: the polyline that stands for the path in
        distance queries (the vertices of a polyline, a dense table of a spline). With a step: points
        evenly spaced along the arc length, at most step_m apart, both ends included."""
        if step_m is None:
            return self._table_p.copy()
        n = max(2, int(np.ceil(self.length_m / step_m)) + 1)
        return self.position_at_arc_length(np.linspace(0.0, self.length_m, n))

    # ---- distances ---------------------------------------------------------------------------------

    def distance_to_path(self, points_ned: np.ndarray) -> np.ndarray:
        """Distance from each point (K, 3) (or one (3,)) to the nearest point of the whole path."""
        return self.nearest(points_ned)[0]

    def nearest(self, points_ned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(distance, arc length) of the nearest point of the whole path, for points (K, 3) or (3,)."""
        q = np.asarray(points_ned, dtype=float)
        dist, s = _nearest_on_polyline(np.atleast_2d(q), self._table_p, self._table_s)
        return (dist[0], s[0]) if q.ndim == 1 else (dist, s)

    def distance_to_window(self, points_ned: np.ndarray, t0_s: float, t1_s: float) -> np.ndarray:
        """d(t) of the paper's reward: distance from each point to the part of the path from t0 to t1."""
        s0, s1 = float(self.arc_length(t0_s)), float(self.arc_length(t1_s))
        if s1 < s0:
            s0, s1 = s1, s0
        inside = (self._table_s > s0) & (self._table_s < s1)
        poly = np.vstack([self.position_at_arc_length(s0), self._table_p[inside], self.position_at_arc_length(s1)])
        poly_s = np.concatenate([[s0], self._table_s[inside], [s1]])
        q = np.asarray(points_ned, dtype=float)
        dist, _ = _nearest_on_polyline(np.atleast_2d(q), poly, poly_s)
        return dist[0] if q.ndim == 1 else dist


def _nearest_on_polyline(q: np.ndarray, poly: np.ndarray, poly_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest point on a polyline (N, 3) for points q (K, 3): (distance (K,), arc length (K,))."""
    q = np.ascontiguousarray(q, dtype=np.float64)
    poly = np.ascontiguousarray(poly, dtype=np.float64)
    poly_s = np.ascontiguousarray(poly_s, dtype=np.float64)
    if len(poly) == 1:  # a single point
        return np.linalg.norm(q - poly[0], axis=1), np.full(len(q), poly_s[0])
    return _nearest_kernel(q, poly, poly_s)


@jit
def _nearest_kernel(q, poly, poly_s):
    """For each point, over each segment a -> b of the polyline: the fraction f = clip((q - a) . (b - a)
    / |b - a|^2, 0, 1) (0 on a segment of zero length), the squared distance |q - a - f (b - a)|^2; the
    first segment with the least gives the distance and the arc length s_a + f (s_b - s_a). Compiled:
    the dual agent's rejoin point asks it of a dense spline table every pi_cva step."""
    n = q.shape[0]
    dist = np.empty(n)
    s_out = np.empty(n)
    for k in range(n):
        best, best_s = np.inf, poly_s[0]
        for j in range(poly.shape[0] - 1):
            abx, aby, abz = poly[j + 1, 0] - poly[j, 0], poly[j + 1, 1] - poly[j, 1], poly[j + 1, 2] - poly[j, 2]
            aqx, aqy, aqz = q[k, 0] - poly[j, 0], q[k, 1] - poly[j, 1], q[k, 2] - poly[j, 2]
            ab2 = abx * abx + aby * aby + abz * abz
            frac = 0.0
            if ab2 > 0.0:
                frac = min(max((aqx * abx + aqy * aby + aqz * abz) / ab2, 0.0), 1.0)
            dx, dy, dz = aqx - frac * abx, aqy - frac * aby, aqz - frac * abz
            d2 = dx * dx + dy * dy + dz * dz
            if d2 < best:
                best, best_s = d2, poly_s[j] + frac * (poly_s[j + 1] - poly_s[j])
        dist[k], s_out[k] = np.sqrt(best), best_s
    return dist, s_out
