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
(tens of milliseconds per kernel). Compiling is done for each signature a kernel is called with (the
dtypes and layouts of its arrays), at the first call with it: a signature first met in flight would
stall a control step for up to a second (compiling) or tens of milliseconds (loading). So:

- every kernel is registered here (`KERNELS`), and `policies.brain.warm_up` calls each one with every
  signature the decision core gives it in flight, before the flight process arms (`make install` runs it
  once, so that the cache is full from the first flight on);
- `signature_count()` is cheap (a sum over the registry): the flight loop compares it after every step
  with its value after warming and logs any kernel compiled in flight (`compiled_in_flight`);
- `sealed()` turns compiling off (numba's `disable_compile`): a call with a signature not compiled yet
  raises TypeError instead of compiling. The tests fly whole missions sealed, so that a signature that
  warming misses fails a test rather than a first flight.

Deterministic: no parallel loops, no fast-math (no reassociation, no fused multiply-add), numpy's error
model (a division by zero gives inf or nan, as in numpy, instead of raising).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import numba
from numba.core.dispatcher import Dispatcher

_njit = numba.njit(cache=True, nogil=True, error_model="numpy")

KERNELS: list[Dispatcher] = []  # every kernel built with `jit`, in import order


def jit(function) -> Dispatcher:
    """`@jit`: compile `function` with numba (cached, nogil, numpy's error model) and register it."""
    kernel = _njit(function)
    KERNELS.append(kernel)
    return kernel


def kernel_name(kernel: Dispatcher) -> str:
    return f"{kernel.py_func.__module__}.{kernel.py_func.__qualname__}"


def signature_count() -> int:
    """How many (kernel, signature) pairs are compiled or loaded in this process."""
    return sum(len(kernel.overloads) for kernel in KERNELS)


def signatures() -> dict[str, list[str]]:
    """Each registered kernel's compiled signatures, by name (for messages and the log)."""
    return {kernel_name(k): [str(s) for s in k.signatures] for k in KERNELS}


def uncompiled() -> list[str]:
    """The registered kernels that have no compiled signature yet."""
    return [kernel_name(k) for k in KERNELS if not k.overloads]


class CompiledWhileSealed(AssertionError):
    """A kernel with no compiled signature when `sealed()` began was compiled within it."""


@contextlib.contextmanager
def sealed() -> Iterator[None]:
    """Within it, no kernel compiles: a call with a signature not compiled yet raises TypeError ("No
    matching definition"). numba cannot turn compiling off for a kernel with no signature at all (a helper
    that only other kernels call, compiled into them): such a kernel that is compiled within the block
    raises CompiledWhileSealed at its end. Compiling is turned back on at the end."""
    closed = [kernel for kernel in KERNELS if kernel.overloads]
    open_ = [kernel for kernel in KERNELS if not kernel.overloads]
    for kernel in closed:
        kernel.disable_compile(True)
    try:
        yield
    finally:
        for kernel in closed:
            kernel.disable_compile(False)
    compiled = [kernel_name(kernel) for kernel in open_ if kernel.overloads]
    if compiled:
        raise CompiledWhileSealed(f"compiled while sealed: {', '.join(compiled)}")
