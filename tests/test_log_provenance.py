"""What the flight log holds is what was validated and flown, and what reads a log back is bounded in memory.

Provenance (the red team's "mission file swapped after validation": mission.yaml replaced by a symlink to
cloud.key between load_mission and the log's creation put the key in flight.mcap): the log's mission_yaml is
Mission.source_text, the exact text load_mission validated, and the policies attached are the bytes
PolicyModel.load gave onnxruntime; no file is opened again by its path. The log is created 0640, exclusively.

Decoded JSON (the red team's 47 KB log that took 9.4 GB: one zstd chunk of 4 messages of `[{},{},...]`, 120 MB
each; a 2.6 KB log with one 20 MB such message peaked at 706 MB): read_log refuses them before decoding, in
bounded memory, in seconds (flight/log/reader.py, MAX_MESSAGE_JSON_BYTES, MAX_JSON_CONTAINERS,
MAX_DECODED_JSON_BYTES).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import stat
import struct
import time
import tracemalloc
import zlib
from pathlib import Path

import numpy as np
import pytest
from mcap.opcode import Opcode
from mcap.writer import CompressionType, Writer

from flight.log import reader
from flight.log.reader import LogIntegrityError, read_flight_log, read_log
from flight.log.schemas import T_INPUT
from flight.log.writer import FlightLog
from tests.conftest import MISSIONS_DIR

MISSION_FILE = MISSIONS_DIR / "curriculum_trt_lines.yaml"
SECRET = "3f" * 32  # a cloud key's 64 hex characters


@pytest.fixture
def secret(tmp_path) -> Path:
    key = tmp_path / "cloud.key"
    key.write_text(SECRET + "\n", encoding="ascii")
    return key


def swap_for_link(path: Path, target: Path) -> None:
    """path replaced, atomically, by a symlink to target (what the red team did to mission.yaml)."""
    link = path.with_name(path.name + ".swap")
    link.symlink_to(target)
    os.replace(link, path)


def no_secret_in(path: Path) -> None:
    data = path.read_bytes()
    assert SECRET.encode() not in data
    log = read_log(path)
    assert all(SECRET not in v for v in log.dualtrack.values())
    assert all(SECRET.encode() not in a for a in log.attachments.values())


# ---------------------------------------------------------------------------------------------------
# Provenance


def test_the_logged_mission_is_the_text_that_was_validated_even_if_the_file_is_swapped(tmp_path, secret):
    from flight.mission import load_mission

    mission_file = tmp_path / "mission.yaml"
    shutil.copyfile(MISSION_FILE, mission_file)
    validated = mission_file.read_text(encoding="utf-8")
    mission = load_mission(mission_file)
    assert mission.source_text == validated
    swap_for_link(mission_file, secret)  # after validation, before the log is written
    assert mission_file.read_text(encoding="ascii").strip() == SECRET
    meta = {"mission": mission.name, "mission_file": str(mission_file.resolve())}
    log = FlightLog.open(tmp_path / "run", meta, mission)
    log.close()
    record = read_log(tmp_path / "run").dualtrack
    assert record["mission_yaml"] == validated
    no_secret_in(tmp_path / "run" / "flight.mcap")


def test_a_mission_not_read_from_text_logs_no_text_and_reads_no_file(tmp_path, secret):
    """A Mission built from data (or a copy with a field changed) has no source text: the log holds none,
    and does not go and read the file meta names."""
    from flight.mission import load_mission

    mission = load_mission(MISSION_FILE)
    changed = mission.model_copy(update={"timeout_s": mission.timeout_s + 1})
    assert changed.source_text is None and mission.model_copy().source_text == mission.source_text
    log = FlightLog.open(tmp_path / "run", {"mission_file": str(secret)}, changed)
    log.close()
    assert read_log(tmp_path / "run").dualtrack["mission_yaml"] == ""
    no_secret_in(tmp_path / "run" / "flight.mcap")


def test_the_attached_policies_are_the_bytes_that_were_loaded_even_if_the_files_are_swapped(tmp_path, secret):
    from flight.mission import load_mission
    from flight.replay import _logged_models
    from policies.brain import BrainConfig, load_agent
    from policies.observations import ObservationConfig
    from policies.reference import Reference
    from tests.policy_standins import standin_policies

    models = tmp_path / "models"
    models.mkdir()
    standin_policies(models, ObservationConfig())
    loaded = {kind: (models / f"{kind}.onnx").read_bytes() for kind in ("trt", "cva")}
    mission = load_mission(MISSION_FILE)
    config = dataclasses.replace(BrainConfig(), max_speed_mps=mission.vehicle.max_speed_mps)
    brain = load_agent("dual", Reference.from_mission(mission), models, config)
    for kind, data in loaded.items():
        policy = getattr(brain, kind)
        assert policy.model_bytes == data
        assert policy.model_sha256 == hashlib.sha256(data).hexdigest()
    swap_for_link(models / "trt.onnx", secret)  # after loading, before the log is written
    (models / "cva.onnx").write_bytes(loaded["trt"])  # another valid policy in its place
    meta = {"models": {"trt": str(models / "trt.onnx"), "cva": str(models / "cva.onnx")}}
    log = FlightLog.open(tmp_path / "run", meta, mission, brain=brain)
    log.close()
    read = read_log(tmp_path / "run")
    for kind, data in loaded.items():
        assert read.attachments[f"models/{kind}.onnx"] == data
        assert read.models[kind]["sha256"] == hashlib.sha256(data).hexdigest()
    no_secret_in(tmp_path / "run" / "flight.mcap")
    out = tmp_path / "replayed"
    out.mkdir()
    _logged_models(read, out)  # replay takes them: the hashes are those of the attachments
    assert (out / "trt.onnx").read_bytes() == loaded["trt"]


def test_a_policy_named_but_not_given_is_not_read_by_its_path(tmp_path, secret):
    log = FlightLog.open(tmp_path / "run", {"models": {"trt": str(secret)}})
    log.close()
    read = read_log(tmp_path / "run")
    assert read.attachments == {}
    assert read.models["trt"]["sha256"] is None and "not given" in read.models["trt"]["error"]
    no_secret_in(tmp_path / "run" / "flight.mcap")


def test_the_log_file_is_created_0640_exclusively(tmp_path):
    old = os.umask(0)
    try:
        log = FlightLog.open(tmp_path / "open", {"test": True})
        assert stat.S_IMODE(os.stat(log.path).st_mode) == 0o640  # from its creation, not from the umask
        log.close()
        assert stat.S_IMODE(os.stat(tmp_path / "open" / "flight.mcap").st_mode) == 0o640
        os.umask(0o077)
        log = FlightLog.open(tmp_path / "private", {"test": True})
        log.close()
        assert stat.S_IMODE(os.stat(log.path).st_mode) == 0o600  # a stricter umask is kept
    finally:
        os.umask(old)
    (tmp_path / "link").mkdir()
    target = tmp_path / "elsewhere.mcap"
    (tmp_path / "link" / "flight.mcap").symlink_to(target)  # dangling: `exists()` says no
    with pytest.raises(FileExistsError):
        FlightLog.open(tmp_path / "link", {"test": True})
    assert not target.exists()  # the link was not followed


# ---------------------------------------------------------------------------------------------------
# Decoded JSON, bounded

PEAK_BYTES = 64 << 20  # tracemalloc's peak reading a crafted log (the red team's: 706 MB and 9.4 GB)
SECONDS = 10.0


def _refused(path: Path, *words: str) -> None:
    """read_log (all topics) and read_flight_log refuse path with LogIntegrityError naming words, within
    PEAK_BYTES and SECONDS."""
    for read in (read_log, read_flight_log):
        tracemalloc.start()
        begin = time.perf_counter()
        try:
            with pytest.raises(LogIntegrityError) as caught:
                read(path)
            _, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        elapsed = time.perf_counter() - begin
        for w in words:
            assert w in str(caught.value), caught.value
        assert peak < PEAK_BYTES, f"{read.__name__}: {peak:,} bytes"
        assert elapsed < SECONDS, f"{read.__name__}: {elapsed:.1f} s"


def containers_json(n_bytes: int) -> bytes:
    """`[{},{},...,{}]` of n_bytes (about)."""
    n = max(1, (n_bytes - 2) // 3)
    return b"[" + b"{}," * (n - 1) + b"{}]"


def test_a_message_of_20_mb_of_empty_objects_is_refused_before_decoding(tmp_path):
    path = tmp_path / "objects.mcap"
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start()
        channel = w.register_channel(T_INPUT, "json", w.register_schema("x", "jsonschema", b"{}"))
        w.add_message(channel, log_time=1, data=containers_json(20 << 20), publish_time=1)
        w.finish()
    assert path.stat().st_size < 16 << 10  # a few kilobytes (the red team's: 2.6 KB)
    _refused(path, "objects and arrays", "over the cap")


def _record(opcode: int, body: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(body)) + body


def _chunk_of_messages(messages: list[tuple[int, bytes]], channel_id: int) -> bytes:
    """The body of a zstd Chunk record holding, on channel_id, one message for each (n, unit) of messages:
    a JSON list of n bytes of `unit` repeated. Compressed as it is generated, never held whole (480 MB of
    `{},` compress to some 50 KB)."""
    import zstandard

    compressor = zstandard.ZstdCompressor(level=3).compressobj()
    out, crc, size = [], 0, 0

    def feed(piece: bytes) -> None:
        nonlocal crc, size
        crc, size = zlib.crc32(piece, crc), size + len(piece)
        out.append(compressor.compress(piece))

    for k, (n, unit) in enumerate(messages):
        count = (n - 2) // len(unit)
        feed(struct.pack("<BQHIQQ", Opcode.MESSAGE, 22 + 2 + count * len(unit) - 1, channel_id, k, k + 1, k + 1))
        feed(b"[")
        block = unit * ((1 << 20) // len(unit))
        left = count
        while left:
            take = min(left, len(block) // len(unit))
            piece = block[: take * len(unit)]
            if take == left:
                piece = piece[:-1]  # no comma after the last
            feed(piece)
            left -= take
        feed(b"]")
    out.append(compressor.flush())
    data = b"".join(out)
    comp = b"zstd"
    head = struct.pack("<QQQI", 1, len(messages), size, crc)
    return head + struct.pack("<I", len(comp)) + comp + struct.pack("<Q", len(data)) + data


def _log_with_chunk(path: Path, messages: list[tuple[int, bytes]]) -> Path:
    """An MCAP file: its header, schema and channel (as the mcap writer writes them), then one crafted chunk
    and nothing after it (no footer: read sequentially, as a log cut short is)."""
    with open(path, "wb") as f:
        w = Writer(f, use_chunking=False)
        w.start()
        channel = w.register_channel(T_INPUT, "json", w.register_schema("x", "jsonschema", b"{}"))
        w.finish()
    data, at = path.read_bytes(), 8
    while data[at] != Opcode.DATA_END:
        at += 9 + struct.unpack_from("<Q", data, at + 1)[0]
    path.write_bytes(data[:at] + _record(Opcode.CHUNK, _chunk_of_messages(messages, channel)))
    return path


def test_the_red_teams_chunk_of_4_messages_of_120_mb_is_refused_at_once(tmp_path):
    path = _log_with_chunk(tmp_path / "bomb.mcap", [(120_000_000, b"{},")] * 4)
    assert path.stat().st_size < 256 << 10  # the red team's: 47 KB
    _refused(path, "over the cap")


def test_a_chunk_under_its_cap_of_messages_of_empty_objects_is_refused_at_the_first(tmp_path):
    """4 messages of 24 MB of `[{},...]` in one chunk (96 MB, under MAX_CHUNK_BYTES; each under the byte
    cap): the first one's 8M objects are over the cap on containers, counted in place in the chunk."""
    path = _log_with_chunk(tmp_path / "objects.mcap", [(24_000_000, b"{},")] * 4)
    tracemalloc.start()
    try:
        with pytest.raises(LogIntegrityError, match="objects and arrays"):
            read_log(path)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 96_000_000 + (16 << 20)  # the chunk, held once, and little else


def test_the_decoded_budget_bounds_messages_under_the_caps(tmp_path, monkeypatch):
    """Messages of many values each (`[0,0,...]`, one container), every one under the caps: the read stops
    where their estimated decoded size passes MAX_DECODED_JSON_BYTES (16 MB here)."""
    monkeypatch.setattr(reader, "MAX_DECODED_JSON_BYTES", 16 << 20)
    path = _log_with_chunk(tmp_path / "values.mcap", [(200_000, b"0,")] * 20)  # 100k values: 12.8 MB each
    with pytest.raises(LogIntegrityError, match="would decode to more than"):
        read_log(path)
    path = _log_with_chunk(tmp_path / "few.mcap", [(200_000, b"0,")])
    assert len(read_log(path).topic(T_INPUT)[0]) == 99_999


def test_the_largest_scan_the_receiver_takes_is_logged_and_read_back(tmp_path):
    """A cloud of 2^20 points (flight/cloud_wire.py's max_points_per_scan) is under the caps: its
    /brain/input message (16.8 MB of base64) reads back exactly."""
    from perception.cloud import Cloud
    from policies.brain import Decision, Observation

    points = np.random.default_rng(5).normal(size=(1 << 20, 3)).astype(np.float32)
    log = FlightLog.open(tmp_path, {"test": True})
    obs = Observation(1.0, 0.0, np.zeros(3), np.zeros(3), np.eye(4)[0], Cloud(points, 0.99, 7))
    log.log_tick(obs, Decision(np.zeros(3), 0.0, "trt", 0.5), {"index": 0}, brain="reset+step")
    log.close()
    raw = read_log(tmp_path).topic(T_INPUT)[0]
    assert len(json.dumps(raw)) > 16 << 20
    (step,) = read_flight_log(tmp_path, allow_truncated=False)
    assert np.array_equal(step.observation.cloud.points_sensor, points)
