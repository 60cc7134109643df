"""`dualtrack bench --jobs N` and `--ray` (the distributed bench issue): the same runs spread over local
worker processes, a Ray instance started by the bench (`--ray local`) and a running Ray head on loopback
(`ray start --head`, joined by its address), each giving the serial bench's JSON, field for field and
bit for bit but for the timings; Ctrl-C stops every worker and writes what finished, in order.

Real parts throughout: the command line in a subprocess, spawned worker processes, a real Ray (the
`[cluster]` extra), the shipped policies, a mesh mission (whose mesh travels as bytes)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sitl.harness.bench import TIMING_KEYS
from tests.conftest import REPO
from tests.sitl_support.harness import process_alive

DUALTRACK = str(Path(sys.executable).parent / "dualtrack")
RAY = str(Path(sys.executable).parent / "ray")
MISSIONS = [str(REPO / "missions" / f"{name}.yaml") for name in ("five_obstacles", "warehouse", "dynamic_obstacle")]
BENCH = [*MISSIONS, "--agents", "dual,apf", "--seeds", "2", "--fdm", "simple"]
EXTRA_TIMINGS = ("wall_s", "realtime_factor")


def bench(tmp_path: Path, name: str, *options: str, args=BENCH, timeout=600) -> dict:
    out = tmp_path / f"{name}.json"
    proc = subprocess.run(
        [DUALTRACK, "bench", *args, "--json", str(out), "--no-progress", *options],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(out.read_text())


def without_timings(result: dict) -> dict:
    return {
        "runs": [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in result["runs"]],
        "extra": [{k: v for k, v in e.items() if k not in EXTRA_TIMINGS} for e in result["extra"]],
        **{k: v for k, v in result.items() if k not in ("runs", "extra")},
    }


@pytest.fixture(scope="module")
def serial(tmp_path_factory) -> dict:
    return bench(tmp_path_factory.mktemp("serial"), "serial", "--jobs", "1")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_worker_processes_give_the_serial_bench_bit_for_bit(tmp_path, serial):
    assert len(serial["runs"]) == 3 * 2 * 2
    parallel = bench(tmp_path, "jobs2", "--jobs", "2")
    assert without_timings(parallel) == without_timings(serial)
    # and by default (one worker per core) too
    default = bench(tmp_path, "default")
    assert without_timings(default) == without_timings(serial)


def test_a_ray_instance_started_by_the_bench_gives_the_serial_bench(tmp_path, serial):
    ray_result = bench(tmp_path, "ray", "--ray", "local", "--jobs", "2")
    assert without_timings(ray_result) == without_timings(serial)


def test_a_running_ray_head_on_loopback_is_joined_by_its_address(tmp_path, serial):
    port = free_port()
    head = subprocess.Popen(
        [
            RAY,
            "start",
            "--head",
            "--block",
            "--node-ip-address=127.0.0.1",
            f"--port={port}",
            "--num-cpus=2",
            "--include-dashboard=false",
            "--disable-usage-stats",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
        env={**os.environ, "RAY_USAGE_STATS_ENABLED": "0"},
    )
    try:
        # One mission from the serial set: its runs are the serial bench's first four.
        args = [MISSIONS[0], "--agents", "dual,apf", "--seeds", "2", "--fdm", "simple"]
        deadline = time.monotonic() + 120
        while True:  # the head takes a few seconds to come up
            try:
                got = bench(tmp_path, "head", "--ray", f"127.0.0.1:{port}", args=args)
                break
            except AssertionError:
                if time.monotonic() > deadline or head.poll() is not None:
                    raise
                time.sleep(2)
    finally:
        os.killpg(head.pid, signal.SIGTERM)
        try:
            head.wait(60)
        except subprocess.TimeoutExpired:
            os.killpg(head.pid, signal.SIGKILL)
            head.wait(10)
    first = without_timings(serial)
    assert without_timings(got) == {"runs": first["runs"][:4], "extra": first["extra"][:4]}


def children(pid: int) -> set[int]:
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            return {int(x) for x in f.read().split()}
    except FileNotFoundError:
        return set()


def test_ctrl_c_stops_every_worker_and_writes_the_runs_that_finished_in_order(tmp_path, serial):
    out = tmp_path / "cut.json"
    # Started as a non-interactive shell starts a background job: with SIGINT ignored, which Python then
    # keeps ignoring unless the bench sets its own handler (it does: sitl.harness.parallel.stop_on_signals).
    command = [DUALTRACK, "bench", *BENCH, "--json", str(out), "--jobs", "2", "--report", str(tmp_path / "report")]
    proc = subprocess.Popen(
        ["sh", "-c", 'trap "" INT; exec "$@"', "sh", *command],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    workers: set[int] = set()
    finished = 0
    while finished < 3:  # the progress lines of a bench whose stderr is not a terminal
        line = proc.stderr.readline()
        assert line, f"the bench ended early: {proc.wait()}"
        workers |= children(proc.pid)
        finished += line.startswith("bench: ")
    os.killpg(proc.pid, signal.SIGINT)  # as a terminal's Ctrl-C: to the bench and its workers
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "interrupted" in stderr
    # the report compares agents on the missions all of whose runs finished, if any did
    assert (tmp_path / "report" / "results.md").is_file() or "no mission has all its runs finished" in stderr
    deadline = time.monotonic() + 10  # the resource tracker, a child too, exits just after the bench
    while any(process_alive(pid) for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert workers and not any(process_alive(pid) for pid in workers)

    cut = json.loads(out.read_text())
    assert cut["interrupted"]["planned_runs"] == 12
    k = cut["interrupted"]["finished_runs"]
    assert 3 <= k < 12 and len(cut["runs"]) == k
    # what finished is the serial bench's, in the bench's order (workers finish runs out of order)
    full = without_timings(serial)
    index = {(r["mission"], r["agent"], r["seed"]): i for i, r in enumerate(full["runs"])}
    got = without_timings(cut)
    positions = [index[(r["mission"], r["agent"], r["seed"])] for r in got["runs"]]
    assert positions == sorted(positions)
    assert got["runs"] == [full["runs"][i] for i in positions]
    assert got["extra"] == [full["extra"][i] for i in positions]


def test_bad_worker_options_are_refused_before_anything_flies(tmp_path):
    for options, message in (
        (["--jobs", "0"], "--jobs must be an integer >= 1"),
        (["--ray", "auto", "--jobs", "2"], "--jobs sets the CPUs of a Ray instance started here"),
        (["--ray", " "], "--ray is empty"),
        (["--ray", "ray://127.0.0.1:10001"], "Ray Client (ray://) is not supported"),
    ):
        proc = subprocess.run(
            [DUALTRACK, "bench", MISSIONS[0], *options], cwd=tmp_path, capture_output=True, text=True, timeout=120
        )
        assert proc.returncode == 2, (options, proc.stderr)
        assert message in proc.stderr
