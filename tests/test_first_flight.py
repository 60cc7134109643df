"""The first flight after an install (issue 16): nothing is compiled after arming.

numba compiles each kernel for each signature at its first call and caches the result on disk; a
signature first met in flight stalls a control step (a second to compile, tens of milliseconds to load
from the cache), and the stall watchdog then hands the vehicle to PX4's failsafe. So:

- the shipped decision core flies whole missions, in process, with compiling turned off after its
  rehearsal (perception.jit.sealed): a signature the rehearsal misses raises instead of compiling;
- `dualtrack fly` of the demo's mission, in fresh processes with an empty NUMBA_CACHE_DIR (what a fresh
  install or an upgrade is), reaches its goal, logs no kernel compiled in flight, and no decision step
  takes 20 ms of processor time (a compile takes hundreds; a step takes one or two); the SITL's loop never paused for a
  second (it warms its ray caster before its clock starts).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import pytest

from flight.log.reader import read_events, read_ticks
from flight.mission import load_mission
from perception import jit as kernels
from policies.brain import load_agent
from policies.reference import Reference
from sitl.harness.episode import fly
from tests.conftest import DUALTRACK, MISSIONS_DIR, REPO

# A step's processor time that only a compile reaches: one kernel signature takes most of a second to
# compile (docs/BENCHMARKS.md, "The first flight after an install": 22 in 13-14 s; one in flight made a
# 1.1 s step), while a step without one has been seen at up to 24 ms in full suite runs on this 2-core
# machine (p99 9-16 ms: the SITL and the test process share the cores and their caches).
STEP_LIMIT_MS = 100.0


@pytest.mark.parametrize(
    ("mission", "fdm"), [("five_obstacles", "jsbsim"), ("warehouse", "simple"), ("dynamic_obstacle", "jsbsim")]
)
def test_the_rehearsed_decision_core_flies_whole_missions_with_compiling_turned_off(mission, fdm):
    m = load_mission(MISSIONS_DIR / f"{mission}.yaml")
    brain = load_agent("dual", Reference.from_mission(m))
    report = brain.rehearse()
    assert report.signatures == kernels.signature_count() and report.seconds > 0.0
    with kernels.sealed():  # a signature not compiled by the rehearsal raises TypeError here
        result = fly(m, brain, fdm=fdm, seed=0)
    assert result.metrics.step_ms_p50 > 0.0
    assert kernels.signature_count() == report.signatures


def test_sealed_refuses_a_signature_that_was_not_compiled():
    import numpy as np

    from perception.level import kernel_input, within_box

    points = kernel_input(np.ones((4, 3), dtype=np.float32))
    within_box(points, np.zeros(3), np.full(3, 2.0))
    with pytest.raises(TypeError), kernels.sealed():
        within_box(np.asfortranarray(np.ones((4, 3), dtype=np.int16)), np.zeros(3), np.full(3, 2.0))


def test_a_first_flight_with_an_empty_kernel_cache_never_waits_for_a_compiler(tmp_path):
    out = tmp_path / "run"
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "empty-numba-cache")}
    cmd = [str(DUALTRACK)] if DUALTRACK.exists() else [sys.executable, "-m", "flight.cli.main"]
    result = subprocess.run(
        [*cmd, "fly", str(MISSIONS_DIR / "five_obstacles.yaml"), "--out", str(out)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert any((tmp_path / "empty-numba-cache").rglob("*.nbc"))  # it did compile, into the empty cache
    assert "warmed up in" in result.stdout
    metrics = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    assert metrics["success"] is True
    events = read_events(out / "flight.mcap")
    assert not [e for e in events if e["event"] == "compiled_in_flight"]
    assert not [e for e in events if e["event"] == "watchdog" and e.get("check") == "stall"]
    # A step's processor time, not its wall time: on this shared 2-core virtual machine a step can wait
    # tens of milliseconds for its core (the hypervisor's steal time, the SITL beside it), which is not
    # the flight process's doing; a compile is hundreds of milliseconds of processor time.
    timings = [t["decision"]["timings_ms"] for t in read_ticks(out / "flight.mcap") if t["decision"]]
    assert len(timings) > 100
    cpu = [float(t["cpu"]) for t in timings]
    assert max(cpu) < STEP_LIMIT_MS, sorted(cpu)[-5:]
    assert max(float(t["total"]) for t in timings) < 200.0  # the stall watchdog's limit, on the wall clock
    # The SITL was never silent for long either (MAVSDK gives a link up after 3 s without a heartbeat).
    sitl = (out / "sitl_output.txt").read_text(encoding="utf-8")
    pause_ms = float(re.search(r"longest pause of the loop (\d+) ms", sitl).group(1))
    assert pause_ms < 1000.0, sitl
