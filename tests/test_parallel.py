"""sitl.harness.parallel's local process pool and mission bundles (the distributed bench issue): real
worker processes (spawn), real failures in them; and a mission with a mesh carried as bytes and flown
from another folder."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from flight.mission import Mesh, load_mission
from sitl.harness.parallel import MissionBundle, ProcessPool, WorkerError, default_jobs
from sitl.world import World
from tests.conftest import REPO
from tests.sitl_support.harness import process_alive


class Squarer:
    """A worker: its payload is an offset; run(x) = x * x + offset, with the worker's pid."""

    def __init__(self, payload):
        self.offset = payload
        self.built_at = time.monotonic()

    def run(self, item):
        if item == "raise":
            raise ValueError("an item that fails")
        if item == "die":
            os._exit(3)
        if item == "sleep":
            time.sleep(60)
        return item * item + self.offset, os.getpid(), self.built_at


class Broken:
    def __init__(self, payload):
        raise RuntimeError("no worker today")


def test_the_pool_runs_every_item_once_on_its_workers_each_built_once():
    with ProcessPool(2, Squarer, 10) as pool:
        got = dict(pool.map_unordered(range(20)))
        again = dict(pool.map_unordered(range(3)))
    assert sorted(got) == list(range(20))
    assert [got[i][0] for i in range(20)] == [i * i + 10 for i in range(20)]
    pids = {v[1] for v in got.values()} | {v[1] for v in again.values()}
    assert pids <= {p.pid for p in pool._processes} and os.getpid() not in pids
    # each worker was built once: one build time per process, across both maps
    builds = {(v[1], v[2]) for v in [*got.values(), *again.values()]}
    assert len(builds) == len(pids)
    assert all(not p.is_alive() for p in pool._processes)  # closed: the workers are gone


def test_a_failing_item_fails_the_map_with_its_traceback():
    with pytest.raises(WorkerError, match="an item that fails"), ProcessPool(2, Squarer, 0) as pool:
        dict(pool.map_unordered([1, "raise", 2]))
    assert all(not p.is_alive() for p in pool._processes)


def test_a_worker_that_dies_fails_the_map_with_its_exit_status_instead_of_hanging():
    start = time.monotonic()
    with pytest.raises(WorkerError, match="exit status 3"), ProcessPool(1, Squarer, 0) as pool:
        dict(pool.map_unordered([1, "die", 2]))
    assert time.monotonic() - start < 30.0
    assert all(not p.is_alive() for p in pool._processes)


def test_a_worker_that_cannot_be_built_is_reported():
    with pytest.raises(WorkerError, match="no worker today"), ProcessPool(1, Broken, 0) as pool:
        dict(pool.map_unordered([1]))


def test_terminating_stops_workers_in_the_middle_of_an_item():
    pool = ProcessPool(2, Squarer, 0)
    results = pool.map_unordered([1, "sleep", "sleep"])
    assert next(results)[1][0] == 1  # queued and started: the other items are asleep in the workers
    time.sleep(0.5)
    start = time.monotonic()
    pool.close(terminate=True)
    assert time.monotonic() - start < 10.0
    assert all(not p.is_alive() for p in pool._processes)
    del results


def test_bad_job_counts_are_refused_and_the_default_is_the_cores():
    with pytest.raises(ValueError, match="jobs must be >= 1"):
        ProcessPool(0, Squarer, 0)
    assert default_jobs() == len(os.sched_getaffinity(0))


def test_a_mesh_mission_travels_as_bytes_and_builds_the_same_world_elsewhere(tmp_path):
    mission = load_mission(REPO / "missions" / "warehouse.yaml")
    meshes = [o for o in mission.obstacles if isinstance(o, Mesh)]
    assert meshes, "warehouse.yaml is the mesh mission this test needs"
    bundle = MissionBundle.of(mission)
    assert len(bundle.uses) == len(meshes)
    distinct = {mission.mesh_path(o).resolve() for o in meshes}
    assert len(bundle.files) == len(distinct)  # a file that several obstacles place travels once
    assert bundle.bytes == sum(p.stat().st_size for p in distinct)
    for (index, n), o in zip(bundle.uses, meshes, strict=True):
        assert mission.obstacles[index] == o and bundle.files[n][1] == mission.mesh_path(o).read_bytes()

    elsewhere = tmp_path / "worker"
    elsewhere.mkdir()
    unpacked = bundle.unpack(elsewhere)
    for o in unpacked.obstacles:
        if isinstance(o, Mesh):
            assert unpacked.mesh_path(o).parent == elsewhere
    points = np.random.default_rng(0).uniform([-2, -8, -4], [30, 8, -0.2], (500, 3))
    here, there = World.from_mission(mission), World.from_mission(unpacked)
    assert np.array_equal(here.clearance(points), there.clearance(points))
    plain = MissionBundle.of(load_mission(REPO / "missions" / "five_obstacles.yaml"))
    assert plain.files == plain.uses == () and plain.unpack(elsewhere) is plain.mission


PARENT = """
import sys
from sitl.harness.parallel import ProcessPool
from tests.test_parallel import Squarer
if __name__ == "__main__":
    pool = ProcessPool(2, Squarer, 0)
    results = pool.map_unordered([1, "sleep", "sleep"])
    next(results)
    print(" ".join(str(p.pid) for p in pool._processes), flush=True)
    sys.stdin.read()
"""


def test_workers_do_not_outlive_a_killed_bench(tmp_path):
    import signal
    import subprocess
    import sys

    script = tmp_path / "parent.py"
    script.write_text(PARENT)
    parent = subprocess.Popen(
        [sys.executable, str(script)],
        cwd=REPO,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    pids = [int(x) for x in parent.stdout.readline().split()]
    assert len(pids) == 2 and all(os.path.exists(f"/proc/{p}") for p in pids)
    parent.send_signal(signal.SIGKILL)  # no cleanup of its own at all
    parent.wait(10)
    deadline = time.monotonic() + 10
    while any(process_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(process_alive(p) for p in pids)


def test_stop_on_signals_turns_sigterm_into_an_interrupt_and_restores_the_handlers():
    import signal

    from sitl.harness.parallel import stop_on_signals

    before = (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM))
    with stop_on_signals():
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler raises here, at once
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before
