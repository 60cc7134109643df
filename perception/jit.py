"""Compiled inner loops: the one decorator the per-point kernels of perception and the guard use.

A full LiDAR scan is 21,600 points and `Brain.step` has 3 ms for it (docs/BENCHMARKS.md). numpy runs
each operation as its own pass over the scan, with a temporary array each; the kernels here make one
pass that does all of a stage's arithmetic per point, compiled by numba. Each kernel does, per point,
the operations of the plain numpy expression quoted beside it, in the same order, so that it gives the
same bits; where numpy calls a vectorised transcendental (arctan2), the kernel compares against
precomputed bin edges instead, which can move a point that lies within rounding of an edge (a few
1e-16 rad) to the neighbouring cell, and nothing else.

The compiled code is cached on disk (numba's `cache=True`: `__pycache__` beside the source, or
`NUMBA_CACHE_DIR`), so only the first process after an install compiles (seconds); later ones load it
(tens of milliseconds per kernel). `warm_up` runs every kernel once on a tiny scan: the flight process
calls it (through `Brain`) before it arms, so that no step ever waits for a compiler.

Deterministic: no parallel loops, no fast-math (no reassociation, no fused multiply-add), numpy's error
model (a division by zero gives inf or nan, as in numpy, instead of raising).
"""

from __future__ import annotations

import numba

jit = numba.njit(cache=True, nogil=True, error_model="numpy")
