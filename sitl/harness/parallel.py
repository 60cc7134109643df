"""Work spread over local worker processes or Ray tasks: the bench's runs (`dualtrack bench --jobs N`,
`--ray ADDRESS|local|auto`) and the training sweeps (`dualtrack train KIND --seeds ...`).

Two executors with one interface, `map_unordered(items)`: an iterator of `(index, result)` as the items
finish, in whatever order they finish; the caller puts them back in order.

- `ProcessPool(jobs, worker, payload)`: N processes started with `spawn` (nothing inherited from the
  caller's threads: onnxruntime, Open3D and numba are safe to start fresh), each building its `worker`
  from the payload once (a warmed worker: policies loaded, kernels compiled or loaded from numba's cache,
  Worlds cached) and then taking items from a queue. The workers ignore SIGINT: on Ctrl-C the caller
  stops them (`close(terminate=True)`). A worker that dies (killed, out of memory) fails the map with the
  exit status, never a hang.
- `RayPool(address, worker, payload)`: the same items as Ray tasks (`ray` is an optional dependency: the
  `[cluster]` extra), on a Ray instance started here (`local`, stopped at the end; Ray 2.61 binds its
  services to every interface whatever address it is asked for, so the instance requires Ray's token:
  RAY_AUTH_MODE=token unless set otherwise; docs/cluster.md) or on a running cluster this machine is a
  node of (`auto`, or the head's `HOST:PORT`; Ray Client's `ray://` is refused). The payload goes into
  Ray's object store once, as bytes and plain values (no shared filesystem is assumed: mission meshes and
  policy files travel inside it); each Ray worker process builds its worker from it once and keeps it for
  the tasks that follow. The workers need dualtrack installed (docs/cluster.md).

A worker is a class `cls(payload)` with a method `run(item) -> result`; payload, items and results must be
picklable. `BenchMissionBundle` carries a mission with the bytes of its mesh files.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import queue
import signal
import tempfile
import threading
import traceback
import uuid
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flight.mission import Mesh, Mission

RAY_LOCAL_HOST = "127.0.0.1"  # the address a Ray instance started here is asked to use (docs/cluster.md)
RAY_OBJECT_STORE_BYTES = 512 << 20  # a local instance's object store: payloads are small, results smaller
RAY_NOT_INSTALLED = "ray is not installed: pip install 'dualtrack[cluster]' (docs/cluster.md)"
POLL_S = 0.2  # how often a waiting map looks for dead workers
# A worker is one of one per core: its numerical libraries take one thread each (BLAS and OpenMP pools
# would otherwise start one thread per core in every worker and fight over the cores). Set in a worker's
# environment before it starts; Open3D's ray casting is told per call (sitl.world.use_one_thread).
ONE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


class WorkerError(RuntimeError):
    """An item failed in a worker (its traceback in the message), or a worker process died."""


@contextlib.contextmanager
def stop_on_signals():
    """While it is entered, SIGINT (Ctrl-C) and SIGTERM (a service manager's or a CI runner's stop) stop a
    bench or a sweep: KeyboardInterrupt, so that the workers are stopped and what finished is written. SIGINT
    is set too, because a process started in the background by a non-interactive shell begins with SIGINT
    ignored, and Python then raises no KeyboardInterrupt for it. The previous handlers come back on exit.
    Outside the main thread (where handlers cannot be set) it does nothing."""

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    for sig in previous:
        signal.signal(sig, interrupt)
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler if handler is not None else signal.SIG_DFL)


def default_jobs() -> int:
    """One worker per core this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


# ---------------------------------------------------------------------------------------------------
# Missions that travel


@dataclass(frozen=True)
class MissionBundle:
    """A mission with its mesh files' bytes: `mission` as validated (its mesh obstacles name files on the
    machine that read it), `files` the bytes of each distinct mesh file once (suffix, bytes), and `uses`
    one (obstacle index, index into files) per mesh obstacle."""

    mission: Mission
    files: tuple[tuple[str, bytes], ...]
    uses: tuple[tuple[int, int], ...]

    @classmethod
    def of(cls, mission: Mission) -> MissionBundle:
        """Read the mission's mesh files, each once (their sizes were bounded when the mission was loaded)."""
        numbers: dict[Path, int] = {}
        files: list[tuple[str, bytes]] = []
        uses: list[tuple[int, int]] = []
        for i, o in enumerate(mission.obstacles):
            if not isinstance(o, Mesh):
                continue
            path = mission.mesh_path(o).resolve()
            if path not in numbers:
                numbers[path] = len(files)
                files.append((path.suffix.lower(), path.read_bytes()))
            uses.append((i, numbers[path]))
        return cls(mission, tuple(files), tuple(uses))

    @property
    def bytes(self) -> int:
        """The mesh bytes it carries."""
        return sum(len(data) for _, data in self.files)

    def unpack(self, folder: Path) -> Mission:
        """The mission on this machine: each mesh file written into `folder` once and its obstacles pointed
        at it."""
        if not self.uses:
            return self.mission
        paths = []
        for n, (suffix, data) in enumerate(self.files):
            path = folder / f"{self.mission.name}-mesh-{n}{suffix}"
            path.write_bytes(data)
            paths.append(path)
        obstacles = list(self.mission.obstacles)
        for index, n in self.uses:
            obstacles[index] = obstacles[index].model_copy(update={"file": str(paths[n])})
        return self.mission.model_copy(update={"obstacles": obstacles, "base_dir": folder})


def scratch_folder(prefix: str) -> Path:
    """A private temporary folder of this process, removed at its exit."""
    handle = tempfile.TemporaryDirectory(prefix=prefix)
    _SCRATCH.append(handle)  # kept alive (and cleaned up) with the process
    return Path(handle.name)


_SCRATCH: list[tempfile.TemporaryDirectory] = []


# ---------------------------------------------------------------------------------------------------
# Local processes


def _exit_with_parent(parent_pid: int) -> None:
    """Linux: this process is killed when the process that started it dies (even by SIGKILL), so that no
    worker outlives its bench; and if that happened before this was set (while this one started), it
    exits now. Elsewhere a worker notices at its next read from the queue (EOF)."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent_pid:
        os._exit(1)


def _process_main(worker_cls, payload, tasks, results, parent_pid: int) -> None:
    """A worker process: build the worker once, then run items until the None sentinel."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the caller's to handle: it stops us
    _exit_with_parent(parent_pid)
    try:
        worker = worker_cls(payload)
    except BaseException:  # reported to the caller, who fails the map
        results.put(("init_error", -1, traceback.format_exc()))
        return
    while True:
        item = tasks.get()
        if item is None:
            return
        index, value = item
        try:
            results.put(("ok", index, worker.run(value)))
        except BaseException:  # one item failed; the caller decides
            results.put(("error", index, traceback.format_exc()))


class ProcessPool:
    """`jobs` local worker processes (see the module docstring). Use as a context manager, or close()."""

    def __init__(self, jobs: int, worker_cls: type, payload: Any):
        if jobs < 1:
            raise ValueError(f"jobs must be >= 1, got {jobs}")
        context = multiprocessing.get_context("spawn")
        self._tasks = context.Queue()
        self._results = context.Queue()
        self._processes = [
            context.Process(
                target=_process_main,
                args=(worker_cls, payload, self._tasks, self._results, os.getpid()),
                name=f"dualtrack-worker-{i}",
                daemon=True,
            )
            for i in range(jobs)
        ]
        # Started with SIGINT ignored, which the children keep through their exec and start-up (Python leaves
        # an ignored SIGINT ignored): a Ctrl-C while they import is the caller's too, not a traceback each.
        main_thread = threading.current_thread() is threading.main_thread()
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main_thread else None
        saved = {k: os.environ.get(k) for k in ONE_THREAD_ENV}
        os.environ.update(ONE_THREAD_ENV)  # what a spawned child starts with
        try:
            for p in self._processes:
                p.start()
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
            if main_thread:
                signal.signal(signal.SIGINT, previous if previous is not None else signal.SIG_DFL)
        self._closed = False

    @property
    def jobs(self) -> int:
        return len(self._processes)

    def map_unordered(self, items: Iterable[Any]) -> Iterator[tuple[int, Any]]:
        """(index, result) of each item as it finishes. WorkerError when an item raised or a worker died."""
        yield from self.results(self.submit(items))

    def submit(self, items: Iterable[Any]) -> int:
        """Queue items (indexed from 0 in this call) without waiting; the count queued, for `results`. With
        one worker, items run, and their results come back, in the order submitted."""
        pending = 0
        for index, item in enumerate(items):
            self._tasks.put((index, item))
            pending += 1
        return pending

    def results(self, pending: int) -> Iterator[tuple[int, Any]]:
        """(index, result) of the next `pending` items to finish (see `submit`); WorkerError as map_unordered."""
        while pending:
            try:
                kind, index, value = self._results.get(timeout=POLL_S)
            except queue.Empty:
                dead = [p for p in self._processes if p.exitcode is not None]
                if dead:
                    codes = ", ".join(f"{p.name} exit status {p.exitcode}" for p in dead)
                    raise WorkerError(f"a worker process died with {pending} items unfinished: {codes}") from None
                continue
            if kind != "ok":
                where = "starting a worker" if kind == "init_error" else f"item {index}"
                raise WorkerError(f"{where} failed in a worker process:\n{value}")
            pending -= 1
            yield index, value

    def close(self, terminate: bool = False) -> None:
        """Stop the workers: at once (terminate) or after the items queued (the sentinel)."""
        if self._closed:
            return
        self._closed = True
        if not terminate:
            for _ in self._processes:
                self._tasks.put(None)
        for p in self._processes:
            if terminate:
                p.terminate()
            p.join(timeout=None if not terminate else 5.0)
            if p.is_alive():
                p.kill()
                p.join()
        self._tasks.cancel_join_thread()
        self._results.cancel_join_thread()
        self._tasks.close()
        self._results.close()

    def __enter__(self) -> ProcessPool:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(terminate=exc_type is not None)


# ---------------------------------------------------------------------------------------------------
# Ray


def import_ray():
    """The ray module, or WorkerError naming the extra to install."""
    try:
        import ray
    except ImportError:
        raise WorkerError(RAY_NOT_INSTALLED) from None
    return ray


_RAY_WORKERS: dict[str, Any] = {}  # in a Ray worker process: payload key -> the worker built from it


def _ray_run(worker_cls, key: str, payload_box: list, index: int, item: Any) -> tuple[int, Any]:
    """A Ray task: the worker of this payload (built at the first task this process runs), then the item.
    payload_box: [ObjectRef], so that Ray does not fetch the payload for every task."""
    worker = _RAY_WORKERS.get(key)
    if worker is None:
        ray = import_ray()
        worker = worker_cls(ray.get(payload_box[0]))
        _RAY_WORKERS.clear()  # one payload at a time: a finished bench's worlds are not kept
        _RAY_WORKERS[key] = worker
    return index, worker.run(item)


class RayPool:
    """The items as Ray tasks (see the module docstring). address: "local" (a new instance here, asked for
    127.0.0.1, with `jobs` CPUs: default one per core), "auto" (the cluster this machine belongs to) or a
    head's HOST:PORT (this machine a node of its cluster). Use as a context manager, or close()."""

    def __init__(self, address: str, worker_cls: type, payload: Any, jobs: int | None = None):
        if address.startswith("ray://"):
            raise WorkerError(
                "Ray Client (ray://) is not supported: run dualtrack on a node of the cluster, with --ray auto "
                "or the head's HOST:PORT (docs/cluster.md)"
            )
        ray = import_ray()
        self._ray = ray
        self._worker_cls = worker_cls
        self._refs: list = []
        kwargs: dict[str, Any] = {
            "log_to_driver": False,
            "logging_level": "ERROR",
            "runtime_env": {"env_vars": dict(ONE_THREAD_ENV)},
        }
        if address == "local":
            # Ray 2.61 binds its services to every interface, whatever node address it is given: an instance
            # started here requires Ray's token (made once, ~/.ray/auth_token, mode 600), unless the user
            # chose otherwise with RAY_AUTH_MODE (docs/cluster.md).
            os.environ.setdefault("RAY_AUTH_MODE", "token")
            kwargs.update(
                address="local",
                num_cpus=jobs or default_jobs(),
                include_dashboard=False,
                object_store_memory=RAY_OBJECT_STORE_BYTES,
                _node_ip_address=RAY_LOCAL_HOST,
            )
        else:
            kwargs.update(address=address)
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # nothing leaves the machine
        try:
            ray.init(**kwargs)
        except Exception as exc:  # ConnectionError, RuntimeError, ValueError: a bad or unreachable address
            raise WorkerError(f"cannot start or join Ray at {address!r}: {exc}") from exc
        self.address = address
        self.cpus = int(ray.cluster_resources().get("CPU", 0))
        self._key = uuid.uuid4().hex
        self._payload_box = [ray.put(payload)]
        self._task = ray.remote(num_cpus=1, max_retries=0)(_ray_run)
        self._closed = False

    @property
    def jobs(self) -> int:
        return self.cpus

    def home_actor(self, cls: type, *args: Any):
        """An actor `cls(*args)` on this machine (the node of the caller), for what must come home."""
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        node = self._ray.get_runtime_context().get_node_id()
        strategy = NodeAffinitySchedulingStrategy(node_id=node, soft=False)
        return self._ray.remote(num_cpus=0)(cls).options(scheduling_strategy=strategy).remote(*args)

    def map_unordered(self, items: Iterable[Any]) -> Iterator[tuple[int, Any]]:
        """(index, result) of each item as it finishes. WorkerError when a task failed."""
        ray = self._ray
        self._refs = [
            self._task.remote(self._worker_cls, self._key, self._payload_box, index, item)
            for index, item in enumerate(items)
        ]
        waiting = list(self._refs)
        while waiting:
            done, waiting = ray.wait(waiting, num_returns=1, timeout=POLL_S)
            for ref in done:
                try:
                    yield ray.get(ref)
                except ray.exceptions.RayError as exc:
                    raise WorkerError(f"a Ray task failed: {exc}") from exc

    def close(self, terminate: bool = False) -> None:
        """Cancel what has not finished (terminate) and disconnect (a local instance is stopped)."""
        if self._closed:
            return
        self._closed = True
        if terminate:
            for ref in self._refs:
                with contextlib.suppress(Exception):
                    self._ray.cancel(ref, force=True)
        self._ray.shutdown()

    def __enter__(self) -> RayPool:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(terminate=exc_type is not None)


def make_pool(worker_cls: type, payload: Any, jobs: int, ray_address: str | None):
    """A RayPool when ray_address is given (jobs: a local instance's CPUs), else a ProcessPool of `jobs`."""
    if ray_address is not None:
        return RayPool(ray_address, worker_cls, payload, jobs=jobs)
    return ProcessPool(jobs, worker_cls, payload)
