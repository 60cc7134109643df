"""The measurements behind implementation choices that the code's comments cite (docs/BENCHMARKS.md,
"Implementation choices"): each times the form the code uses against the obvious alternative, on the
sizes the code sees (a full scan is 21,600 points), and checks that both give the same result.

    .venv/bin/python tests/benchmarks/choices.py [--repeats 200]

Prints one Markdown table: median time per call of each form, microseconds, and the ratio.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

from perception.encoding import _finite_rows
from perception.jit import jit
from sitl.control import cross3

SCAN_POINTS = 21_600


def median_us(fn, repeats: int) -> float:
    fn()  # warm: numba compiles, caches fill
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        fn()
        times.append(time.perf_counter_ns() - t0)
    return float(np.median(times)) / 1e3


@jit
def _numba_sort(keys):
    return np.sort(keys)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=200)
    repeats = parser.parse_args().repeats
    rng = np.random.default_rng(0)
    rows = []

    # perception/encoding.py: the finite rows of a scan with one NaN row
    points = rng.normal(size=(SCAN_POINTS, 3)) * 10.0
    points[123] = np.nan
    assert np.array_equal(_finite_rows(points), points[np.all(np.isfinite(points), axis=1)])
    rows.append(
        (
            "finite rows of a scan (`perception/encoding.py`)",
            "column-by-column mask, np.compress",
            median_us(lambda: _finite_rows(points), repeats),
            "points[np.all(np.isfinite(points), axis=1)]",
            median_us(lambda: points[np.all(np.isfinite(points), axis=1)], repeats),
        )
    )

    # perception/level.py: one sort of the scan's packed voxel keys
    keys = rng.integers(0, 2**40, size=SCAN_POINTS, dtype=np.int64)
    assert np.array_equal(np.sort(keys), _numba_sort(keys))
    rows.append(
        (
            "sort of a scan's voxel keys (`perception/level.py`)",
            "numpy np.sort",
            median_us(lambda: np.sort(keys), repeats),
            "np.sort compiled by numba",
            median_us(lambda: _numba_sort(keys), repeats),
        )
    )

    # sitl/lidar.py: gather the returned rays' directions
    directions = rng.normal(size=(SCAN_POINTS, 3))
    mask = rng.random(SCAN_POINTS) < 0.6
    index = np.flatnonzero(mask)
    assert np.array_equal(directions.take(index, axis=0), directions[mask])
    rows.append(
        (
            "rows of the returned rays (`sitl/lidar.py`)",
            "take(flatnonzero(mask))",
            median_us(lambda: directions.take(np.flatnonzero(mask), axis=0), repeats),
            "directions[mask]",
            median_us(lambda: directions[mask], repeats),
        )
    )

    # sitl/world.py: the ground's hit distance of the rays that point down
    dz = directions[:, 2]
    height = 2.0
    down = np.flatnonzero(dz > 0.0)
    out = np.full(SCAN_POINTS, np.inf)
    np.divide(height, dz, out=out, where=dz > 0.0)
    assert np.array_equal(out[down], height / dz.take(down))
    rows.append(
        (
            "ground distance of the downward rays (`sitl/world.py`)",
            "take() of those rays, then divide",
            median_us(lambda: height / dz.take(np.flatnonzero(dz > 0.0)), repeats),
            "np.divide(..., where=dz > 0) over all rays",
            median_us(lambda: np.divide(height, dz, out=out, where=dz > 0.0), repeats),
        )
    )

    # sitl/control.py: the cross product of one pair of 3-vectors, 250 times a simulated second
    a, b = rng.normal(size=3), rng.normal(size=3)
    assert np.allclose(cross3(a, b), np.cross(a, b))
    rows.append(
        (
            "cross product of one pair (`sitl/control.py`)",
            "cross3 (three products by hand)",
            median_us(lambda: cross3(a, b), repeats * 10),
            "np.cross",
            median_us(lambda: np.cross(a, b), repeats * 10),
        )
    )

    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, numpy {np.__version__}\n")
    print("| what | the code's form | µs | the alternative | µs | alternative / code |")
    print("| --- | --- | --- | --- | --- | --- |")
    for what, ours, t_ours, theirs, t_theirs in rows:
        print(f"| {what} | {ours} | {t_ours:.1f} | {theirs} | {t_theirs:.1f} | {t_theirs / t_ours:.1f} |")


if __name__ == "__main__":
    main()
