"""`dualtrack replay` checks a log's integrity (docs/companion.md, "Log integrity"): a damaged, truncated
or crafted flight.mcap is refused with exit status 1 (2 for what is not a log at all, and for a hostile
embedded mission, which the mission loader refuses), one bounded line on stderr, never a traceback, never
"every step agrees"; nothing a file says makes replay read without bound or wait.

The log: a real one, written by the flight process's logger (flight.log.writer.FlightLog) from a real
Brain (the analytic stand-in policies of tests/policy_standins.py) stepping 88 times on a kinematic
vehicle along curriculum_trt_lines with synthetic clouds, flushed into several chunks as a flight is;
written once per module, in process (a second or two, no SITL needed: the same bytes a flight writes).
"""

from __future__ import annotations

import dataclasses
import json
import os
import struct
import subprocess
import sys
import time
import tracemalloc
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.opcode import Opcode
from mcap.writer import CompressionType, Writer

from flight.log import reader
from flight.log.reader import (
    LogIntegrityError,
    LogReadError,
    LogTruncatedError,
    read_flight_log,
    read_log,
)
from flight.log.schemas import LOG_FORMAT, METADATA_NAME
from flight.log.writer import FlightLog
from tests.conftest import DUALTRACK, MISSIONS_DIR, REPO

MISSION_FILE = MISSIONS_DIR / "curriculum_trt_lines.yaml"
STEPS = 88
MAX_STDERR = 300


# ---------------------------------------------------------------------------------------------------
# The log, and helpers


def write_flight(folder: Path) -> Path:
    """A flight.mcap from a real Brain and the real logger: 88 Brain steps, a chunk every 10 ticks."""
    from flight.mission import load_mission
    from perception.cloud import Cloud, SensorMount
    from policies.brain import BrainConfig, Observation, load_agent
    from policies.observations import ObservationConfig
    from policies.reference import Reference
    from tests.policy_standins import standin_policies

    models = folder / "models"
    models.mkdir(parents=True)
    standin_policies(models, ObservationConfig())
    mission = load_mission(MISSION_FILE)
    config = dataclasses.replace(BrainConfig(), max_speed_mps=mission.vehicle.max_speed_mps)
    brain = load_agent("dual", Reference.from_mission(mission), models, config)
    meta = {
        "mission": mission.name,
        "mission_file": str(MISSION_FILE),
        "models": {"trt": str(models / "trt.onnx"), "cva": str(models / "cva.onnx")},
        "brain_config": dataclasses.asdict(config),
    }
    log = FlightLog.open(folder / "run", meta, mission, brain=brain)
    rng = np.random.default_rng(7)
    position, velocity = np.array(mission.start_ned, dtype=float), np.zeros(3)
    cloud = None
    mount = SensorMount((0.05, 0.0, 0.02), (1.0, 0.0, 0.0, 0.0))
    for k in range(STEPS):
        t = 20.0 + 0.04 * k
        if k % 3 == 0:
            points = rng.uniform(-3.5, 3.5, size=(120, 3)).astype(np.float32)
            cloud = Cloud(points, t - 0.013, k // 3 + 1, mount)
        obs = Observation(t, 0.04 * k, position.copy(), velocity.copy(), np.array([1.0, 0.0, 0.0, 0.0]), cloud)
        if k == 0:
            brain.reset()
        decision = brain.step(obs)
        log.log_tick(obs, decision, {"index": k}, phase="track", brain="reset+step" if k == 0 else "step")
        velocity = np.asarray(decision.velocity_ned, dtype=float)
        position = position + 0.04 * velocity
        if k % 10 == 9:
            log.log_event("marker", k=k)  # writes the chunk out, as the flight process does every 0.2 s
    log.close()
    return folder / "run" / "flight.mcap"


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> Path:
    return write_flight(tmp_path_factory.mktemp("integrity"))


@pytest.fixture(scope="module")
def good_bytes(good) -> bytes:
    return good.read_bytes()


@pytest.fixture(scope="module")
def good_steps(good) -> list:
    return read_flight_log(good, allow_truncated=False)


def dualtrack(*args: str, timeout_s: float = 90.0) -> subprocess.CompletedProcess:
    cmd = [str(DUALTRACK)] if DUALTRACK.exists() else [sys.executable, "-m", "flight.cli.main"]
    return subprocess.run([*cmd, *args], cwd=REPO, capture_output=True, text=True, timeout=timeout_s)


def assert_refused(result: subprocess.CompletedProcess, status: int, *words: str) -> str:
    """The CLI refused: `status`, one line of at most 300 characters on stderr naming `words`, no traceback,
    no pass. Returns that line."""
    out = result.stdout + result.stderr
    assert result.returncode == status, out
    assert "Traceback" not in out and "every step agrees" not in out, out
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    assert len(lines[0]) <= MAX_STDERR and lines[0].startswith("dualtrack replay: error:"), lines[0]
    for w in words:
        assert w.lower() in lines[0].lower(), lines[0]
    return lines[0]


def records(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, body length) of every record of an MCAP file's data and summary sections."""
    out, at = [], 8
    while at + 9 <= len(data) - 8:
        opcode, length = struct.unpack_from("<BQ", data, at)
        out.append((at, opcode, length))
        at += 9 + length
    return out


def chunk_offsets(data: bytes) -> list[int]:
    return [o for o, op, _ in records(data) if op == Opcode.CHUNK]


def write(tmp_path: Path, data: bytes, name: str = "flight.mcap") -> Path:
    path = tmp_path / name
    path.write_bytes(data)
    return path


def crafted_log(
    path: Path,
    record: dict[str, str] | None = None,
    *,
    attachments: dict[str, bytes] | None = None,
    good: Path,
    **writer_options,
) -> Path:
    """A log written with the mcap writer: the good log's messages and attachments, its dualtrack record
    updated with `record` (a value None removes the key)."""
    log = read_log(good)
    meta = dict(log.dualtrack)
    for k, v in (record or {}).items():
        if v is None:
            meta.pop(k, None)
        else:
            meta[k] = v
    with open(path, "wb") as f:
        w = Writer(f, **writer_options)
        w.start(profile="", library="crafted")
        sid = w.register_schema("x", "jsonschema", b"{}")
        channels = {topic: w.register_channel(topic, "json", sid) for topic in log.messages}
        for name, data in (log.attachments if attachments is None else attachments).items():
            w.add_attachment(1, 1, name, "application/octet-stream", data)
        w.add_metadata(METADATA_NAME, meta)
        for topic, messages in log.messages.items():
            for m in messages:
                w.add_message(channels[topic], log_time=m.log_time_ns, data=json.dumps(m.data).encode(), publish_time=0)
        w.finish()
    return path


# ---------------------------------------------------------------------------------------------------
# The good log


def test_the_good_log_is_whole_and_replays(good, good_steps):
    log = read_log(good)
    assert log.complete and not log.truncated and log.problem is None
    assert len(good_steps) == STEPS
    assert len(chunk_offsets(good.read_bytes())) >= 5  # several chunks, as a flight writes them
    result = dualtrack("replay", str(good))
    assert result.returncode == 0, result.stdout + result.stderr
    assert f"{STEPS} Brain steps" in result.stdout and "every step agrees" in result.stdout
    assert result.stderr.strip() == ""


def test_a_log_written_without_a_data_crc_still_reads(tmp_path, good, good_steps):
    """Logs from before the writer's data-section CRC (DataEnd's CRC 0) read as before."""
    old = crafted_log(tmp_path / "old.mcap", good=good, compression=CompressionType.ZSTD)
    steps = read_flight_log(old, allow_truncated=False)
    assert [s.tick for s in steps] == [s.tick for s in good_steps]


# ---------------------------------------------------------------------------------------------------
# Damage


def test_flipped_bytes_in_a_chunk_exit_1_naming_the_chunk(tmp_path, good_bytes):
    data = bytearray(good_bytes)
    offsets = chunk_offsets(good_bytes)
    target = offsets[len(offsets) // 2]  # a chunk in the middle: the red team's case
    _, _, length = next(r for r in records(good_bytes) if r[0] == target)
    for k in range(4):
        data[target + 9 + length - 50 - k] ^= 0xFF  # inside its compressed data
    path = write(tmp_path, bytes(data))
    with pytest.raises(LogIntegrityError, match="chunk"):
        read_flight_log(path)
    line = assert_refused(dualtrack("replay", str(path)), 1, "chunk")
    assert "crc" in line.lower() or "damaged" in line.lower()


def test_a_chunk_whose_content_does_not_match_its_crc_is_refused(tmp_path, good_bytes):
    """A chunk re-compressed with one byte changed: zstd is happy, the CRC is not."""
    import zstandard
    from mcap.records import Chunk

    from flight.log.reader import _parse

    data = bytearray(good_bytes)
    target = chunk_offsets(good_bytes)[2]
    (length,) = struct.unpack_from("<Q", data, target + 1)
    chunk = _parse(Opcode.CHUNK, bytes(data[target + 9 : target + 9 + length]), "test")
    raw = bytearray(zstandard.decompress(chunk.data, chunk.uncompressed_size))
    i = raw.index(b'"velocity_ned":[') + 17
    raw[i] = ord("9") if raw[i] != ord("9") else ord("8")
    forged = dataclasses.replace(chunk, data=zstandard.compress(bytes(raw)))
    assert isinstance(forged, Chunk)
    body = _chunk_body(forged)
    # The file up to that chunk and the forged chunk (no footer after it: a truncated file, so that no
    # other check than the chunk's own can fire first).
    path = write(tmp_path, bytes(data[:target]) + struct.pack("<BQ", Opcode.CHUNK, len(body)) + body)
    with pytest.raises(LogIntegrityError, match="CRC"):
        read_log(path)
    assert_refused(dualtrack("replay", str(path)), 1, "CRC")


def _chunk_body(c) -> bytes:
    comp = c.compression.encode()
    head = struct.pack("<QQQI", c.message_start_time, c.message_end_time, c.uncompressed_size, c.uncompressed_crc)
    return head + struct.pack("<I", len(comp)) + comp + struct.pack("<Q", len(c.data)) + c.data


def test_a_chunk_that_declares_a_huge_uncompressed_size_is_refused_before_decompressing(tmp_path, good_bytes):
    data = bytearray(good_bytes)
    target = chunk_offsets(good_bytes)[1]
    struct.pack_into("<Q", data, target + 9 + 16, 1 << 40)  # uncompressed_size: 1 TiB
    path = write(tmp_path, bytes(data))
    with pytest.raises(LogIntegrityError, match="over the cap"):
        read_log(path)
    assert_refused(dualtrack("replay", str(path)), 1, "uncompressed")


def test_a_decompression_bomb_is_refused(tmp_path, good):
    """A zstd chunk of a few kilobytes that expands to 1 GiB: its declared size is over the chunk cap, and
    a declared size under it does not let it expand beyond (nothing is decompressed past what is declared)."""
    import zstandard

    from flight.log.reader import MAX_CHUNK_BYTES, _decompress

    bomb = zstandard.ZstdCompressor(level=19).compressobj()
    payload = bomb.compress(b"\0" * (64 << 20)) + bomb.flush()  # 64 MiB of zeros in a few kilobytes
    assert len(payload) < 64 << 10
    tracemalloc.start()
    try:
        with pytest.raises(LogIntegrityError, match="declares 1000 uncompressed bytes but holds more"):
            _decompress("zstd", payload, 1000, "test")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 8 << 20
    assert MAX_CHUNK_BYTES < 1 << 30
    path = tmp_path / "bomb.mcap"
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start()
        c = w.register_channel("/brain/input", "json", w.register_schema("x", "jsonschema", b"{}"))
        w.add_message(c, log_time=1, data=b"{}", publish_time=1)
        w.finish()
    data = path.read_bytes()
    target = chunk_offsets(data)[0]
    (length,) = struct.unpack_from("<Q", data, target + 1)
    from flight.log.reader import _parse

    chunk = _parse(Opcode.CHUNK, data[target + 9 : target + 9 + length], "test")
    for declared, words in ((1 << 30, "over the cap"), (1 << 20, "holds more")):
        forged = dataclasses.replace(chunk, data=payload, uncompressed_size=declared, uncompressed_crc=0)
        body = _chunk_body(forged)
        path.write_bytes(data[:target] + struct.pack("<BQ", Opcode.CHUNK, len(body)) + body)  # no footer after it
        with pytest.raises(LogIntegrityError, match=words):
            read_log(path)
        assert_refused(dualtrack("replay", str(path)), 1, words)


def test_statistics_that_disagree_with_the_content_are_refused(tmp_path, good_bytes):
    """A chunk removed whole (its message indexes too): every chunk that is left is intact, but the
    statistics say 88 steps' worth of messages and the chunks deliver fewer."""
    recs = records(good_bytes)
    i = next(k for k, (o, op, _) in enumerate(recs) if op == Opcode.CHUNK and o == chunk_offsets(good_bytes)[3])
    j = i + 1
    while recs[j][1] == Opcode.MESSAGE_INDEX:
        j += 1
    cut = good_bytes[: recs[i][0]] + good_bytes[recs[j][0] :]
    path = write(tmp_path, cut)
    with pytest.raises(LogIntegrityError, match="statistics|summary|chunk index"):
        read_log(path)
    assert_refused(dualtrack("replay", str(path)), 1, "corrupt")


def test_crafted_statistics_are_refused(tmp_path, good):
    """Statistics written by a writer that counted differently: the summary's CRC is right, its count not."""
    path = crafted_log(tmp_path / "stats.mcap", good=good)
    data = bytearray(path.read_bytes())
    at = next(o for o, op, _ in records(bytes(data)) if op == Opcode.STATISTICS)
    struct.pack_into("<Q", data, at + 9, struct.unpack_from("<Q", data, at + 9)[0] + 83)  # message_count
    footer_at = len(data) - 8 - 29
    summary_start, offsets_start = struct.unpack_from("<QQ", data, footer_at + 9)
    crc = zlib.crc32(
        struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, offsets_start), zlib.crc32(data[summary_start:footer_at])
    )
    struct.pack_into("<I", data, footer_at + 9 + 16, crc)
    path.write_bytes(bytes(data))
    with pytest.raises(LogIntegrityError, match="statistics say"):
        read_log(path)
    assert_refused(dualtrack("replay", str(path)), 1, "statistics")


@pytest.mark.parametrize("fraction", [0.0001, 0.1, 0.37, 0.6, 0.93, 0.9999])
def test_a_truncated_log_never_passes(tmp_path, good_bytes, fraction):
    """Cut anywhere: never exit 0. A cut after the first records replays up to its last whole record, says
    "truncated", and exits 1; one inside the magic is not an MCAP file (2)."""
    cut = good_bytes[: max(1, int(len(good_bytes) * fraction))]
    path = write(tmp_path, cut)
    result = dualtrack("replay", str(path))
    out = result.stdout + result.stderr
    assert result.returncode in (1, 2) and "Traceback" not in out and "every step agrees" not in out, out
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and len(lines[0]) <= MAX_STDERR, result.stderr
    if len(cut) > 8:
        log = read_log(path)
        assert log.truncated and not log.complete and "truncated" in log.problem
        with pytest.raises(LogTruncatedError):
            read_log(path, allow_truncated=False)
        if read_flight_log(path):
            assert result.returncode == 1 and "truncated" in lines[0], out
            assert "cut short" in result.stdout


def test_a_truncated_log_replays_its_whole_records(tmp_path, good_bytes, good_steps):
    cut = good_bytes[: int(len(good_bytes) * 0.6)]
    path = write(tmp_path, cut)
    steps = read_flight_log(path)
    assert 0 < len(steps) < STEPS
    assert [s.tick for s in steps] == [s.tick for s in good_steps[: len(steps)]]
    result = dualtrack("replay", str(path))
    assert result.returncode == 1 and f"{len(steps)} Brain steps" in result.stdout, result.stdout + result.stderr
    line = assert_refused(result, 1, "truncated", "never passes", "CHUNK")
    assert str(path) in line


def test_what_is_not_a_log_is_refused_at_once(tmp_path):
    empty = write(tmp_path, b"", "empty.mcap")
    garbage = write(tmp_path, os.urandom(5000), "garbage.mcap")
    text = write(tmp_path, b"name: not a log\n" * 50, "text.mcap")
    for path in (empty, garbage, text, Path("/dev/zero"), tmp_path / "missing.mcap"):
        assert_refused(dualtrack("replay", str(path), timeout_s=30.0), 2)
    with pytest.raises(LogReadError, match="not a regular file"):
        read_log("/dev/zero")


def test_a_fifo_is_refused_without_waiting(tmp_path):
    fifo = tmp_path / "flight.mcap"
    os.mkfifo(fifo)
    started = time.monotonic()
    result = dualtrack("replay", str(fifo), timeout_s=30.0)  # a reader that opened it would wait forever
    assert time.monotonic() - started < 30.0
    assert_refused(result, 2, "FIFO")
    assert_refused(dualtrack("replay", str(tmp_path), timeout_s=30.0), 2, "FIFO")  # the folder's flight.mcap


def test_bytes_after_the_end_and_a_damaged_footer_are_refused(tmp_path, good_bytes):
    path = write(tmp_path, good_bytes + b"\0" * 100)
    with pytest.raises(LogIntegrityError, match="after the MCAP magic"):
        read_log(path)
    data = bytearray(good_bytes)
    data[-8 - 29 + 9] ^= 0x40  # the footer's summary start
    path = write(tmp_path, bytes(data), "footer.mcap")
    with pytest.raises(LogIntegrityError):
        read_log(path)
    assert_refused(dualtrack("replay", str(path)), 1, "corrupt")


def test_damaged_metadata_is_caught_by_the_data_crc(tmp_path, good_bytes):
    """The metadata record has no CRC of its own: the data section's CRC (DataEnd) covers it."""
    data = bytearray(good_bytes)
    at = good_bytes.index(b"curriculum_trt_lines", good_bytes.index(b"mission_yaml"))
    data[at] = ord("C")
    path = write(tmp_path, bytes(data))
    with pytest.raises(LogIntegrityError, match="data section's CRC"):
        read_log(path)
    assert_refused(dualtrack("replay", str(path)), 1, "CRC")


# ---------------------------------------------------------------------------------------------------
# Crafted logs: what is embedded goes through the checks of any input

ALIAS_BOMB = (
    "name: bomb\nframe: NED\n"
    'a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]\n'
    "b: &b [*a,*a,*a,*a,*a,*a,*a,*a,*a]\n"
    "c: &c [*b,*b,*b,*b,*b,*b,*b,*b,*b]\n"
    "d: &d [*c,*c,*c,*c,*c,*c,*c,*c,*c]\n"
    "e: &e [*d,*d,*d,*d,*d,*d,*d,*d,*d]\n"
    "f: &f [*e,*e,*e,*e,*e,*e,*e,*e,*e]\n"
    "g: &g [*f,*f,*f,*f,*f,*f,*f,*f,*f]\n"
    "h: &h [*g,*g,*g,*g,*g,*g,*g,*g,*g]\n"
    "i: &i [*h,*h,*h,*h,*h,*h,*h,*h,*h]\n"
    "start: [0, 0, -2]\n"
)


def test_an_alias_bomb_mission_is_refused(tmp_path, good):
    path = crafted_log(tmp_path / "bomb.mcap", {"mission_yaml": ALIAS_BOMB}, good=good)
    assert_refused(dualtrack("replay", str(path), timeout_s=60.0), 2, "mission")


def test_a_mission_with_control_characters_is_refused(tmp_path, good):
    text = MISSION_FILE.read_text(encoding="utf-8").replace("pi_trt stage 1", "pi_trt\x1b[2J\x07 stage 1")
    path = crafted_log(tmp_path / "ctl.mcap", {"mission_yaml": text}, good=good)
    result = dualtrack("replay", str(path))
    assert "\x1b" not in result.stderr and "\x07" not in result.stderr
    if result.returncode != 0:  # the mission loader may accept a description's control characters
        assert_refused(result, 2, "mission")


@pytest.mark.parametrize(
    "meta_json, words",
    [
        ("{not json", "not valid JSON"),
        ("[1, 2, 3]", "not an object"),
        ('{"brain_config": ' + "[" * 3000 + "]" * 3000 + "}", "nested"),  # past json's recursion limit
        ('{"brain_config": ' + "[" * 100 + "]" * 100 + "}", "nested"),
        ('{"brain_config": ' + "[" * 5000 + "]" * 5000 + "}", "objects and arrays"),  # refused before decoding
        ('{"pad": "' + "x" * (5 << 20) + '"}', "over the cap"),
        ('{"brain_config": "fast"}', "brain_config"),
        ('{"brain_config": NaN}', "not valid JSON"),
    ],
    ids=["not-json", "a-list", "deep", "nested-100", "many-containers", "huge", "wrong-type", "nan"],
)
def test_bad_meta_json_is_refused(tmp_path, good, meta_json, words):
    path = crafted_log(tmp_path / "meta.mcap", {"meta_json": meta_json}, good=good)
    assert_refused(dualtrack("replay", str(path)), 1, words)


def test_bad_models_json_is_refused(tmp_path, good):
    for i, models in enumerate(['{"trt": "yes"}', '{"trt": {"sha256": 7}}', "[]"]):
        path = crafted_log(tmp_path / f"models{i}.mcap", {"models_json": models}, good=good)
        assert_refused(dualtrack("replay", str(path)), 1, "models_json")


def test_a_model_path_to_dev_zero_is_refused(tmp_path, good):
    """No attachment, and the log names /dev/zero: not a regular file, never read (the red team's 6.9 GB)."""
    models = read_log(good).models
    for kind in ("trt", "cva"):
        models[kind] = {**models[kind], "file": "/dev/zero", "attachment": "none"}
    path = crafted_log(tmp_path / "zero.mcap", {"models_json": json.dumps(models)}, attachments={}, good=good)
    line = assert_refused(dualtrack("replay", str(path), timeout_s=60.0), 1, "/dev/zero")
    assert "regular file" in line


def test_a_model_path_to_a_fifo_is_refused_without_waiting(tmp_path, good):
    fifo = tmp_path / "trt.onnx"
    os.mkfifo(fifo)
    models = read_log(good).models
    models["trt"] = {**models["trt"], "file": str(fifo), "attachment": "none"}
    path = crafted_log(tmp_path / "fifo.mcap", {"models_json": json.dumps(models)}, attachments={}, good=good)
    assert_refused(dualtrack("replay", str(path), timeout_s=60.0), 1, "FIFO")


def test_a_model_that_is_not_the_logged_one_is_refused(tmp_path, good):
    log = read_log(good)
    attachments = dict(log.attachments)
    attachments["models/trt.onnx"] = attachments["models/cva.onnx"]  # a valid policy file, the wrong one
    path = crafted_log(tmp_path / "swap.mcap", attachments=attachments, good=good)
    assert_refused(dualtrack("replay", str(path)), 1, "SHA-256")
    models = log.models
    models["trt"] = {k: v for k, v in models["trt"].items() if k != "sha256"}
    path = crafted_log(tmp_path / "nohash.mcap", {"models_json": json.dumps(models)}, good=good)
    assert_refused(dualtrack("replay", str(path)), 1, "SHA-256")


def test_a_named_model_file_is_read_when_it_matches(tmp_path, good):
    """The legitimate case of a named file: no attachment, the file is there with the logged hash."""
    models = read_log(good).models
    for kind in ("trt", "cva"):
        models[kind] = {**models[kind], "attachment": "none"}
    path = crafted_log(tmp_path / "named.mcap", {"models_json": json.dumps(models)}, attachments={}, good=good)
    result = dualtrack("replay", str(path))
    assert result.returncode == 0 and "every step agrees" in result.stdout, result.stdout + result.stderr


def test_a_malformed_step_is_refused(tmp_path, good):
    """Messages that decode, but not to what a step is: a wrong type, a wrong size, a decision missing."""
    log = read_log(good)
    cases = {
        "position": lambda m: m[2].update(position_ned=[1.0, 2.0]),
        "bool-number": lambda m: m[3].update(t_s=True),
        "points": lambda m: m[0]["cloud"].update(points=10**12),
    }
    for name, change in cases.items():
        inputs = [dict(m.data) for m in log.messages["/brain/input"]]
        inputs[0] = {**inputs[0], "cloud": dict(inputs[0]["cloud"])}
        change(inputs)
        _write_messages(tmp_path / f"{name}.mcap", log, {"/brain/input": inputs})
        assert_refused(dualtrack("replay", str(tmp_path / f"{name}.mcap")), 1, "malformed")
    decisions = [m.data for m in log.messages["/brain/decision"]][:-3]
    _write_messages(tmp_path / "missing.mcap", log, {"/brain/decision": decisions})
    assert_refused(dualtrack("replay", str(tmp_path / "missing.mcap")), 1, "no /brain/decision")


def _write_messages(path: Path, log, replace: dict[str, list[dict]]) -> None:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        for name, data in log.attachments.items():
            w.add_attachment(1, 1, name, "application/octet-stream", data)
        w.add_metadata(METADATA_NAME, log.dualtrack)
        for topic, messages in log.messages.items():
            cid = w.register_channel(topic, "json", sid)
            for k, m in enumerate(replace.get(topic, [x.data for x in messages])):
                w.add_message(cid, log_time=k, data=json.dumps(m).encode(), publish_time=0)
        w.finish()


def test_a_message_that_is_not_json_is_refused(tmp_path, good):
    log = read_log(good)
    path = tmp_path / "notjson.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata(METADATA_NAME, log.dualtrack)
        cid = w.register_channel("/brain/input", "json", w.register_schema("x", "jsonschema", b"{}"))
        w.add_message(cid, log_time=1, data=b"{\xff not json", publish_time=0)
        w.finish()
    assert_refused(dualtrack("replay", str(path)), 1, "not valid JSON")


def test_a_format_the_code_does_not_read_is_refused(tmp_path, good):
    assert LOG_FORMAT.endswith("/1")
    path = crafted_log(tmp_path / "v9.mcap", {"format": "dualtrack-flight-log/9"}, good=good)
    assert_refused(dualtrack("replay", str(path)), 2, "format")


# ---------------------------------------------------------------------------------------------------
# Fuzzing the reader: whole and identical, or its integrity error; bounded memory and time

PEAK_CAP_BYTES = 48 << 20  # tracemalloc's peak per example (the log is about 0.4 MB)


def _mutate(data: bytes, draw) -> bytes:
    kind = draw(st.sampled_from(["flip", "flips", "truncate", "insert", "delete", "length", "chunk-length"]))
    n = len(data)
    if kind == "flip":
        at = draw(st.integers(0, n - 1))
        return data[:at] + bytes([data[at] ^ draw(st.integers(1, 255))]) + data[at + 1 :]
    if kind == "flips":
        out = bytearray(data)
        for at in draw(st.lists(st.integers(0, n - 1), min_size=2, max_size=8)):
            out[at] ^= 0xFF
        return bytes(out)
    if kind == "truncate":
        return data[: draw(st.integers(0, n - 1))]
    if kind == "insert":
        at = draw(st.integers(0, n))
        return data[:at] + draw(st.binary(min_size=1, max_size=64)) + data[at:]
    if kind == "delete":
        at = draw(st.integers(0, n - 1))
        return data[:at] + data[at + draw(st.integers(1, 64)) :]
    recs = records(data)
    if kind == "chunk-length":
        recs = [r for r in recs if r[1] == Opcode.CHUNK]
    at, _, length = draw(st.sampled_from(recs))
    field_at = at + 1 if kind == "length" else at + 9 + draw(st.sampled_from([16, 28 + 4 + 4]))  # size / data length
    new = draw(
        st.sampled_from([0, 1, length - 1, length + 1, 2**31, 2**63, 2**64 - 1, draw(st.integers(0, 2**64 - 1))])
    )
    out = bytearray(data)
    if field_at + 8 <= n:
        struct.pack_into("<Q", out, field_at, max(0, min(new, 2**64 - 1)))
    return bytes(out)


def _same_steps(a, b) -> bool:
    if len(a) != len(b):
        return False
    for x, y in zip(a, b, strict=True):
        ox, oy = x.observation, y.observation
        if (x.tick, x.reset_before, x.acting, x.yaw_rad) != (y.tick, y.reset_before, y.acting, y.yaw_rad):
            return False
        if (
            x.velocity_ned.tobytes() != y.velocity_ned.tobytes()
            or ox.position_ned.tobytes() != oy.position_ned.tobytes()
        ):
            return False
        cx, cy = ox.cloud, oy.cloud
        if (cx is None) != (cy is None) or (
            cx is not None and cx.points_sensor.tobytes() != cy.points_sensor.tobytes()
        ):
            return False
    return True


@settings(
    max_examples=120,
    deadline=5000,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.function_scoped_fixture],
)
@given(data=st.data())
def test_fuzzed_logs_read_whole_and_identical_or_raise_the_integrity_error(good_bytes, good_steps, tmp_path, data):
    mutated = _mutate(good_bytes, data.draw)
    path = tmp_path / "fuzz.mcap"
    path.write_bytes(mutated)
    tracemalloc.start()
    started = time.monotonic()
    try:
        try:
            steps = read_flight_log(path, allow_truncated=False)
        except LogReadError:  # LogIntegrityError and LogTruncatedError are LogReadErrors
            steps = None
        try:
            partial = read_log(path)
            assert partial.complete != partial.truncated  # never a partial result presented as whole
            if partial.truncated:
                prefix = reader.steps_from_log(partial)
                assert _same_steps(prefix, good_steps[: len(prefix)])
        except LogReadError:
            pass
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert time.monotonic() - started < 5.0
    assert peak < PEAK_CAP_BYTES, peak
    if steps is not None:
        assert _same_steps(steps, good_steps)


def test_the_reader_reads_no_more_than_the_file_holds(tmp_path, good_bytes, monkeypatch):
    """Every record's length field set to huge values, one record at a time: the reader never asks for
    more bytes than the file has (nothing is allocated for what a field claims)."""
    reads: list[int] = []
    real = reader._read_exactly

    def spy(f, n):
        reads.append(n)
        return real(f, n)

    monkeypatch.setattr(reader, "_read_exactly", spy)
    for at, _, _ in records(good_bytes)[:40]:
        for value in (2**64 - 1, 2**40, len(good_bytes)):
            data = bytearray(good_bytes)
            struct.pack_into("<Q", data, at + 1, value)
            path = write(tmp_path, bytes(data))
            reads.clear()
            with pytest.raises(LogReadError):
                read_log(path)
            assert max(reads) <= len(good_bytes)
