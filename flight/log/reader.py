"""Reading a flight log back (replay, `dualtrack fly`, tests): `read_log` and what is built on it
(`read_events`, `read_ticks`, `steps_from_log`, `read_flight_log`, `read_clouds`), and the bounded reads
of regular files the other readers of hostile files use (`open_regular_file`, `read_regular_file`,
`bounded_json`).

The reader trusts nothing the file says (docs/companion.md, "Log integrity"): it reads regular files only,
of at most MAX_LOG_BYTES, one record at a time (never more than the file holds, never more than the caps
below), verifies every CRC the file carries (chunks, attachments, the data section, the summary), every
length against its container, and, for a file with its footer, the summary (statistics, chunk, attachment
and metadata indexes, summary offsets) against what the data section really held. What fails is a
LogIntegrityError; a file without its footer (the flight process died) is read up to its last whole
record and flagged `truncated`, or refused (LogTruncatedError) where the caller wants whole logs only.
"""

from __future__ import annotations

import base64
import dataclasses
import io
import json
import os
import stat
import struct
import zlib
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from flight.log.schemas import (
    FLIGHT_FILE,
    METADATA_NAME,
    POINT_DTYPE,
    T_DECISION,
    T_EVENTS,
    T_INPUT,
    T_SCENE,
    T_TELEMETRY,
    T_TIMING,
    num,
    nums,
)
from perception.cloud import Cloud, Coverage, SensorMount
from policies.brain import Observation

MCAP_MAGIC = b"\x89MCAP0\r\n"
MAX_LOG_BYTES = 8 << 30  # the file
MAX_RECORD_BYTES = 512 << 20  # one record outside a chunk (a chunk's compressed bytes, an attachment, ...)
MAX_MESSAGE_BYTES = 128 << 20  # one message record's data, any topic (decoded or not): MAX_SCENE_JSON_BYTES
# One chunk's uncompressed size, checked before anything is decompressed: the writer closes a chunk once it
# holds CHUNK_SIZE_BYTES (1 MiB, flight/log/writer.py), so a chunk is at most that, its last message and the
# schemas (20 kB).
MAX_CHUNK_BYTES = MAX_MESSAGE_BYTES + (32 << 20)
MAX_UNCOMPRESSED_BYTES = 32 << 30  # all chunks together
MAX_SUMMARY_BYTES = 256 << 20  # the summary section
# JSON a message may decode to. Bytes count little: JSON decodes to up to ~25 times its size in Python
# objects (`[{},{},...]`: 3 bytes a dict of 64), so the caps count, on the bytes and before json.loads,
# the containers ('{' and '[') and the values (',' + containers + 1: every value but a container's first
# follows a comma; a bracket or a comma inside a string counts too, which only overestimates).
# On a real flight the largest message is a cloud (/brain/input, /lidar/points: a few hundred kB and about
# ten containers), and /scene the one with the most containers (it grows with the mission): the figures are
# in docs/BENCHMARKS.md, "Log message sizes" (tests/benchmarks/log_sizes.py). The cloud receiver takes scans
# of up to 2^20 points (flight/cloud_wire.py), 16.8 MB of base64.
MAX_MESSAGE_JSON_BYTES = 32 << 20  # a decoded message (/scene: MAX_SCENE_JSON_BYTES): 2x the largest scan
MAX_SCENE_JSON_BYTES = MAX_MESSAGE_BYTES  # /scene: the reference every 0.1 m, the obstacles, mesh triangles
MAX_JSON_CONTAINERS = 4096  # dicts and lists in a decoded message, or a metadata JSON
MAX_SCENE_JSON_CONTAINERS = 1 << 21  # in /scene: a point is a dict (a 2000 m reference: 20k; meshes: 3/triangle)
# The decoded messages of one read_log together, as estimated before each is decoded: its bytes plus
# DECODED_BYTES_PER_VALUE for each value it may hold (above what CPython 3.11 holds for a value beyond its
# text in the worst shapes: unique keys with floats, nested empty containers, short strings; a real flight's
# topics and how many minutes of one fit: docs/BENCHMARKS.md, "Log message sizes"); a crafted file is
# refused at 4 GiB (and, far sooner, by the caps on one message), never at MemoryError.
MAX_DECODED_JSON_BYTES = 4 << 30
DECODED_BYTES_PER_VALUE = 128
MAX_RECORDS = 50_000_000  # records in the file, those inside chunks included
MAX_ATTACHMENTS, MAX_METADATA = 64, 64
MAX_JSON_DEPTH = 64  # nesting of any JSON the reader decodes
MAX_METADATA_JSON_BYTES = 4 << 20  # meta_json, models_json, versions_json
MAX_MISSION_TEXT_BYTES = 4 << 20  # the mission file's text in the metadata
MAX_MODEL_BYTES = 256 << 20  # a policy file, attached or named by the log
_ZSTD_MAX_WINDOW = 1 << 27  # zstd's own default limit for decompression
_PIECE = 1 << 20  # decompression proceeds in pieces of this size


class LogReadError(ValueError):
    """Not a flight log that can be read: cannot be opened, not a regular file, not MCAP (exit 2 in replay)."""


class LogIntegrityError(LogReadError):
    """An MCAP file whose content is damaged or crafted: a CRC, length, count or cap that does not hold, a
    record or message that cannot be decoded (exit 1 in replay)."""


class LogTruncatedError(LogIntegrityError):
    """A file without its footer (the writer died), where the caller asked for a whole log."""


@dataclass
class LoggedMessage:
    log_time_ns: int
    data: dict


@dataclass
class McapLog:
    """What `read_log` found. complete: the file ends with its footer and every check passed; truncated: it
    has no footer (a process killed mid-write) and was read up to its last whole record; problem: what
    ended the reading of a truncated file, or None."""

    path: Path
    messages: dict[str, list[LoggedMessage]] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    complete: bool = False
    problem: str | None = None
    truncated: bool = False

    def topic(self, name: str) -> list[dict]:
        return [m.data for m in self.messages.get(name, [])]

    @property
    def dualtrack(self) -> dict[str, str]:
        return self.metadata.get(METADATA_NAME, {})

    @property
    def meta(self) -> dict:
        """meta_json as an object ({} when absent); LogIntegrityError if it is not a bounded JSON object."""
        return _metadata_object(self.dualtrack, "meta_json")

    @property
    def models(self) -> dict[str, dict]:
        return _metadata_object(self.dualtrack, "models_json")


def _metadata_object(record: dict[str, str], key: str) -> dict:
    text = record.get(key)
    if not text:
        return {}
    value = bounded_json(text, f"the dualtrack metadata's {key}", MAX_METADATA_JSON_BYTES)
    if not isinstance(value, dict):
        raise LogIntegrityError(f"the dualtrack metadata's {key} is a JSON {type(value).__name__}, not an object")
    return value


def _no_constant(name: str):
    raise ValueError(f"the bare constant {name} (the log writes non-finite numbers as strings)")


def json_shape(data: bytes | bytearray | str, start: int = 0, end: int | None = None) -> tuple[int, int]:
    """(containers, values) of the JSON in data[start:end], upper bounds counted on its text without decoding
    or copying it: every '{' and '[', and every ',' plus the containers plus one."""
    end = len(data) if end is None else end
    brace, bracket, comma = ("{", "[", ",") if isinstance(data, str) else (b"{", b"[", b",")
    containers = data.count(brace, start, end) + data.count(bracket, start, end)
    return containers, data.count(comma, start, end) + containers + 1


def bounded_json(
    data: bytes | str,
    what: str,
    max_bytes: int,
    max_depth: int = MAX_JSON_DEPTH,
    max_containers: int | None = MAX_JSON_CONTAINERS,
) -> Any:
    """json.loads of at most max_bytes holding at most max_containers dicts and lists (counted on the text,
    before decoding; None: not counted here, the caller did), nested at most max_depth deep, strict JSON (no
    NaN tokens); anything else raises LogIntegrityError naming `what`."""
    if len(data) > max_bytes:
        raise LogIntegrityError(f"{what}: {len(data)} bytes of JSON, over the cap of {max_bytes}")
    if max_containers is not None:
        containers, _ = json_shape(data)
        if containers > max_containers:
            raise LogIntegrityError(
                f"{what}: JSON of up to {containers} objects and arrays, over the cap of {max_containers}"
            )
    try:
        value = json.loads(data, parse_constant=_no_constant)
    except RecursionError:
        raise LogIntegrityError(f"{what}: JSON nested too deeply") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise LogIntegrityError(f"{what}: not valid JSON ({str(exc)[:80]})") from None
    if isinstance(value, (dict, list)):
        level, depth = [value], 1
        while level:
            if depth > max_depth:
                raise LogIntegrityError(f"{what}: JSON nested deeper than {max_depth}")
            nxt = []
            for v in level:
                for c in v.values() if isinstance(v, dict) else v:
                    if isinstance(c, (dict, list)):
                        nxt.append(c)
            level, depth = nxt, depth + 1
    return value


def open_regular_file(path: str | Path, max_bytes: int, what: str = "file"):
    """(binary file object, size) of a regular file of at most max_bytes. Opened without blocking (a FIFO
    or a device is refused, never waited on or read) and checked on the opened descriptor, so that the
    path cannot be swapped in between. Raises LogReadError (missing, unreadable, not a regular file) or
    LogIntegrityError (larger than max_bytes)."""
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags)
    except (OSError, ValueError) as exc:
        raise LogReadError(f"{path}: cannot open the {what}: {getattr(exc, 'strerror', None) or exc}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            kind = next(
                (
                    n
                    for test, n in (
                        (stat.S_ISDIR, "a folder"),
                        (stat.S_ISFIFO, "a FIFO"),
                        (stat.S_ISCHR, "a device"),
                        (stat.S_ISBLK, "a device"),
                        (stat.S_ISSOCK, "a socket"),
                    )
                    if test(st.st_mode)
                ),
                "not a regular file",
            )
            raise LogReadError(f"{path}: the {what} is {kind}, not a regular file: refused")
        if st.st_size > max_bytes:
            raise LogIntegrityError(f"{path}: the {what} is {st.st_size} bytes, over the cap of {max_bytes}")
        f = os.fdopen(fd, "rb", buffering=0)
    except BaseException:
        os.close(fd)
        raise
    return f, st.st_size


def read_regular_file(path: str | Path, max_bytes: int, what: str = "file") -> bytes:
    """The bytes of a regular file of at most max_bytes (open_regular_file's checks)."""
    f, size = open_regular_file(path, max_bytes, what)
    with f:
        data = _read_exactly(f, size)
        if data is None or f.read(1):
            raise LogIntegrityError(f"{path}: the {what} changed size while it was read")
    return data


def _read_exactly(f, n: int) -> bytes | None:
    parts, got = [], 0
    while got < n:
        piece = f.read(min(n - got, 64 << 20))
        if not piece:
            return None
        parts.append(piece)
        got += len(piece)
    return b"".join(parts)


class _Short(Exception):
    """A record's fields run past the record's end."""


class _Fields(ReadDataStream):
    """mcap's field reader over one record's bytes, where a short read is an error (mcap's returns less)."""

    def __init__(self, data: bytes):
        super().__init__(io.BytesIO(data))
        self._size = len(data)

    def read(self, length: int) -> bytes:
        if length < 0 or length > self._size - self.count:
            raise _Short()
        return super().read(length) if length else b""

    def read_prefixed_string(self) -> str:
        return str(self.read(self.read4()), "utf-8")

    @property
    def left(self) -> int:
        return self._size - self.count


_RECORDS = {
    Opcode.HEADER: Header,
    Opcode.SCHEMA: Schema,
    Opcode.CHANNEL: Channel,
    Opcode.CHUNK: Chunk,
    Opcode.MESSAGE_INDEX: MessageIndex,
    Opcode.METADATA: Metadata,
    Opcode.DATA_END: DataEnd,
    Opcode.STATISTICS: Statistics,
    Opcode.CHUNK_INDEX: ChunkIndex,
    Opcode.ATTACHMENT_INDEX: AttachmentIndex,
    Opcode.METADATA_INDEX: MetadataIndex,
    Opcode.SUMMARY_OFFSET: SummaryOffset,
    Opcode.FOOTER: Footer,
}


def _name(opcode: int) -> str:
    try:
        return Opcode(opcode).name
    except ValueError:
        return f"unknown (opcode 0x{opcode:02x})"


def _parse(opcode: int, body: bytes, where: str):
    """The record of `opcode` from its body; every field inside the body, and the body used to its end."""
    fields = _Fields(body)
    try:
        if opcode == Opcode.MESSAGE:
            if len(body) < 22:
                raise _Short()
            record = Message.read(fields, len(body))
        elif opcode == Opcode.ATTACHMENT:
            record = Attachment.read(fields)  # its CRC is checked by the caller
        else:
            record = _RECORDS[opcode].read(fields)
    except (_Short, struct.error):
        raise LogIntegrityError(f"{where}: a {_name(opcode)} record whose fields run past its length") from None
    except UnicodeDecodeError:
        raise LogIntegrityError(f"{where}: a {_name(opcode)} record with a string that is not UTF-8") from None
    if fields.left:
        raise LogIntegrityError(f"{where}: a {_name(opcode)} record with {fields.left} bytes after its fields")
    return record


def _decompress(compression: str, data: bytes, size: int, where: str) -> bytes | bytearray:
    """A chunk's records, decompressed in pieces (zstd: into one buffer of `size`) and never beyond `size`
    (its declared uncompressed size, already checked against the caps): a chunk that expands further is
    refused, not expanded."""
    if compression == "":
        out = data
    else:
        parts, got = [], 0
        try:
            if compression == "zstd":
                import zstandard

                # Into one buffer of the declared size (no pieces joined: the chunk is held once, not twice),
                # then one byte more is asked for: a chunk that has it expands past what it declared.
                reader = zstandard.ZstdDecompressor(max_window_size=_ZSTD_MAX_WINDOW).stream_reader(data)
                buffer = bytearray(size)
                view = memoryview(buffer)
                while got < size:
                    n = reader.readinto(view[got : min(size, got + _PIECE)])
                    if not n:
                        break
                    got += n
                view.release()
                if got == size and reader.read(1):
                    raise LogIntegrityError(f"{where}: a chunk that declares {size} uncompressed bytes but holds more")
                if got < size:
                    raise LogIntegrityError(f"{where}: a chunk that declares {size} uncompressed bytes but holds {got}")
                parts = [buffer]
            elif compression == "lz4":
                import lz4.frame

                d, feed = lz4.frame.LZ4FrameDecompressor(), data
                while got <= size and not d.eof:
                    piece = d.decompress(feed, max_length=min(_PIECE, size + 1 - got))
                    feed = b""
                    if not piece and d.needs_input:
                        break
                    parts.append(piece)
                    got += len(piece)
            else:
                raise LogIntegrityError(f"{where}: a chunk compressed with {compression[:20]!r}, not zstd or lz4")
        except LogIntegrityError:
            raise
        except Exception as exc:  # zstandard.ZstdError, lz4's RuntimeError: damaged compressed data
            raise LogIntegrityError(
                f"{where}: a chunk whose {compression} data is damaged ({type(exc).__name__})"
            ) from None
        out = parts[0] if len(parts) == 1 else b"".join(parts)
    if len(out) != size:
        more = "more" if len(out) > size else f"{len(out)}"
        raise LogIntegrityError(f"{where}: a chunk that declares {size} uncompressed bytes but holds {more}")
    return out


@dataclass
class _ChunkSeen:
    offset: int
    length: int  # the whole record, opcode and length included (as a ChunkIndex says)
    chunk: Chunk
    compressed_size: int
    messages: dict[int, tuple[int, int]]  # offset in the chunk -> (channel id, log time)
    indexed: set[int] = field(default_factory=set)  # channel ids whose MessageIndex followed it


class _LogReader:
    """One pass over one file: the data section record by record, then the summary against it."""

    def __init__(self, f, size: int, path: Path, wanted: set[str] | None, out: McapLog):
        self.f, self.size, self.path, self.wanted, self.out = f, size, path, wanted, out
        self.records = 0
        self.uncompressed = 0
        self.decoded = 0  # the estimated memory of the messages decoded so far (MAX_DECODED_JSON_BYTES)
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.counts: dict[int, int] = {}
        self.message_count = 0
        self.times: tuple[int, int] | None = None
        self.chunks: list[_ChunkSeen] = []
        self.attachment_records: list[tuple[int, int, Attachment]] = []
        self.metadata_records: list[tuple[int, int, str]] = []
        self.index_records: dict[int, int] = {}  # MessageIndex offset -> channel id
        self.after_chunk: _ChunkSeen | None = None  # MessageIndex records may follow this chunk

    # ---- bytes --------------------------------------------------------------------------------------

    def at(self, offset: int, n: int) -> bytes:
        self.f.seek(offset)
        data = _read_exactly(self.f, n)
        if data is None:
            raise LogIntegrityError(f"{self.path}: the file shrank while it was read")
        return data

    def fail(self, offset: int, what: str) -> LogIntegrityError:
        return LogIntegrityError(f"{self.path}: corrupt at byte {offset}: {what}")

    def count(self, offset: int, n: int = 1) -> None:
        self.records += n
        if self.records > MAX_RECORDS:
            raise self.fail(offset, f"more than {MAX_RECORDS} records")

    # ---- the whole file -----------------------------------------------------------------------------

    def read(self) -> None:
        size = self.size
        head = self.at(0, min(size, 8))
        tail_magic = size >= 16 and self.at(size - 8, 8) == MCAP_MAGIC
        if head != MCAP_MAGIC:
            if tail_magic:
                raise LogIntegrityError(f"{self.path}: corrupt: the MCAP magic at its start is damaged")
            raise LogReadError(f"{self.path}: not an MCAP file ({size} bytes, no MCAP magic at its start)")
        footer, footer_at = None, size - 8 - 29
        if tail_magic and size >= 8 + 9 + 29 + 8:
            rec = self.at(footer_at, 29)
            opcode, length = struct.unpack_from("<BQ", rec)
            if opcode != Opcode.FOOTER or length != 20:
                raise self.fail(footer_at, "the file ends with the MCAP magic, but not after a Footer record")
            footer = _parse(Opcode.FOOTER, rec[9:], f"{self.path}: byte {footer_at}")
        elif tail_magic:
            raise LogIntegrityError(f"{self.path}: corrupt: {size} bytes, too short for an MCAP file with a footer")
        if footer is None:
            self.read_data(8, size, whole=False)
            return
        start, offsets_start = footer.summary_start, footer.summary_offset_start
        if start == 0 and offsets_start != 0:
            raise self.fail(footer_at, "the footer has summary offsets but no summary")
        if start != 0 and not 8 < start <= footer_at:
            raise self.fail(footer_at, f"the footer's summary start {start} is outside the file")
        if offsets_start != 0 and not start <= offsets_start <= footer_at:
            raise self.fail(footer_at, f"the footer's summary offset start {offsets_start} is outside the summary")
        data_end = start if start else footer_at
        self.read_data(8, data_end, whole=True)
        self.read_summary(footer, footer_at)
        self.out.complete = True

    # ---- the data section ---------------------------------------------------------------------------

    def read_data(self, offset: int, limit: int, whole: bool) -> None:
        """Records from `offset` up to `limit` (the summary's start, or the file's end for a file without
        its footer: then a record cut short ends the reading, and the log is truncated)."""
        crc = zlib.crc32(MCAP_MAGIC)
        first = True
        while True:
            if offset == limit:
                if whole:
                    raise self.fail(offset, "the data section has no DataEnd record")
                return self.truncated(offset, f"the file ends after its record at byte {offset}")
            if limit - offset < 9:
                if whole:
                    raise self.fail(offset, "a record header that runs past the data section")
                return self.truncated(offset, f"the file ends inside a record header at byte {offset}")
            header = self.at(offset, 9)
            opcode, length = struct.unpack("<BQ", header)
            if opcode not in _DATA_OPCODES:
                raise self.fail(offset, f"a {_name(opcode)} record in the data section")
            cap = MAX_RECORD_BYTES if opcode in (Opcode.CHUNK, Opcode.ATTACHMENT) else MAX_MESSAGE_BYTES + 22
            if length > cap:
                raise self.fail(offset, f"a {_name(opcode)} record of {length} bytes, over the cap of {cap}")
            if length > limit - offset - 9:
                if whole:
                    raise self.fail(offset, f"a {_name(opcode)} record of {length} bytes runs past the data section")
                return self.truncated(offset, f"the file ends inside a {_name(opcode)} record at byte {offset}")
            if first != (opcode == Opcode.HEADER):
                raise self.fail(offset, "the Header record is not the first" if first else "a second Header record")
            first = False
            self.count(offset)
            body = self.at(offset + 9, length)
            where = f"{self.path}: corrupt at byte {offset}"
            if opcode == Opcode.DATA_END:
                end = _parse(opcode, body, where)
                if end.data_section_crc and end.data_section_crc != crc:
                    raise self.fail(offset, "the data section's CRC does not match its bytes (the file is damaged)")
                offset += 9 + length
                if whole:
                    if offset != limit:
                        raise self.fail(offset, f"{limit - offset} bytes between the DataEnd record and the summary")
                    return None
                return self.truncated_after_data(offset)
            crc = zlib.crc32(body, zlib.crc32(header, crc))
            self.data_record(opcode, body, offset, length, where)
            offset += 9 + length

    def truncated(self, offset: int, what: str) -> None:
        self.out.truncated = True
        self.out.problem = f"truncated: {what}, of {self.size} bytes (no footer: did the flight process die?)"

    def truncated_after_data(self, offset: int) -> None:
        """A file without its footer whose data section is whole: the summary was cut short, unless the
        footer and the magic are there with bytes after them (then the file is damaged)."""
        while offset + 9 <= self.size:
            opcode, length = struct.unpack("<BQ", self.at(offset, 9))
            if opcode not in _SUMMARY_OPCODES and opcode != Opcode.FOOTER:
                raise self.fail(offset, f"a {_name(opcode)} record in the summary section")
            if opcode == Opcode.FOOTER and length == 20 and offset + 9 + 20 + 8 <= self.size:
                if self.at(offset + 29, 8) == MCAP_MAGIC:
                    raise self.fail(offset + 37, f"{self.size - offset - 37} bytes after the MCAP magic at its end")
            if length > self.size - offset - 9:
                break
            offset += 9 + length
        self.truncated(offset, "the data section is whole, but the summary or the footer is cut short")

    def data_record(self, opcode: int, body: bytes, offset: int, length: int, where: str) -> None:
        if opcode != Opcode.MESSAGE_INDEX:
            self.after_chunk = None
        if opcode == Opcode.CHUNK:
            self.chunk(body, offset, length, where)
        elif opcode == Opcode.MESSAGE_INDEX:
            self.message_index(_parse(opcode, body, where), offset)
        elif opcode == Opcode.ATTACHMENT:
            self.attachment(body, offset, length, where)
        elif opcode == Opcode.METADATA:
            record = _parse(opcode, body, where)
            if len(self.metadata_records) >= MAX_METADATA:
                raise self.fail(offset, f"more than {MAX_METADATA} metadata records")
            if record.name in self.out.metadata:
                raise self.fail(offset, f"a second metadata record {record.name[:40]!r}")
            self.out.metadata[record.name] = dict(record.metadata)
            self.metadata_records.append((offset, 9 + length, record.name))
        elif opcode != Opcode.HEADER:
            self.inner(opcode, _parse(opcode, body, where), offset, None)
        else:
            _parse(opcode, body, where)

    def inner(
        self, opcode: int, record, offset: int, chunk: _ChunkSeen | None, at: int = 0, admitted: bool = False
    ) -> None:
        """A Schema, Channel or Message record (in a chunk, or not; admitted: a message whose JSON the chunk
        already checked)."""
        if opcode == Opcode.SCHEMA:
            if record.id == 0:
                raise self.fail(offset, "a Schema record with id 0")
            if self.schemas.setdefault(record.id, record) != record:
                raise self.fail(offset, f"two different Schema records with id {record.id}")
        elif opcode == Opcode.CHANNEL:
            if record.schema_id != 0 and record.schema_id not in self.schemas:
                raise self.fail(offset, f"channel {record.id} names schema {record.schema_id}, which is not defined")
            if self.channels.setdefault(record.id, record) != record:
                raise self.fail(offset, f"two different Channel records with id {record.id}")
        else:
            self.message(record, offset, admitted)
            if chunk is not None:
                chunk.messages[at] = (record.channel_id, record.log_time)

    def decodes(self, channel: Channel | None) -> bool:
        return channel is not None and (self.wanted is None or channel.topic in self.wanted)

    def admit(self, channel: Channel, data: bytes | bytearray, start: int, end: int, offset: int) -> None:
        """Refuse, before it is copied or decoded, a message of `channel` (data[start:end]) over the caps on
        its JSON (MAX_MESSAGE_JSON_BYTES, MAX_JSON_CONTAINERS; /scene's own), or one whose decoding would
        take the read past MAX_DECODED_JSON_BYTES; count what it will cost."""
        if channel.message_encoding != "json":
            raise self.fail(offset, f"channel {channel.topic[:40]!r} is not JSON ({channel.message_encoding[:20]!r})")
        scene = channel.topic == T_SCENE
        max_bytes = MAX_SCENE_JSON_BYTES if scene else MAX_MESSAGE_JSON_BYTES
        max_containers = MAX_SCENE_JSON_CONTAINERS if scene else MAX_JSON_CONTAINERS
        what = f"a {channel.topic[:40]} message"
        if end - start > max_bytes:
            raise self.fail(offset, f"{what} of {end - start} bytes of JSON, over the cap of {max_bytes}")
        containers, values = json_shape(data, start, end)
        if containers > max_containers:
            raise self.fail(
                offset, f"{what} of up to {containers} objects and arrays, over the cap of {max_containers}"
            )
        self.decoded += end - start + DECODED_BYTES_PER_VALUE * values
        if self.decoded > MAX_DECODED_JSON_BYTES:
            raise self.fail(
                offset, f"messages that would decode to more than {MAX_DECODED_JSON_BYTES} bytes together (at {what})"
            )

    def message(self, record: Message, offset: int, admitted: bool = False) -> None:
        channel = self.channels.get(record.channel_id)
        if channel is None:
            raise self.fail(offset, f"a message on channel {record.channel_id}, which no Channel record defines")
        self.message_count += 1
        self.counts[record.channel_id] = self.counts.get(record.channel_id, 0) + 1
        t = record.log_time
        self.times = (t, t) if self.times is None else (min(self.times[0], t), max(self.times[1], t))
        if not self.decodes(channel):
            return
        if not admitted:
            self.admit(channel, record.data, 0, len(record.data), offset)
        data = bounded_json(
            record.data,
            f"{self.path}: corrupt at byte {offset}: a {channel.topic[:40]} message",
            MAX_SCENE_JSON_BYTES,
            max_containers=None,  # admit counted them
        )
        self.out.messages.setdefault(channel.topic, []).append(LoggedMessage(record.log_time, data))

    def chunk(self, body: bytes, offset: int, length: int, where: str) -> None:
        fields = _Fields(body)
        try:  # the declared sizes first, before the data is copied, let alone decompressed
            fields.read(8 + 8)
            size, crc = fields.read8(), fields.read4()
        except _Short:
            raise self.fail(offset, "a Chunk record whose fields run past its length") from None
        if size > MAX_CHUNK_BYTES:
            raise self.fail(
                offset, f"a chunk that declares {size} uncompressed bytes, over the cap of {MAX_CHUNK_BYTES}"
            )
        self.uncompressed += size
        if self.uncompressed > MAX_UNCOMPRESSED_BYTES:
            raise self.fail(offset, f"chunks that expand to more than {MAX_UNCOMPRESSED_BYTES} bytes together")
        chunk = _parse(Opcode.CHUNK, body, where)
        data = _decompress(chunk.compression, chunk.data, size, where)
        if crc != 0 and zlib.crc32(data) != crc:
            raise self.fail(offset, "a chunk whose CRC does not match its content (the chunk is damaged)")
        seen = _ChunkSeen(offset, 9 + length, dataclasses.replace(chunk, data=b""), len(chunk.data), {})
        at = 0
        while at < len(data):
            if len(data) - at < 9:
                raise self.fail(offset, f"a record header inside the chunk at {at} runs past the chunk")
            opcode, n = struct.unpack_from("<BQ", data, at)
            if opcode not in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE):
                raise self.fail(offset, f"a {_name(opcode)} record inside a chunk")
            if n > len(data) - at - 9:
                raise self.fail(offset, f"a {_name(opcode)} record inside the chunk at {at} runs past the chunk")
            admitted = False
            if opcode == Opcode.MESSAGE:
                if n - 22 > MAX_MESSAGE_BYTES:
                    raise self.fail(offset, f"a message of {n - 22} bytes, over the cap of {MAX_MESSAGE_BYTES}")
                # Its JSON checked where it lies in the chunk, before the record is copied out, let alone decoded.
                channel = self.channels.get(struct.unpack_from("<H", data, at + 9)[0]) if n >= 22 else None
                if self.decodes(channel):
                    self.admit(channel, data, at + 9 + 22, at + 9 + n, offset)
                    admitted = True
            self.count(offset)
            record = _parse(opcode, data[at + 9 : at + 9 + n], f"{where}, in the chunk at {at}")
            self.inner(opcode, record, offset, seen, at, admitted)
            at += 9 + n
        if seen.messages:
            times = [t for _, t in seen.messages.values()]
            if (chunk.message_start_time, chunk.message_end_time) != (min(times), max(times)):
                raise self.fail(offset, "a chunk whose message times are not those of its messages")
        self.chunks.append(seen)
        self.after_chunk = seen

    def message_index(self, index: MessageIndex, offset: int) -> None:
        chunk = self.after_chunk
        if chunk is None:
            raise self.fail(offset, "a MessageIndex record that does not follow a chunk")
        if index.channel_id in chunk.indexed:
            raise self.fail(offset, f"a second MessageIndex of channel {index.channel_id} for one chunk")
        chunk.indexed.add(index.channel_id)
        entries = sorted(index.records, key=lambda e: e[1])
        mine = sorted(((t, at) for at, (c, t) in chunk.messages.items() if c == index.channel_id), key=lambda e: e[1])
        if entries != mine:
            raise self.fail(offset, f"a MessageIndex of channel {index.channel_id} that does not match its chunk")
        self.index_records[offset] = index.channel_id

    def attachment(self, body: bytes, offset: int, length: int, where: str) -> None:
        record = _parse(Opcode.ATTACHMENT, body, where)
        (crc,) = struct.unpack_from("<I", body, len(body) - 4)
        if crc != 0 and zlib.crc32(memoryview(body)[:-4]) != crc:
            raise self.fail(offset, f"attachment {record.name[:60]!r}: its CRC does not match its content")
        if len(self.attachment_records) >= MAX_ATTACHMENTS:
            raise self.fail(offset, f"more than {MAX_ATTACHMENTS} attachments")
        if record.name in self.out.attachments:
            raise self.fail(offset, f"a second attachment {record.name[:60]!r}")
        self.out.attachments[record.name] = bytes(record.data)
        self.attachment_records.append((offset, 9 + length, dataclasses.replace(record, data=b"")))

    # ---- the summary --------------------------------------------------------------------------------

    def read_summary(self, footer: Footer, footer_at: int) -> None:
        """The summary section against the data section: for a dualtrack log it must be there, with its
        statistics and chunk index (the writer always writes them), and every record in it must agree with
        what was read."""
        start = footer.summary_start
        if start == 0:
            raise self.fail(footer_at, "the file has a footer but no summary (statistics, chunk index)")
        if footer_at - start > MAX_SUMMARY_BYTES:
            raise self.fail(start, f"a summary of {footer_at - start} bytes, over the cap of {MAX_SUMMARY_BYTES}")
        summary = self.at(start, footer_at - start)
        if footer.summary_crc:
            crc = zlib.crc32(
                struct.pack("<BQQQ", Opcode.FOOTER, 20, start, footer.summary_offset_start), zlib.crc32(summary)
            )
            if crc != footer.summary_crc:
                raise self.fail(start, "the summary's CRC does not match its bytes (the summary is damaged)")
        offsets_start = footer.summary_offset_start or footer_at
        records: list[tuple[int, int, int, Any]] = []  # (offset, opcode, whole length, record)
        at = 0
        while at < len(summary):
            offset = start + at
            if len(summary) - at < 9:
                raise self.fail(offset, "a record header that runs past the summary")
            opcode, n = struct.unpack_from("<BQ", summary, at)
            if opcode not in _SUMMARY_OPCODES:
                raise self.fail(offset, f"a {_name(opcode)} record in the summary")
            if n > len(summary) - at - 9:
                raise self.fail(offset, f"a {_name(opcode)} record that runs past the summary")
            if (opcode == Opcode.SUMMARY_OFFSET) != (offset >= offsets_start):
                raise self.fail(offset, "summary offsets and other summary records out of place")
            self.count(offset)
            where = f"{self.path}: corrupt at byte {offset}"
            records.append((offset, opcode, 9 + n, _parse(opcode, summary[at + 9 : at + 9 + n], where)))
            at += 9 + n
        if (
            footer.summary_offset_start
            and offsets_start != start + at
            and not any(o == offsets_start for o, *_ in records)
        ):
            raise self.fail(offsets_start, "the footer's summary offset start is not at a record")
        by_kind: dict[int, list] = {}
        for offset, opcode, _, record in records:
            by_kind.setdefault(opcode, []).append((offset, record))
        self.check_summary(by_kind, records, start)

    def check_summary(self, by_kind: dict[int, list], records: list, start: int) -> None:
        for offset, schema in by_kind.get(Opcode.SCHEMA, []):
            if self.schemas.get(schema.id) != schema:
                raise self.fail(offset, f"the summary's schema {schema.id} is not the data section's")
        for offset, channel in by_kind.get(Opcode.CHANNEL, []):
            if self.channels.get(channel.id) != channel:
                raise self.fail(offset, f"the summary's channel {channel.id} is not the data section's")
        stats = by_kind.get(Opcode.STATISTICS, [])
        if len(stats) != 1:
            raise self.fail(start, f"{len(stats)} Statistics records in the summary, not 1")
        offset, s = stats[0]
        said = {k: v for k, v in s.channel_message_counts.items() if v}
        problems = [
            f"{what}: the statistics say {a}, the file holds {b}"
            for what, a, b in (
                ("messages", s.message_count, self.message_count),
                ("chunks", s.chunk_count, len(self.chunks)),
                ("schemas", s.schema_count, len(self.schemas)),
                ("channels", s.channel_count, len(self.channels)),
                ("attachments", s.attachment_count, len(self.attachment_records)),
                ("metadata records", s.metadata_count, len(self.metadata_records)),
            )
            if a != b
        ]
        if not problems and said != self.counts:
            problems.append("the statistics' message counts per channel are not the file's")
        if not problems and self.times is not None and (s.message_start_time, s.message_end_time) != self.times:
            problems.append("the statistics' message times are not the file's")
        if problems:
            raise self.fail(offset, "; ".join(problems))
        indexes = by_kind.get(Opcode.CHUNK_INDEX, [])
        if len(indexes) != len(self.chunks):
            raise self.fail(start, f"the summary indexes {len(indexes)} chunks, the file holds {len(self.chunks)}")
        for (offset, index), seen in zip(indexes, self.chunks, strict=True):
            c = seen.chunk
            if (
                index.chunk_start_offset,
                index.chunk_length,
                index.compression,
                index.compressed_size,
                index.uncompressed_size,
                index.message_start_time,
                index.message_end_time,
            ) != (
                seen.offset,
                seen.length,
                c.compression,
                seen.compressed_size,
                c.uncompressed_size,
                c.message_start_time,
                c.message_end_time,
            ):
                raise self.fail(offset, f"the chunk index does not match the chunk at byte {seen.offset}")
            ends = seen.offset + seen.length
            for channel_id, at in index.message_index_offsets.items():
                if self.index_records.get(at) != channel_id or not ends <= at < ends + index.message_index_length:
                    raise self.fail(offset, f"the chunk index points to no MessageIndex of channel {channel_id}")
        attachments = by_kind.get(Opcode.ATTACHMENT_INDEX, [])
        if len(attachments) != len(self.attachment_records) or any(
            (i.offset, i.length, i.name, i.media_type, i.log_time, i.create_time)
            != (o, n, a.name, a.media_type, a.log_time, a.create_time)
            or i.data_size != len(self.out.attachments[a.name])
            for (_, i), (o, n, a) in zip(attachments, self.attachment_records, strict=False)
        ):
            raise self.fail(start, "the attachment index does not match the attachments")
        metadata = by_kind.get(Opcode.METADATA_INDEX, [])
        if [(i.offset, i.length, i.name) for _, i in metadata] != self.metadata_records:
            raise self.fail(start, "the metadata index does not match the metadata records")
        starts = {o: (op, n) for o, op, n, _ in records}
        for offset, group in by_kind.get(Opcode.SUMMARY_OFFSET, []):
            at, end = group.group_start, group.group_start + group.group_length
            while at < end:
                if at not in starts or starts[at][0] != group.group_opcode:
                    raise self.fail(offset, f"a summary offset for {_name(group.group_opcode)} records that are not")
                at += starts[at][1]
            if at != end:
                raise self.fail(offset, "a summary offset that ends inside a record")


_DATA_OPCODES = frozenset(
    {
        Opcode.HEADER,
        Opcode.SCHEMA,
        Opcode.CHANNEL,
        Opcode.MESSAGE,
        Opcode.CHUNK,
        Opcode.MESSAGE_INDEX,
        Opcode.ATTACHMENT,
        Opcode.METADATA,
        Opcode.DATA_END,
    }
)
_SUMMARY_OPCODES = frozenset(
    {
        Opcode.SCHEMA,
        Opcode.CHANNEL,
        Opcode.STATISTICS,
        Opcode.CHUNK_INDEX,
        Opcode.ATTACHMENT_INDEX,
        Opcode.METADATA_INDEX,
        Opcode.SUMMARY_OFFSET,
    }
)


def log_path(path: str | Path) -> Path:
    """The flight.mcap of a log: `path` itself, or `path/flight.mcap` for a folder."""
    p = Path(path)
    return p / FLIGHT_FILE if p.is_dir() else p


def read_log(path: str | Path, topics: Iterable[str] | None = None, *, allow_truncated: bool = True) -> McapLog:
    """Read and verify a flight.mcap (or its folder): the messages of `topics` (default all) decoded from
    JSON, the metadata and the attachments. A file with its footer is checked whole (CRCs, lengths, caps,
    the summary against the data): any failure raises LogIntegrityError, and `complete` is True. A file
    without its footer (a process killed mid-write) is read up to its last whole record and comes back
    `truncated` with `problem` saying so; allow_truncated=False refuses it (LogTruncatedError). A path that
    is not a regular MCAP file raises LogReadError."""
    p = log_path(path)
    wanted = None if topics is None else set(topics)
    out = McapLog(path=p)
    f, size = open_regular_file(p, MAX_LOG_BYTES, "log")
    with f:
        _LogReader(f, size, p, wanted, out).read()
    if out.truncated and not allow_truncated:
        raise LogTruncatedError(f"{p}: {out.problem}")
    return out


def read_events(path: str | Path, allow_truncated: bool = True) -> list[dict]:
    """The /events of a log (a flight.mcap or its folder), in order; of a log still being written (or cut
    short), those up to its last whole record, unless allow_truncated=False. Damage is never allowed."""
    return read_log(path, [T_EVENTS], allow_truncated=allow_truncated).topic(T_EVENTS)


def read_ticks(path: str | Path) -> list[dict]:
    """One dict per control tick, as the log had them: tick, phase, brain, telemetry_stale, stream_cut,
    obs {t_s, reference_time_s, position_ned, velocity_ned, quaternion_wxyz, cloud}, decision (or None),
    command, timing."""
    log = read_log(path, [T_TELEMETRY, T_TIMING, T_DECISION])
    timing = {m["tick"]: m for m in log.topic(T_TIMING)}
    decisions = {m["tick"]: m for m in log.topic(T_DECISION)}
    ticks = []
    obs_keys = ("t_s", "reference_time_s", "position_ned", "velocity_ned", "quaternion_wxyz", "cloud")
    for m in log.topic(T_TELEMETRY):
        tick = m["tick"]
        obs = {k: m.get(k) for k in obs_keys}
        for k in ("t_s", "reference_time_s"):
            obs[k] = num(obs[k])
        for k in ("position_ned", "velocity_ned", "quaternion_wxyz"):
            obs[k] = [num(v) for v in obs[k]]
        rest = {k: v for k, v in m.items() if k not in obs_keys and k not in ("tick", "command")}
        t = dict(timing.get(tick, {}))
        t.pop("tick", None)
        d = decisions.get(tick)
        if d is not None:
            d = {k: v for k, v in d.items() if k not in ("tick", "t_s")}
        ticks.append({"tick": tick, **rest, "obs": obs, "decision": d, "command": m.get("command"), "timing": t})
    return ticks


@dataclass(frozen=True)
class LoggedStep:
    """One Brain step of a log: the Observation it was given, whether the Brain was reset first, and the
    decision as logged (velocity, acting policy, yaw; `decision` the whole record)."""

    tick: int
    reset_before: bool
    observation: Observation
    velocity_ned: np.ndarray
    acting: str
    yaw_rad: float = 0.0
    decision: dict = field(default_factory=dict)
    transit_target_ned: np.ndarray | None = None  # set: a `Brain.transit` step to this point, not `Brain.step`
    transit_ground_z_ned: float | None = None  # that step's ground under the arming point


def _int(v: Any, what: str, low: int = 0, high: int = 2**63 - 1) -> int:
    if not isinstance(v, int) or isinstance(v, bool) or not low <= v <= high:
        raise TypeError(f"{what} {str(v)[:40]!r} is not an integer in [{low}, {high}]")
    return v


def _cloud_from_input(c: dict, previous: Cloud | None) -> Cloud:
    mount = SensorMount(
        tuple(nums(c["mount"]["translation_m"], 3).tolist()), tuple(nums(c["mount"]["quaternion_wxyz"], 4).tolist())
    )
    capture, scan_id = num(c["capture_time_s"]), _int(c["scan_id"], "scan_id", -(2**63))
    n = _int(c["points"], "points", 0, MAX_MESSAGE_BYTES // 12)
    if c.get("points_f32le_b64") is None:
        if previous is None or previous.scan_id != scan_id or previous.capture_time_s != capture:
            raise LogIntegrityError(
                f"a step reuses the points of scan {scan_id}, but the previous step had another cloud"
            )
        return previous
    encoded = c["points_f32le_b64"]
    if not isinstance(encoded, str) or len(encoded) != 4 * ((n * 12 + 2) // 3):
        raise LogIntegrityError(f"scan {scan_id}: the points' base64 is not that of {n} points")
    raw = base64.b64decode(encoded, validate=True)
    if len(raw) != n * 3 * POINT_DTYPE.itemsize:
        raise LogIntegrityError(f"scan {scan_id}: {len(raw)} bytes of points for {n} points")
    points = np.frombuffer(raw, dtype=POINT_DTYPE).reshape(n, 3).astype(np.float32)
    coverage = None
    if c.get("sector_count") is not None:
        try:
            missing = c.get("sectors_missing") or []
            if not isinstance(missing, list):
                raise TypeError("sectors_missing is not a list")
            coverage = Coverage(
                _int(c["sector_count"], "sector_count", 1, 1 << 16),
                tuple(_int(i, "a missing sector", 0, 1 << 16) for i in missing),
            )
        except (TypeError, ValueError) as exc:
            raise LogIntegrityError(f"scan {scan_id}: a bad sector coverage: {exc}") from exc
    return Cloud(points_sensor=points, capture_time_s=capture, scan_id=scan_id, mount=mount, coverage=coverage)


def steps_from_log(log: McapLog) -> list[LoggedStep]:
    """The Brain steps of a read log, in order, with their exact Observations (for replay). Every step's
    input has its decision and every decision its input, one each, in increasing ticks (a truncated log may
    end with an input whose decision was cut off: that step is left out); anything else, or a field of the
    wrong type or size, raises LogIntegrityError."""
    try:
        return _steps(log)
    except LogIntegrityError:
        raise
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
        raise LogIntegrityError(
            f"{log.path}: a malformed /brain/input or /brain/decision message: {exc!r}"[:300]
        ) from None


def _steps(log: McapLog) -> list[LoggedStep]:
    decisions: dict[int, dict] = {}
    for d in log.topic(T_DECISION):
        tick = _int(d["tick"], "tick")
        if tick in decisions:
            raise LogIntegrityError(f"{log.path}: two /brain/decision messages for tick {tick}")
        decisions[tick] = d
    inputs = log.topic(T_INPUT)
    steps: list[LoggedStep] = []
    cloud: Cloud | None = None
    last_tick = -1
    for k, m in enumerate(inputs):
        tick = _int(m["tick"], "tick")
        if tick <= last_tick:
            raise LogIntegrityError(f"{log.path}: /brain/input ticks out of order ({tick} after {last_tick})")
        last_tick = tick
        d = decisions.pop(tick, None)
        if d is None:
            if log.truncated and k == len(inputs) - 1:  # the file ends between a step's input and its decision
                break
            raise LogIntegrityError(f"{log.path}: the /brain/input of tick {tick} has no /brain/decision")
        if m["cloud"] is not None and not isinstance(m["cloud"], dict):
            raise TypeError("cloud is not an object")
        cloud = None if m["cloud"] is None else _cloud_from_input(m["cloud"], cloud)
        transit = m.get("transit")
        if transit is not None and not isinstance(transit, dict):
            raise TypeError("transit is not an object")
        if not isinstance(m["reset_before"], bool) or not isinstance(d["acting"], str) or len(d["acting"]) > 64:
            raise TypeError("reset_before is not a boolean, or acting not a short string")
        observation = Observation(
            t_s=num(m["t_s"]),
            reference_time_s=num(m["reference_time_s"]),
            position_ned=nums(m["position_ned"], 3),
            velocity_ned=nums(m["velocity_ned"], 3),
            quaternion_wxyz=nums(m["quaternion_wxyz"], 4),
            cloud=cloud,
            link_round_trip_s=num(m.get("link_round_trip_s", 0.0)),  # 0: a log from before it was measured
        )
        steps.append(
            LoggedStep(
                tick=tick,
                reset_before=m["reset_before"],
                observation=observation,
                velocity_ned=nums(d["velocity_ned"], 3),
                acting=d["acting"],
                yaw_rad=num(d["yaw_rad"]),
                decision=d,
                transit_target_ned=None if transit is None else nums(transit["target_ned"], 3),
                transit_ground_z_ned=None if transit is None else num(transit["ground_z_ned"]),
            )
        )
    if decisions:
        raise LogIntegrityError(f"{log.path}: a /brain/decision (tick {min(decisions)}) with no /brain/input")
    return steps


def read_flight_log(path: str | Path, *, allow_truncated: bool = True) -> list[LoggedStep]:
    """The Brain steps of a flight log (a flight.mcap or its folder), in order, with their exact
    Observations (for replay). read_log's checks; a truncated log gives the steps up to its last whole
    record, unless allow_truncated=False."""
    return steps_from_log(read_log(path, [T_INPUT, T_DECISION], allow_truncated=allow_truncated))


def read_clouds(path: str | Path) -> list[Cloud]:
    """Every cloud handed to the Brain, once each, in the order first used, exactly as it was given."""
    clouds: list[Cloud] = []
    for step in read_flight_log(path):
        c = step.observation.cloud
        if c is not None and (not clouds or c is not clouds[-1]):
            clouds.append(c)
    return clouds
