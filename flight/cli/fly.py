"""`dualtrack fly MISSION [--out DIR] [--fdm jsbsim|simple] [--models DIR] [--seed N] [faults]`: fly a
mission end to end on a laptop (DESIGN.md, the second job): the SITL vehicle and the flight process as two
processes, over real MAVLink and the real cloud stream on loopback, then the metrics and a plot.

1. Everything is validated before anything starts: the mission (load_mission), the policies (load_agent),
   the fault options (as `dualtrack sitl` checks them), the output folder (it must not hold a flight
   already). Any of them wrong: a clear message and exit status 2, and no process was started.
2. Two free UDP ports P1 (MAVLink) and P2 (cloud). The SITL starts first:
   `dualtrack sitl MISSION --fdm F --mavlink udpout://127.0.0.1:P1 --cloud udpout://127.0.0.1:P2
   --log DIR/sitl --mavlink-key-file K1 --cloud-key-file K2 --seed N [faults]`, and once it runs, the
   flight process: `python -m flight --mission MISSION --mavlink udpin://127.0.0.1:P1
   --cloud udpin://127.0.0.1:P2 --log DIR --mavlink-key-file K1 --cloud-key-file K2 [--models M]`. K1 and
   K2 are a new MAVLink signing key and cloud key for this flight (flight/keys.py), in a temporary folder
   only this user can read, removed when the flight ends. Each child runs in a session of its own (a
   Ctrl-C at the terminal reaches this process only, which then ends them in order) and gets SIGTERM
   should this process die.
3. The flight process is waited for, within a wall-clock limit from the mission (start-up, the climb,
   the mission's timeout, the landing); past it, it is interrupted (SIGINT: hold and land). When the
   SITL's ground truth reports a crash, the flight is ended at once (a wreck does not land). Then the SITL
   is stopped (SIGINT: it closes its ground-truth log). On every way out (an error, KeyboardInterrupt,
   SIGTERM) both children are ended: SIGINT, then SIGTERM, then SIGKILL, each after a grace period.
4. DIR/metrics.json: DESIGN.md's metrics (sitl.harness.metrics.compute_metrics) from the SITL's ground truth
   (DIR/sitl/truth.csv: the true positions, the crash flag), from the instant the flight process's loop
   reached the mission's start (its "track" phase event, on the vehicle's clock, which is the SITL's) to
   the goal, the crash (the SITL's "crash" event: the run ends there, as the bench's episodes do) or the
   end of tracking; the acting policy of every Brain step (for `switches`) and the step
   times from the logged decisions (DIR/flight.mcap). DIR/trajectory.png: the true path over the world and
   the reference, coloured by the acting policy (sitl.harness.plot.plot_mission). DIR/timeseries.png: the
   command and velocity per axis, the true clearance, the deviation from the reference and who acted
   (policy, guard, governor) over time, a failed run marked where and why (sitl.harness.timeseries).
   A summary is printed.

Exit status: 0 the mission succeeded (the metrics' success: at the goal before the timeout, no collision)
and the flight process exited 0 with no PX4 failsafe; 1 the mission failed (a collision, the timeout, a
failsafe, the flight process exiting non-zero, an interruption); 2 bad input (nothing was started).
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import numpy as np

from flight.exit_codes import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_OK
from flight.keys import new_key, write_key_file

REPO = Path(__file__).resolve().parents[2]
SITL_READY_TIMEOUT_S = 90.0  # the SITL's start-up (imports, JSBSim, the world) on a slow machine
STARTUP_ALLOWANCE_S = 60.0  # the flight process's connect, health and first-cloud waits (10 + 20 + 10 s)
LANDING_ALLOWANCE_S = 90.0  # goal hold, landing (land_timeout_s 60 s) and slack
PLOT_RATE_HZ = 25.0
CRASH_GRACE_S = 3.0  # after a crash, the flight process gets this long after SIGINT before its second signal
FAULT_OPTIONS = (
    ("mavlink_loss", "--mavlink-loss"),
    ("mavlink_delay_ms", "--mavlink-delay-ms"),
    ("cloud_loss", "--cloud-loss"),
    ("cloud_delay_ms", "--cloud-delay-ms"),
)


class _Stop(BaseException):
    """SIGTERM (or SIGHUP) received: unwinds like KeyboardInterrupt, so that every `finally` runs."""


# ---------------------------------------------------------------------------------------------------
# Validation (exit status 2, before anything starts)


class BadInput(ValueError):
    pass


def _free_udp_ports(n: int) -> list[int]:
    """n distinct UDP ports free on loopback now (held together while picked)."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _free_tcp_port() -> int:
    """A TCP port free on loopback now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


TLOG_FILE = "vehicle.tlog"  # the SITL's MAVLink telemetry log (QGroundControl, MAVExplorer)
OUSTER_METADATA_FILE = "ouster-metadata.json"  # `--cloud-transport ouster`: the emulated sensor's metadata
ZENOH_KEY = (
    "dualtrack/lidar/points"  # `--cloud-transport zenoh`'s topic, as zenoh-bridge-ros2dds names /dualtrack/lidar/points
)


def _sitl_fault_args(args: argparse.Namespace) -> list[str]:
    """The SITL's --seed and fault options, as given, validated as `dualtrack sitl` does."""
    from sitl.runner import config_from_args

    probe = argparse.Namespace(**vars(args))
    probe.mavlink, probe.cloud, probe.log = "udpout://127.0.0.1:14540", "udpout://127.0.0.1:15000", None
    if getattr(args, "cloud_transport", "udp") == "zenoh":  # as FlightRun.fly gives it: the transport's own checks
        probe.cloud, probe.zenoh_listen = f"zenoh:{ZENOH_KEY}", ["tcp/127.0.0.1:7447"]
    if getattr(args, "cloud_transport", "udp") == "ouster":
        probe.cloud = "ouster:127.0.0.1:7502"
        probe.ouster_metadata = str(Path(tempfile.gettempdir()) / f"dualtrack-probe-{os.getpid()}-absent.json")
    try:
        config_from_args(probe)
    except ValueError as exc:
        raise BadInput(str(exc)) from exc
    out = ["--seed", str(int(args.seed))]
    for attr, flag in FAULT_OPTIONS:
        value = float(getattr(args, attr))
        if value != 0.0:
            out += [flag, repr(value)]
    if args.wind_mps:
        out += ["--wind-mps", args.wind_mps]
    if args.gusts:
        out.append("--gusts")
    if getattr(args, "sensor", None):
        out += ["--sensor", args.sensor]  # checked with the mission (fly_command)
    return out


def _check_models(mission, models_dir: str | None) -> None:
    from flight.mission import brain_config
    from policies.brain import load_agent
    from policies.reference import Reference
    from policies.runtime import PolicyLoadError

    config = brain_config(mission)
    try:
        load_agent("dual", Reference.from_mission(mission), models_dir, config)
    except PolicyLoadError as exc:
        raise BadInput(f"invalid policy: {exc}") from exc


def _out_dir(args: argparse.Namespace, mission) -> Path:
    from flight.log.schemas import FLIGHT_FILE

    if args.out:
        out = Path(args.out)
    else:
        out = Path("runs") / "fly" / f"{mission.name}-{datetime.now().strftime('%Y%m%d-%H%M%S')}"
    if out.exists() and not out.is_dir():
        raise BadInput(f"--out {out}: exists and is not a folder")
    for name in (FLIGHT_FILE, "metrics.json", "sitl", TLOG_FILE, OUSTER_METADATA_FILE):
        if (out / name).exists() or (out / name).is_symlink():
            raise BadInput(f"--out {out}: already holds a flight ({out / name}); give --out a new folder")
    return out


# ---------------------------------------------------------------------------------------------------
# The two children


def _die_with_parent() -> None:  # in the child, before exec: SIGTERM when the parent dies (Linux)
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    grace_s: float  # how long it may take to stop after SIGINT (the flight process lands)
    sink: object = None  # its output file
    follower: threading.Thread | None = None  # echoes that file to our stdout
    stop_following: threading.Event = field(default_factory=threading.Event)

    def running(self) -> bool:
        return self.proc.poll() is None

    def end(self) -> int | None:
        """SIGINT, then SIGTERM, then SIGKILL, each after a grace period; the exit status."""
        for sig, wait_s in ((signal.SIGINT, self.grace_s), (signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
            if not self.running():
                break
            try:
                self.proc.send_signal(sig)
            except ProcessLookupError:
                break
            try:
                self.proc.wait(wait_s)
            except subprocess.TimeoutExpired:
                print(f"fly: the {self.name} still runs {wait_s:g} s after {sig.name}", file=sys.stderr)
        return self.proc.poll()


def _dualtrack_command() -> list[str]:
    script = Path(sys.executable).parent / "dualtrack"
    return [str(script)] if script.exists() else [sys.executable, "-m", "flight.cli.main"]


def _follow(path: Path, proc: subprocess.Popen, stop: threading.Event) -> None:
    """Echo what a child writes to its output file, as it comes, until it has exited (or `stop`). The child
    writes to the file, not to a pipe of ours: should this process die, its output goes on being written,
    and no print of the flight process can fail on a broken pipe while it lands."""
    with open(path, encoding="utf-8", errors="replace") as f:
        while True:
            chunk = f.read()
            if chunk:
                sys.stdout.write(chunk)
                sys.stdout.flush()
            elif proc.poll() is not None or stop.is_set():
                return
            else:
                time.sleep(0.1)


@dataclass
class FlightRun:
    """One `dualtrack fly`: the validated inputs, the children, and what came out."""

    mission_path: Path
    mission: object
    out: Path
    fdm: str
    models: str | None
    sitl_args: list[str]
    seed: int
    echo: bool = True
    # or "zenoh": the SITL publishes PointCloud2 over zenoh, the flight subscribes; or "ouster": the SITL sends an
    # emulated Ouster's lidar packets, the flight reads them through the Ouster SDK
    cloud_transport: str = "udp"
    sensor: str | None = None  # --sensor: to both processes (the SITL's scan, the decision core's near field)
    children: list[Child] = field(default_factory=list)
    flight_rc: int | None = None
    problems: list[str] = field(default_factory=list)

    @property
    def limit_s(self) -> float:
        start = self.mission.start_ned
        climb_s = 30.0 + 2.0 * float(np.linalg.norm(start - np.array([start[0], start[1], 0.0])))  # flight/loop.py
        return STARTUP_ALLOWANCE_S + climb_s + float(self.mission.timeout_s) + LANDING_ALLOWANCE_S

    def _spawn(self, name: str, cmd: list[str], output: Path, grace_s: float, echo: bool) -> Child:
        sink = open(output, "w", encoding="utf-8")  # noqa: SIM115
        kwargs = {"preexec_fn": _die_with_parent} if sys.platform.startswith("linux") else {}
        proc = subprocess.Popen(
            cmd,
            cwd=REPO,
            stdin=subprocess.DEVNULL,
            stdout=sink,
            stderr=subprocess.STDOUT,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
            start_new_session=True,
            **kwargs,
        )
        child = Child(name, proc, grace_s, sink)
        self.children.append(child)
        if echo and self.echo:
            child.follower = threading.Thread(
                target=_follow, args=(output, proc, child.stop_following), name=f"{name}-output", daemon=True
            )
            child.follower.start()
        return child

    def _end_children(self) -> None:
        """End every child still running, the flight process first (it may still need the vehicle to land)."""
        for child in reversed(self.children):
            try:
                child.end()
            except (KeyboardInterrupt, _Stop):  # a second interrupt: no more grace
                for c in self.children:
                    if c.running():
                        c.proc.kill()
                        c.proc.wait(5)
                raise
        for child in self.children:
            if child.follower is not None:
                child.follower.join(2.0)
                child.stop_following.set()
            child.sink.close()

    def _wait_sitl_ready(self, sitl: Child, output: Path) -> None:
        end = time.monotonic() + SITL_READY_TIMEOUT_S
        while time.monotonic() < end:
            if not sitl.running():
                raise RuntimeError(f"the SITL exited with status {sitl.proc.returncode}:\n{_tail(output)}")
            if "dualtrack sitl:" in output.read_text(encoding="utf-8", errors="replace"):
                return
            time.sleep(0.1)
        raise RuntimeError(f"the SITL did not start within {SITL_READY_TIMEOUT_S:g} s:\n{_tail(output)}")

    def fly(self) -> None:
        """Start both children, wait for the flight process, stop the SITL. Raises RuntimeError when the
        flight could not be flown at all; KeyboardInterrupt and _Stop pass through (after the cleanup)."""
        mavlink_port, cloud_port = _free_udp_ports(2)
        mission = str(self.mission_path.resolve())
        # A fresh pair of keys for this flight only, in a folder only this user can enter, removed after it:
        # the MAVLink link is signed both ways, the cloud stream authenticated (docs/companion.md, Security).
        keys = Path(tempfile.mkdtemp(prefix="dualtrack-keys-"))
        mavlink_key = str(write_key_file(keys / "mavlink.key", new_key()))
        cloud_key = str(write_key_file(keys / "cloud.key", new_key()))
        m = self.mission.sensor.mount
        mount = ",".join(repr(float(v)) for v in (*m.translation_m, *m.rpy_deg))
        if self.cloud_transport == "ouster":
            # An Ouster's lidar packets: no MAC either (flight/cloud_ouster.py); the SITL emulates the sensor,
            # sends to a free loopback port and writes its metadata, which the flight process reads.
            lidar_port, imu_port = _free_udp_ports(2)
            metadata = str((self.out / OUSTER_METADATA_FILE).resolve())
            key_args = ["--mavlink-key-file", mavlink_key]
            sitl_cloud = ["--cloud", f"ouster:127.0.0.1:{lidar_port}", "--ouster-metadata", metadata]
            flight_cloud = ["--cloud", "ouster:127.0.0.1", "--ouster-metadata", metadata, "--insecure-cloud"]
            flight_cloud += ["--ouster-lidar-port", str(lidar_port), "--ouster-imu-port", str(imu_port)]
            flight_cloud.append(f"--cloud-mount={mount}")  # "=": a negative first number is not an option
        elif self.cloud_transport == "zenoh":
            # A ROS 2 driver's PointCloud2 through zenoh: no MAC to sign it with (flight/cloud_zenoh.py); the
            # SITL listens on a free loopback TCP port, the flight process connects and reads it insecurely.
            endpoint = f"tcp/127.0.0.1:{_free_tcp_port()}"
            key_args = ["--mavlink-key-file", mavlink_key]
            sitl_cloud = ["--cloud", f"zenoh:{ZENOH_KEY}", "--zenoh-listen", endpoint]
            flight_cloud = ["--cloud", f"zenoh:{ZENOH_KEY}", "--zenoh-connect", endpoint, "--insecure-cloud"]
            flight_cloud.append(f"--cloud-mount={mount}")  # "=": a negative first number is not an option
        else:
            key_args = ["--mavlink-key-file", mavlink_key, "--cloud-key-file", cloud_key]
            sitl_cloud = ["--cloud", f"udpout://127.0.0.1:{cloud_port}"]
            flight_cloud = ["--cloud", f"udpin://127.0.0.1:{cloud_port}"]
        sitl_cmd = [
            *_dualtrack_command(),
            "sitl",
            mission,
            "--fdm",
            self.fdm,
            "--mavlink",
            f"udpout://127.0.0.1:{mavlink_port}",
            *sitl_cloud,
            "--log",
            str((self.out / "sitl").resolve()),
            "--tlog",
            str((self.out / TLOG_FILE).resolve()),
            *key_args,
            *self.sitl_args,
        ]
        flight_cmd = [
            sys.executable,
            "-m",
            "flight",
            "--mission",
            mission,
            "--mavlink",
            f"udpin://127.0.0.1:{mavlink_port}",
            *flight_cloud,
            "--log",
            str(self.out.resolve()),
            *key_args,
        ]
        if self.models:
            flight_cmd += ["--models", str(Path(self.models).resolve())]
        if self.sensor:
            flight_cmd += ["--sensor", self.sensor]
        try:
            sitl_out = self.out / "sitl_output.txt"
            sitl = self._spawn("SITL", sitl_cmd, sitl_out, 10.0, echo=False)
            print(
                f"fly: SITL ({self.fdm}) started, pid {sitl.proc.pid}: MAVLink port {mavlink_port}, cloud port "
                f"{cloud_port}",
                flush=True,
            )
            self._wait_sitl_ready(sitl, sitl_out)
            flight = self._spawn("flight process", flight_cmd, self.out / "flight_output.txt", 40.0, echo=True)
            print(
                f"fly: flight process started, pid {flight.proc.pid}; wall-clock limit {self.limit_s:.0f} s", flush=True
            )
            deadline = time.monotonic() + self.limit_s
            crashed = False
            while flight.running() and time.monotonic() < deadline and not crashed:
                time.sleep(0.2)
                crashed = _crashed(self.out / "sitl")
            if crashed and flight.running():
                # The wreck cannot land: the flight process would wait for it (land_timeout_s). SIGINT, then
                # a second signal a few seconds later, which makes it exit at once.
                print("fly: the vehicle crashed (SITL ground truth): ending the flight", file=sys.stderr, flush=True)
                flight.grace_s = CRASH_GRACE_S
            elif flight.running():
                self.problems.append(f"the flight process ran past the wall-clock limit of {self.limit_s:.0f} s")
                print(f"fly: {self.problems[-1]}: interrupting it (hold and land)", file=sys.stderr, flush=True)
            self.flight_rc = flight.end()
            sitl.end()
        finally:
            self._end_children()
            shutil.rmtree(keys, ignore_errors=True)


def _crashed(truth_dir: Path) -> bool:
    """Whether the SITL's ground-truth events (truth_log: one JSON object a line) hold a crash yet."""
    try:
        text = (truth_dir / "events.jsonl").read_text(encoding="utf-8", errors="replace")
    except OSError:
        return False
    return '"kind": "crash"' in text


def _tail(path: Path, lines: int = 15) -> str:
    try:
        return "\n".join(path.read_text(encoding="utf-8", errors="replace").splitlines()[-lines:])
    except OSError:
        return ""


# ---------------------------------------------------------------------------------------------------
# Results


@dataclass
class FlightResult:
    metrics: object  # sitl.harness.metrics.RunMetrics
    failsafes: list[str]
    track_t0_s: float | None
    positions_ned: np.ndarray  # the plotted true path, from the start point to the end of tracking
    policy: list[str]
    climb_ned: np.ndarray
    end_s: float = 0.0  # where the metrics end: the last tracking tick, or the crash
    crash_s: float | None = None


def evaluate(mission, out: Path, seed: int) -> FlightResult:
    """The metrics of a flown run from DIR/sitl (ground truth) and DIR/flight.mcap (the flight log)."""
    from flight.log.reader import LogReadError, read_log
    from flight.log.schemas import T_DECISION, T_EVENTS, T_TELEMETRY
    from sitl.harness.metrics import compute_metrics
    from sitl.truth_log import read_truth

    truth = read_truth(out / "sitl")
    if len(truth.t_s) == 0:
        raise RuntimeError(f"the SITL wrote no ground truth in {out / 'sitl'}")
    try:
        log = read_log(out, [T_EVENTS, T_DECISION, T_TELEMETRY])
        events, decisions, ticks = log.topic(T_EVENTS), log.topic(T_DECISION), log.topic(T_TELEMETRY)
    except LogReadError:
        events, decisions, ticks = [], [], []
    t0 = next((float(e["vehicle_time_s"]) for e in events if e["event"] == "phase" and e["phase"] == "track"), None)
    tracking = [float(t["t_s"]) for t in ticks if t.get("phase") in ("track", "hold_goal")]
    t_end = max(tracking) if tracking else float(truth.t_s[-1])
    crashes = [float(e["t_s"]) for e in truth.events if e["kind"] == "crash"]
    if crashes:  # the run ends where the vehicle hit something (as the bench's episodes end)
        t_end = min(t_end, crashes[0])
    keep = truth.t_s <= t_end + 1e-9
    keep[0] = True
    t, p = truth.t_s[keep], truth.position_ned[keep]
    start = t0 if t0 is not None else float(t[-1]) + 1.0  # never reached the start: an empty metric window
    # Brain.step's decisions (the way to the start, `Brain.transit`, is not tracking: the bench has none)
    decisions = [d for d in decisions if float(d["t_s"]) <= t_end + 1e-9 and d["acting"] != "transit"]
    policy = [d["acting"] for d in decisions]
    step_ms = [float(d["timings_ms"]["total"]) for d in decisions]
    metrics = compute_metrics(
        mission, t, p, start_time_s=start, policy=policy, step_ms=step_ms, crashed=truth.crashed, seed=seed
    )
    failsafes = [e["text"] for e in truth.events if e["kind"] == "failsafe"]

    # The plotted path: 25 Hz samples of the truth, coloured by the last decision before each.
    dt_s = float(np.median(np.diff(truth.t_s))) if len(truth.t_s) > 1 else 0.01
    step = max(1, int(round(1.0 / (PLOT_RATE_HZ * max(dt_s, 1e-4)))))
    climb = p[(t < start)][::step] if t0 is not None else p[::step]
    tracked_mask = t >= start
    tt, tp = t[tracked_mask][::step], p[tracked_mask][::step]
    if decisions:
        dt = np.array([float(d["t_s"]) for d in decisions])
        idx = np.searchsorted(dt, tt, side="right") - 1
        labels = [policy[i] if i >= 0 else "climb" for i in idx]
    else:
        labels = ["hold"] * len(tt)
    return FlightResult(metrics, failsafes, t0, tp, labels, climb, t_end, crashes[0] if crashes else None)


def flight_timeseries(mission, out: Path, result: FlightResult, failure: str | None):
    """The time series of the tracked flight (sitl.harness.timeseries) from DIR/flight.mcap (commands,
    telemetry, who acted) and the ground truth's clearance; None when the log has no tracked decision."""
    from flight.log.reader import read_log
    from flight.log.schemas import T_DECISION, T_TELEMETRY
    from policies.reference import Reference
    from sitl.harness.timeseries import TimeSeries
    from sitl.truth_log import read_truth

    if result.track_t0_s is None:
        return None
    log = read_log(out, [T_DECISION, T_TELEMETRY])
    telemetry = {m["tick"]: m for m in log.topic(T_TELEMETRY)}
    t0, end = result.track_t0_s, result.end_s
    steps = [
        (d, telemetry[d["tick"]])
        for d in log.topic(T_DECISION)
        if d["tick"] in telemetry and d["acting"] != "transit" and t0 - 1e-9 <= float(d["t_s"]) <= end + 1e-9
    ]
    if not steps:
        return None
    t = np.array([float(d["t_s"]) for d, _ in steps])
    position = np.array([[float(v) for v in m["position_ned"]] for _, m in steps])
    reference = Reference.from_mission(mission)
    q = reference.position(np.array([float(m["reference_time_s"]) for _, m in steps]))
    truth = read_truth(out / "sitl")
    return TimeSeries(
        t_s=t - t0,
        command_ned=np.array([[float(v) for v in d["velocity_ned"]] for d, _ in steps]),
        velocity_ned=np.array([[float(v) for v in m["velocity_ned"]] for _, m in steps]),
        acting=tuple(d["acting"] for d, _ in steps),
        guarded=np.array([bool(d.get("guarded")) for d, _ in steps]),
        governed=np.array([bool(d.get("governed")) for d, _ in steps]),
        deviation_m=np.linalg.norm(position - q, axis=1),
        path_distance_m=reference.distance_to_path(position),
        clearance_m=np.interp(t, truth.t_s, truth.clearance_m) if len(truth.t_s) else None,
        failure=failure,
        failure_t_s=None if result.crash_s is None else result.crash_s - t0,
    )


def plot(mission, result: FlightResult, out_png: Path, fdm: str, ok: bool) -> Path:
    from sitl.harness.plot import FlownPath, plot_mission

    m = result.metrics
    paths = []
    if len(result.climb_ned) > 1:
        paths.append(FlownPath("climb", result.climb_ned, None, colour="#95a5a6"))
    if len(result.positions_ned) > 1:
        paths.append(FlownPath("flown", result.positions_ned, result.policy, colour="#f39c12"))
    title = (
        f"{mission.name}: dualtrack fly ({fdm}), {'SUCCESS' if ok else 'FAILED'}: L_traj {m.L_traj_m:.2f} m, "
        f"T_exec {m.T_exec_s:.1f} s, M_dev {m.M_dev_m:.2f} m, min clearance {_m(m.min_clearance_m)}, "
        f"{m.switches} switches\ntrue path (SITL ground truth), coloured by the acting policy; NED frame"
    )
    return plot_mission(mission, out_png, paths=paths, title=title)


def _m(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f} m"


# ---------------------------------------------------------------------------------------------------
# The command


def _check_ouster_sensor(mission) -> None:
    """`--cloud-transport ouster`: the mission's sensor must be one an Ouster can be (BadInput otherwise)."""
    from sitl.lidar import LidarConfig
    from sitl.ouster_link import emulated_metadata

    try:
        emulated_metadata(LidarConfig.from_mission(mission))
    except ValueError as exc:
        raise BadInput(str(exc)) from None


def fly_command(args: argparse.Namespace) -> int:
    from flight.mission import load_mission, with_sensor

    mission = with_sensor(load_mission(args.mission), args.sensor)  # MissionError: exit 2 in flight.cli.main.main
    try:
        sitl_args = _sitl_fault_args(args)
        if args.cloud_transport == "ouster":
            _check_ouster_sensor(mission)
        _check_models(mission, args.models)
        out = _out_dir(args, mission)
        out.mkdir(parents=True, exist_ok=True)
    except BadInput as exc:
        print(f"dualtrack fly: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as exc:
        print(f"dualtrack fly: error: cannot create the output folder: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT

    run = FlightRun(
        Path(args.mission),
        mission,
        out,
        args.fdm,
        args.models,
        sitl_args,
        int(args.seed),
        cloud_transport=args.cloud_transport,
        sensor=getattr(args, "sensor", None) or None,
    )
    print(f"fly: {mission.name}: output in {out}", flush=True)
    previous = {}

    def on_signal(signum, frame):
        raise _Stop(signal.Signals(signum).name)

    for sig in (signal.SIGTERM, getattr(signal, "SIGHUP", signal.SIGTERM)):
        previous[sig] = signal.signal(sig, on_signal)
    interrupted = None
    try:
        run.fly()
    except (KeyboardInterrupt, _Stop) as exc:
        interrupted = str(exc) if isinstance(exc, _Stop) else "SIGINT"
    except RuntimeError as exc:
        print(f"fly: failed: {exc}", file=sys.stderr)
        return EXIT_FAILED
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if interrupted:
        print(f"fly: {interrupted} received: both processes ended; the log so far is in {out}", file=sys.stderr)
        return EXIT_FAILED
    return _report(run, mission, out, args)


def _report(run: FlightRun, mission, out: Path, args: argparse.Namespace) -> int:
    try:
        result = evaluate(mission, out, run.seed)
    except (OSError, RuntimeError, ValueError, KeyError) as exc:
        print(f"fly: failed: no metrics: {exc}", file=sys.stderr)
        return EXIT_FAILED
    m = result.metrics
    reasons = list(run.problems)
    if not m.success:
        if m.collided:
            reasons.append("collided")
        elif result.track_t0_s is None:
            reasons.append("never reached the mission's start")
        else:
            reasons.append("did not reach the goal")
    reasons += [f"PX4 failsafe: {text}" for text in result.failsafes]
    if run.flight_rc != 0:
        reasons.append(f"flight process exit status {run.flight_rc}")
    ok = not reasons
    metrics_path = out / "metrics.json"
    metrics_path.write_text(m.to_json() + "\n", encoding="utf-8")
    png = plot(mission, result, out / "trajectory.png", run.fdm, ok)
    series_png = None
    try:
        from sitl.harness.timeseries import plot_timeseries

        series = flight_timeseries(mission, out, result, None if ok else "; ".join(reasons))
        if series is not None:
            title = f"{mission.name}: dualtrack fly ({run.fdm}),"
            series_png = plot_timeseries(series, out / "timeseries.png", title)
    except (OSError, ValueError, KeyError) as exc:  # a log too broken to plot: the flight's result stands
        print(f"fly: no time series: {exc}", file=sys.stderr)
    steps = "-" if m.step_ms_p50 is None else f"{m.step_ms_p50:.2f} / {m.step_ms_p99:.2f} ms"
    print(f"fly: {mission.name}: {'SUCCESS' if ok else 'FAILED (' + '; '.join(reasons) + ')'}")
    print(
        f"fly:   success {m.success}, L_traj {m.L_traj_m:.2f} m, T_exec {m.T_exec_s:.2f} s, M_dev {m.M_dev_m:.3f} m, "
        f"min clearance {_m(m.min_clearance_m)}, switches {m.switches}, step p50 / p99 {steps}"
    )
    print(f"fly:   log      {out / 'flight.mcap'}  (check it: dualtrack replay {out / 'flight.mcap'})")
    print(f"fly:   tlog     {out / TLOG_FILE}  (the vehicle's MAVLink: QGroundControl, MAVExplorer)")
    print(f"fly:   plot     {png}")
    if series_png is not None:
        print(f"fly:   series   {series_png}  (command and velocity, clearance, deviation, who acted)")
    print(f"fly:   metrics  {metrics_path}")
    print(
        f"fly:   truth    {out / 'sitl' / 'truth.csv'}; outputs {out / 'flight_output.txt'}, {out / 'sitl_output.txt'}"
    )
    return EXIT_OK if ok else EXIT_FAILED
