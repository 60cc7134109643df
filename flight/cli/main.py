"""`dualtrack`: the command line.

Exit status of every command (DESIGN.md): 0 done, 1 the job ran and failed, 2 bad input (nothing was
started). Heavy modules are imported inside each command, so that `dualtrack --help` is instant and a
bad mission file is refused before anything else loads.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from flight.exit_codes import EXIT_BAD_INPUT, EXIT_INTERRUPTED, EXIT_OK, StrictParser


def _cmd_show(args: argparse.Namespace) -> int:
    from flight.mission import load_mission

    mission = load_mission(args.mission)
    out = Path(args.out) if args.out else Path("runs") / "show" / f"{mission.name}.png"
    if out.suffix.lower() != ".png":
        print(f"dualtrack show: --out must name a .png file, got {str(out)!r}", file=sys.stderr)
        return EXIT_BAD_INPUT
    from policies.reference import Reference
    from sitl.harness.plot import plot_mission
    from sitl.world import World

    world = World.from_mission(mission)
    reference = Reference.from_mission(mission)
    plot_mission(mission, out, world=world, reference=reference)
    print(_summary(mission, world, reference))
    print(f"wrote {out}")
    return EXIT_OK


def _cmd_check(args: argparse.Namespace) -> int:
    from flight.mission import MissionError, load_mission
    from policies.reference import Reference
    from sitl.world import World

    bad = 0
    for path in args.missions:  # every file is reported, the bad ones on stderr; exit 2 if any is bad
        try:
            mission = load_mission(path)
        except MissionError as exc:
            print(f"error: invalid mission: {exc}", file=sys.stderr)  # one line (flight.mission)
            bad += 1
            continue
        print(_summary(mission, World.from_mission(mission), Reference.from_mission(mission)))
    if bad and len(args.missions) > 1:
        print(f"dualtrack check: {bad} of {len(args.missions)} files are invalid", file=sys.stderr)
    return EXIT_BAD_INPUT if bad else EXIT_OK


def _cmd_sitl(args: argparse.Namespace) -> int:
    from flight.mission import load_mission, with_sensor

    mission = with_sensor(load_mission(args.mission), args.sensor)  # MissionError: exit 2 in main
    from sitl.runner import config_from_args, run_sitl

    try:
        config = config_from_args(args)
        if args.cloud_key_file:  # KeyFileError is a ValueError: one line, exit 2
            import dataclasses

            from flight.keys import load_key_file

            config = dataclasses.replace(config, cloud_key=load_key_file(args.cloud_key_file))
    except ValueError as exc:
        print(f"dualtrack sitl: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return run_sitl(mission, config)


def _cmd_fly(args: argparse.Namespace) -> int:
    from flight.cli.fly import fly_command

    return fly_command(args)


def _cmd_replay(args: argparse.Namespace) -> int:
    from flight.replay import replay_command

    return replay_command(args)


def _add_sitl_faults(parser: argparse.ArgumentParser) -> None:
    """The SITL's seed and fault options (`dualtrack sitl`, and `dualtrack fly`, which passes them on)."""
    parser.add_argument("--seed", type=int, default=0, help="seed of sensor noise and link faults")
    faults = parser.add_argument_group("faults")
    faults.add_argument("--mavlink-loss", type=float, default=0.0, metavar="P", help="drop MAVLink datagrams, 0..1")
    faults.add_argument("--mavlink-delay-ms", type=float, default=0.0, metavar="D", help="delay MAVLink datagrams")
    faults.add_argument("--cloud-loss", type=float, default=0.0, metavar="P", help="drop cloud datagrams, 0..1")
    faults.add_argument("--cloud-delay-ms", type=float, default=0.0, metavar="D", help="delay cloud datagrams")
    faults.add_argument("--wind-mps", metavar="N,E,D", help="steady wind, m/s (NED)")
    faults.add_argument("--gusts", action="store_true", help="turbulence on")


def _add_sensor(parser: argparse.ArgumentParser) -> None:
    """`--sensor`: the LiDAR flown, over the mission's `sensor:` (sitl, fly, bench)."""
    parser.add_argument(
        "--sensor",
        metavar="SPEC",
        help="the LiDAR, over the mission's sensor: section: a preset (paper, ouster-os0-32, ouster-os0-64, "
        "ouster-os0-128, ouster-os1-64, livox-mid360, velodyne-vlp16), key=value items (channels, "
        "vertical_min_deg, vertical_max_deg, columns, min_range_m, max_range_m, rate_hz, range_noise_m, dropout, "
        "mount_translation_m=X:Y:Z, mount_rpy_deg=R:P:Y), or a preset then items (flight/sensors.py)",
    )


def _cmd_keygen(args: argparse.Namespace) -> int:
    from flight.keys import KeyFileError, describe, new_key, write_key_file

    try:
        key = new_key()
        path = write_key_file(args.path, key)
    except FileExistsError:
        print(f"dualtrack keygen: error: {args.path} exists; a key is never overwritten", file=sys.stderr)
        return EXIT_BAD_INPUT
    except (OSError, KeyFileError) as exc:
        print(f"dualtrack keygen: error: cannot write {args.path}: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(f"dualtrack keygen: wrote a new key to {path} (mode 600), {describe(key)}")
    return EXIT_OK


def _cmd_bench(args: argparse.Namespace) -> int:
    from flight.cli.bench import bench_command

    return bench_command(args)


def _summary(mission, world, reference) -> str:
    import numpy as np

    moving = sum(1 for o in world.obstacles if o.moving)
    line = reference.sample(step_m=0.05)
    clear = world.clearance(line, np.linspace(0.0, reference.duration_s, len(line))) if world.has_obstacles else None
    blocked = "" if clear is None else f", reference blocked over {np.mean(clear < 0.25) * 100:.0f}% of its length"
    text = (
        f"{mission.name}: {len(mission.obstacles)} obstacles ({moving} moving), {mission.reference.kind} "
        f"reference {reference.length_m:.2f} m at {mission.reference.speed_mps} m/s = {reference.duration_s:.1f} s "
        f"(timeout {mission.timeout_s:g} s){blocked}"
    )
    return text + _sensor_warning(mission)


def _sensor_warning(mission) -> str:
    """A second line when the mission's sensor leaves rows of the policy's view blind, else ""."""
    from flight.mission import blind_rows, blind_rows_text

    bands = blind_rows(mission.sensor)
    if not bands:
        return ""
    name = mission.sensor.preset or "the sensor"
    return (
        f"\n  warning: {name} ({mission.sensor.vertical_min_deg:g} to {mission.sensor.vertical_max_deg:g} deg) leaves "
        f"the policy {blind_rows_text(bands)} of elevation: an obstacle only there is not seen "
        '(docs/companion.md, "Sensors")'
    )


def build_parser() -> argparse.ArgumentParser:
    parser = StrictParser(prog="dualtrack", description="Dual-agent trajectory tracking through clutter, over PX4.")
    parser.add_argument("--version", action="version", version=f"dualtrack {version()}", help="print the version, exit")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=StrictParser)
    for add in (_add_show, _add_check, _add_keygen, _add_sitl, _add_fly, _add_replay, _add_bench):
        add(sub)

    from policies.training.train_cli import add_train_parser  # light: torch loads only when training starts

    add_train_parser(sub)
    for command in sub.choices.values():  # a wrong option is reported with its own command's usage (main)
        command.set_defaults(_command_parser=command)
    return parser


def version() -> str:
    """The installed distribution's version (pyproject.toml), or "unknown" when run from an uninstalled tree."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as distribution_version

    try:
        return distribution_version("dualtrack")
    except PackageNotFoundError:
        return "unknown"


def _add_show(sub: argparse._SubParsersAction) -> None:
    """`dualtrack show MISSION`: draw a mission."""
    show = sub.add_parser("show", help="draw a mission: top and side views of its obstacles and reference")
    show.add_argument("mission", help="mission file (YAML)")
    show.add_argument("--out", help="PNG to write (default runs/show/NAME.png)")
    show.set_defaults(func=_cmd_show)


def _add_check(sub: argparse._SubParsersAction) -> None:
    """`dualtrack check MISSION...`: validate mission files."""
    check = sub.add_parser("check", help="validate mission files and print a summary of each")
    check.add_argument("missions", nargs="+", help="mission files (YAML)")
    check.set_defaults(func=_cmd_check)


def _add_keygen(sub: argparse._SubParsersAction) -> None:
    """`dualtrack keygen PATH`: a new key file."""
    keygen = sub.add_parser(
        "keygen",
        help="write a new 32-byte key (the MAVLink signing key or the cloud stream's) to a new file only its owner "
        "can read; copy it to both ends of the link (docs/companion.md, Security)",
    )
    keygen.add_argument("path", help="the key file to create (never overwritten)")
    keygen.set_defaults(func=_cmd_keygen)


def _add_sitl(sub: argparse._SubParsersAction) -> None:
    """`dualtrack sitl MISSION`: the simulated vehicle, over MAVLink."""
    sitl = sub.add_parser("sitl", help="the simulated PX4 vehicle, in real time, over MAVLink (until stopped)")
    sitl.add_argument("mission", help="mission file (YAML): the world, the start and the sensor")
    sitl.add_argument("--mavlink", default="udpout://127.0.0.1:14540", help="MAVLink address (default %(default)s)")
    sitl.add_argument(
        "--cloud",
        default="udpout://127.0.0.1:15000",
        help="where the LiDAR's scans go: udpout://HOST:PORT, the cloud stream (default %(default)s); zenoh:KEY, "
        "a ROS 2 PointCloud2 topic over zenoh as a LiDAR's ROS 2 driver behind zenoh-bridge-ros2dds publishes it; "
        "or ouster:IPV4[:PORT], an emulated Ouster's lidar packets to that address (port 7502 by default; the "
        "mission's sensor must be an Ouster's, and --ouster-metadata is required)",
    )
    sitl.add_argument(
        "--ouster-metadata",
        metavar="FILE",
        help="with --cloud ouster:IPV4[:PORT]: write the emulated sensor's metadata JSON to FILE, a new file (the "
        "flight process's --ouster-metadata)",
    )
    sitl.add_argument(
        "--zenoh-listen",
        action="append",
        metavar="ENDPOINT",
        help="with --cloud zenoh:KEY: listen on this zenoh endpoint, e.g. tcp/127.0.0.1:7447; repeatable",
    )
    sitl.add_argument(
        "--zenoh-connect",
        action="append",
        metavar="ENDPOINT",
        help="with --cloud zenoh:KEY: connect to this zenoh endpoint (a router or the flight process); repeatable",
    )
    sitl.add_argument(
        "--fdm", choices=("jsbsim", "simple"), default="jsbsim", help="vehicle model (default %(default)s)"
    )
    sitl.add_argument("--log", metavar="DIR", help="write the ground truth (state, clearance, events) to DIR")
    sitl.add_argument(
        "--tlog",
        metavar="FILE",
        help="write a MAVLink telemetry log (.tlog: every message sent and accepted, as QGroundControl, MAVProxy "
        "and MAVExplorer read it) to FILE, a new file",
    )
    sitl.add_argument(
        "--mavlink-key-file",
        metavar="PATH",
        help="MAVLink 2 signing key (64 hex characters, a file only its owner can read): sign every message, "
        "accept only validly signed ones",
    )
    sitl.add_argument(
        "--cloud-key-file",
        metavar="PATH",
        help="the cloud stream's MAC key (64 hex characters, a file only its owner can read): sign every cloud "
        "datagram (default: unsigned, read only by a flight process run with --insecure-cloud)",
    )
    _add_sensor(sitl)
    _add_sitl_faults(sitl)
    sitl.set_defaults(func=_cmd_sitl)


def _add_fly(sub: argparse._SubParsersAction) -> None:
    """`dualtrack fly MISSION`: a mission flown end to end."""
    fly = sub.add_parser(
        "fly", help="fly a mission end to end: the SITL and the flight process over MAVLink; log, plot, metrics"
    )
    fly.add_argument("mission", help="mission file (YAML)")
    fly.add_argument("--out", metavar="DIR", help="output folder, new (default runs/fly/NAME-<timestamp>)")
    fly.add_argument(
        "--fdm", choices=("jsbsim", "simple"), default="jsbsim", help="vehicle model (default %(default)s)"
    )
    fly.add_argument("--models", metavar="DIR", help="folder of trt.onnx and cva.onnx (default the shipped ones)")
    fly.add_argument(
        "--cloud-transport",
        choices=("udp", "zenoh", "ouster"),
        default="udp",
        help="how the SITL's scans reach the flight process: udp, the signed cloud stream (default); zenoh, a "
        "ROS 2 PointCloud2 topic over zenoh, as a ROS 2 LiDAR driver behind zenoh-bridge-ros2dds; or ouster, an "
        "emulated Ouster's lidar packets read through the Ouster SDK (needs an Ouster --sensor, e.g. "
        "ouster-os0-64); zenoh and ouster are unauthenticated",
    )
    _add_sensor(fly)
    _add_sitl_faults(fly)
    fly.set_defaults(func=_cmd_fly)


def _add_replay(sub: argparse._SubParsersAction) -> None:
    """`dualtrack replay LOG`: the decision core re-run on a flight log."""
    replay = sub.add_parser(
        "replay", help="re-run the decision core on a flight log's inputs; fail on any change of behaviour"
    )
    replay.add_argument("log", metavar="LOG", help="a flight.mcap, or the folder that holds it")
    replay.add_argument("--models", metavar="DIR", help="replay with DIR's trt.onnx and cva.onnx (default the log's)")
    replay.add_argument(
        "--tolerance",
        type=float,
        default=1e-6,
        metavar="T",
        help="largest setpoint difference accepted, m/s and rad (default %(default)g); the policy must match",
    )
    replay.set_defaults(func=_cmd_replay)


def _add_bench(sub: argparse._SubParsersAction) -> None:
    """`dualtrack bench`: many missions and agents, on local worker processes or Ray."""
    bench = sub.add_parser(
        "bench",
        help="fly agents on many missions faster than real time (one worker per core, or Ray), and report metrics",
    )
    bench.add_argument("missions", nargs="*", metavar="MISSION_OR_DIR", help="mission files, or folders of *.yaml")
    bench.add_argument(
        "--agents",
        default="dual,single,optim,apf",
        help="comma-separated, of dual, single, optim, apf, optim-guarded, apf-guarded (the planners inside the "
        "dual agent's brake guard); default dual,single,optim,apf",
    )
    bench.add_argument(
        "--fdm", choices=("simple", "jsbsim"), default="simple", help="vehicle model (default %(default)s)"
    )
    bench.add_argument("--seeds", type=int, default=1, metavar="N", help="runs per mission and agent, seeds 0..N-1")
    bench.add_argument(
        "--generate",
        action="append",
        metavar="SPEC",
        help="generated worlds, KIND:key=value,... (count=N: N worlds, seeds seed..seed+N-1); repeatable",
    )
    bench.add_argument(
        "--set",
        action="append",
        metavar="NAME",
        help="fly a named set (sitl/harness/sets.py): validation, validation-clutter, test, test-clutter, paper; "
        "repeatable",
    )
    bench.add_argument("--json", metavar="OUT", help='write {"runs": [...], "extra": [...]} to OUT')
    bench.add_argument("--report", metavar="DIR", help="write DIR/results.md and a figure per mission")
    bench.add_argument(
        "--report-figures",
        choices=("all", "failures"),
        default="all",
        help="generated worlds' figures: every world, or only those the first agent failed (default all)",
    )
    bench.add_argument("--models", metavar="DIR", help="folder of trt.onnx, cva.onnx, single.onnx (default shipped)")
    bench.add_argument(
        "--no-governor",
        dest="governor",
        action="store_false",
        help="fly the dual agent without the deviation governor and with pi_cva's rejoin point uncapped: the "
        "decision core as shipped before the governor (docs/RESULTS.md)",
    )
    bench.add_argument(
        "--learned-only",
        action="store_true",
        help="the policies as trained: no brake guard, no slide, no deviation governor (nothing hand-written "
        "changes a policy's command; policies.brain.learned_only). Baselines fly as they are",
    )
    bench.add_argument(
        "--heuristic",
        choices=("azimuth", "3d"),  # perception.heuristic.FORMS (not imported: the command line starts light)
        help="the switch's collision heuristic: azimuth (the paper's Algorithm 1, planar) or 3d (the velocity's "
        "direction in 3D: beams, ceilings, windows; perception.heuristic). Default: the decision core's",
    )
    bench.add_argument(
        "--jobs",
        type=int,
        metavar="N",
        help="fly the runs on N local worker processes (default one per core; 1: in this process, one after "
        "the other); with --ray local, the local Ray instance's CPUs",
    )
    bench.add_argument(
        "--ray",
        metavar="ADDRESS",
        help="fly the runs as Ray tasks: local (a Ray instance started here), auto (the cluster this machine is a "
        "node of) or the head's HOST:PORT; needs the [cluster] extra (docs/cluster.md)",
    )
    _add_sensor(bench)
    bench.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    bench.set_defaults(func=_cmd_bench)


def main(argv: list[str] | None = None) -> int:
    from flight.mission import MissionError

    parser = build_parser()
    args, unknown = parser.parse_known_args(argv)
    if unknown:  # argparse would print the top level's usage; the command's own is what helps
        args._command_parser.error(f"unrecognized arguments: {' '.join(unknown)}")
    try:
        return int(args.func(args))
    except MissionError as exc:
        print(f"error: invalid mission: {exc}", file=sys.stderr)  # one line (flight.mission)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
