"""The MAVLink gate: the only socket of the flight process that the network can reach, between the
autopilot and MAVSDK. MAVSDK 4.1 believes any sender on its port (a HEARTBEAT from another port that
claims system 1 in POSCTL ended a mission; one from system 42 was taken for the autopilot) and cannot
sign MAVLink 2: its C API (libcmavsdk) has no signing call. So MAVSDK is not on the network at all: it
opens a pseudo-terminal as a serial port (`serial:///dev/pts/N`), whose other end the gate holds; the
device node is this user's, mode 600, so no other user can open it and nothing on the network reaches it.
The gate passes on only what comes from the one autopilot:

- **One endpoint.** `udpout://HOST:PORT`: the autopilot is HOST:PORT, fixed. `udpin://HOST:PORT` with a
  configured `autopilot_endpoint`: that one, fixed. `udpin://HOST:PORT` alone: the first endpoint that
  sends a well-formed HEARTBEAT (CRC checked) from the configured system and component (1, 1 as PX4);
  with a key, a validly signed one makes the endpoint a candidate, which is pinned only when it answers a
  signed TIMESYNC challenge (a random nonce) with a signed answer from that same endpoint: a recording of
  the autopilot's signed frames, replayed from another port, cannot answer. Without a key or a configured
  endpoint, a forger heard before the autopilot would be pinned instead: on a shared network configure one
  of the two (docs/companion.md, Security). The pin holds for the life of the process. Once pinned, the
  main socket is `connect()`ed to it, so the kernel itself delivers only the autopilot's datagrams there; a
  second socket on the same port (SO_REUSEPORT; only a process of the same user may join the port) takes
  everything else, and the gate only counts it, into a fixed buffer, parsing nothing but the first
  frame's header, at most `FOREIGN_READ_BUDGET` datagrams in any `READ_PAUSE_S` (beyond that the
  kernel drops them from its small buffer): a flood from another port can neither delay the
  autopilot's datagrams nor take the gate's time, and the GIL from the event loop, beyond that budget.
  Before the pin the main socket is read with the same pause, and only a datagram's first
  `PIN_SCAN_FRAMES` frames are looked at.
- **One system.** From the pinned endpoint, only frames whose system and component ids are the
  configured autopilot's go on to MAVSDK (at most `MAX_FRAMES_PER_DATAGRAM` a datagram, and no frame with
  an unknown incompatibility flag); others are dropped and counted by id.
- **Signing** (with a 32-byte key, flight/keys.py): every frame to the autopilot is signed as MAVLink 2
  specifies (https://mavlink.io/en/guide/message_signing.html: incompat flag 0x01, a 13-byte signature:
  link id, a 48-bit timestamp in 10 us units since 2015-01-01, and the first 6 bytes of
  SHA-256(key, frame, link id, timestamp)), and every frame from it must carry a valid signature with a
  timestamp newer than the last of its stream (a replayed frame is refused) and, for a stream's first
  frame, not more than a minute old. Unsigned, badly signed and replayed frames are dropped and counted.
  PX4 verifies signatures since PX4-Autopilot#25284 (2026); the SITL does it with pymavlink.
- **MAVSDK's side**: frames go to MAVSDK whole or not at all (a backlog of at most
  `MAX_PENDING_TO_MAVSDK` bytes when it does not read), so its parser never loses a frame boundary.

Everything the gate drops is counted in `GateStats` and the first few foreign endpoints are logged. The
gate runs in a thread of its own, so a busy event loop never delays the autopilot's datagrams.
"""

from __future__ import annotations

import errno
import hashlib
import os
import selectors
import socket
import struct
import termios
import threading
import time
import tty
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

from flight.udp_url import UdpUrl

MAGIC_V2 = 0xFD
MAGIC_V1 = 0xFE
IFLAG_SIGNED = 0x01
SIGNATURE_LEN = 13
HEADER_V2 = 10
HEADER_V1 = 6
MSG_HEARTBEAT = 0
HEARTBEAT_CRC_EXTRA = 50
MAV_AUTOPILOT_INVALID = 8
SIGNING_EPOCH_S = 1420070400  # 2015-01-01 00:00:00 UTC
NEW_STREAM_MAX_AGE = 60 * 100_000  # a stream's first signed frame may be at most a minute old (10 us units)

MSG_TIMESYNC = 111
TIMESYNC_CRC_EXTRA = 34

MAIN_READ_BUDGET = 256  # datagrams read from the main socket per pass (before the pin, anyone's)
FOREIGN_READ_BUDGET = 64  # datagrams counted from the others' socket per pass, at most
READ_PAUSE_S = 0.01  # after a full pass, a socket is not read for this long: 6,400 datagrams/s of others
FOREIGN_RCVBUF = 64 * 1024  # the kernel drops what overflows: a flood costs the gate nothing more
MAX_FRAMES_PER_DATAGRAM = 64  # PX4 packs a handful; the rest of a datagram with more is garbage
PIN_SCAN_FRAMES = 8  # before the pin, only a datagram's first frames are looked at for a HEARTBEAT
MAX_CHALLENGES = 8  # endpoints being challenged at once (signed, udpin, before the pin)
CHALLENGE_TIMEOUT_S = 1.0
MAX_COUNTED_KEYS = 64  # distinct endpoints / ids counted one by one; the rest as "other"
LOGGED_ENDPOINTS = 8  # foreign endpoints logged by name
MAX_MAVSDK_BUFFER = 1 << 20  # MAVSDK's stream, unparsed, at most (it never comes near)
MAX_PENDING_TO_MAVSDK = 256 * 1024  # frames waiting for MAVSDK to read them, at most


class GateError(RuntimeError):
    """The gate could not be opened (the address, or MAVSDK's private connection)."""


def _x25(data: bytes, crc: int = 0xFFFF) -> int:
    for b in data:
        tmp = b ^ (crc & 0xFF)
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


def _crc_extras() -> dict[int, int]:
    from pymavlink.dialects.v20 import all as dialect

    return {msgid: cls.crc_extra for msgid, cls in dialect.mavlink_map.items()}


@dataclass
class GateStats:
    """What the gate passed on and what it dropped, since it opened."""

    to_mavsdk: int = 0  # frames from the autopilot passed to MAVSDK
    to_autopilot: int = 0  # frames from MAVSDK sent to the autopilot
    before_pin: int = 0  # udpin: datagrams before the autopilot's heartbeat was heard (its own among them)
    foreign_datagrams: int = 0  # datagrams from any endpoint but the autopilot's, once pinned (dropped)
    foreign_heartbeats: int = 0  # of which HEARTBEATs: someone posing as a vehicle
    wrong_system: int = 0  # frames from the autopilot's endpoint with another system or component id
    garbage: int = 0  # bytes that are not a MAVLink frame (datagrams or trailing parts of them)
    unsigned: int = 0  # frames without a signature while signing is on
    bad_signature: int = 0  # frames whose signature does not verify
    replayed: int = 0  # signed frames whose timestamp is not newer than their stream's last one
    unsignable: int = 0  # frames from MAVSDK that could not be signed (MAVLink 1, unknown message)
    challenges: int = 0  # signed udpin: TIMESYNC challenges sent to endpoints that claimed to be the autopilot
    challenges_unanswered: int = 0
    mavsdk_backlog_dropped: int = 0  # frames dropped whole because MAVSDK was not reading
    foreign_endpoints: Counter = field(default_factory=Counter)  # "host:port" -> datagrams
    foreign_ids: Counter = field(default_factory=Counter)  # "sys/comp" -> frames (wrong_system)
    pinned: str | None = None  # the autopilot's endpoint, "host:port"

    def dropped(self) -> int:
        return (
            self.before_pin
            + self.foreign_datagrams
            + self.wrong_system
            + self.garbage
            + self.unsigned
            + self.bad_signature
            + self.replayed
            + self.unsignable
        )

    def as_dict(self) -> dict:
        d = {k: v for k, v in self.__dict__.items() if not isinstance(v, Counter)}
        d["foreign_endpoints"] = dict(self.foreign_endpoints.most_common(16))
        d["foreign_ids"] = dict(self.foreign_ids.most_common(16))
        return d


def _count(counter: Counter, key: str) -> None:
    if key in counter or len(counter) < MAX_COUNTED_KEYS:
        counter[key] += 1
    else:
        counter["other"] += 1


def split_frames(data: bytes, max_frames: int = MAX_FRAMES_PER_DATAGRAM) -> tuple[list[bytes], int]:
    """The MAVLink frames of one datagram, in order (at most max_frames), and the number of bytes that were
    not part of one. A UDP datagram holds whole frames: anything that does not parse ends the datagram, and
    so does a MAVLink 2 frame with an incompatibility flag other than signing (the spec: drop it)."""
    frames: list[bytes] = []
    i, n = 0, len(data)
    while i < n and len(frames) < max_frames:
        magic = data[i]
        if magic == MAGIC_V2 and i + HEADER_V2 <= n:
            if data[i + 2] & ~IFLAG_SIGNED:
                break
            length = HEADER_V2 + data[i + 1] + 2 + (SIGNATURE_LEN if data[i + 2] & IFLAG_SIGNED else 0)
        elif magic == MAGIC_V1 and i + HEADER_V1 <= n:
            length = HEADER_V1 + data[i + 1] + 2
        else:
            break
        if i + length > n:
            break
        frames.append(data[i : i + length])
        i += length
    return frames, n - i


def frame_ids(frame: bytes) -> tuple[int, int, int]:
    """(system id, component id, message id) of a frame from split_frames."""
    if frame[0] == MAGIC_V2:
        return frame[5], frame[6], frame[7] | frame[8] << 8 | frame[9] << 16
    return frame[3], frame[4], frame[5]


def _crc_ok(frame: bytes, crc_extra: int) -> bool:
    header = HEADER_V2 if frame[0] == MAGIC_V2 else HEADER_V1
    end = header + frame[1]
    crc = _x25(bytes([crc_extra]), _x25(frame[1:end]))
    return frame[end] | frame[end + 1] << 8 == crc


class Signer:
    """MAVLink 2 signing of one link: signs outgoing frames and verifies incoming ones (see the module
    docstring). The key stays here; nothing of it is logged."""

    def __init__(self, key: bytes, link_id: int = 0, crc_extras: dict[int, int] | None = None):
        if len(key) != 32:
            raise ValueError("a MAVLink signing key is 32 bytes")
        self._key = key
        self.link_id = link_id & 0xFF
        self._crc_extras = crc_extras if crc_extras is not None else _crc_extras()
        self._timestamp = 0
        self._streams: dict[tuple[int, int, int], int] = {}  # (sys, comp, link id) -> last timestamp

    @staticmethod
    def now_timestamp() -> int:
        return int((time.time() - SIGNING_EPOCH_S) * 100_000)

    def _next_timestamp(self) -> int:
        self._timestamp = max(self._timestamp + 1, self.now_timestamp())
        return self._timestamp

    def sign(self, frame: bytes) -> bytes | None:
        """The frame signed (MAVLink 2 only; None when it cannot be: MAVLink 1, or a message whose CRC
        extra is unknown)."""
        if frame[0] != MAGIC_V2:
            return None
        msgid = frame[7] | frame[8] << 8 | frame[9] << 16
        extra = self._crc_extras.get(msgid)
        if extra is None:
            return None
        length = frame[1]
        header = bytearray(frame[:HEADER_V2])
        header[2] |= IFLAG_SIGNED
        body = bytes(header) + frame[HEADER_V2 : HEADER_V2 + length]
        crc = _x25(bytes([extra]), _x25(body[1:]))
        unsigned = body + struct.pack("<H", crc)
        tail = bytes([self.link_id]) + self._next_timestamp().to_bytes(6, "little")
        digest = hashlib.sha256(self._key + unsigned + tail).digest()[:6]
        return unsigned + tail + digest

    def verify(self, frame: bytes, record: bool = True) -> str | None:
        """None when the frame is signed, its signature verifies and it is not a replay; otherwise why not:
        'unsigned', 'bad_signature' or 'replayed'. record=False checks without taking the frame's timestamp
        as its stream's latest (the frame will be verified again)."""
        if frame[0] != MAGIC_V2 or not frame[2] & IFLAG_SIGNED or len(frame) < HEADER_V2 + 2 + SIGNATURE_LEN:
            return "unsigned"
        signed_part, signature = frame[:-6], frame[-6:]
        if hashlib.sha256(self._key + signed_part).digest()[:6] != signature:
            return "bad_signature"
        link_id = frame[-SIGNATURE_LEN]
        timestamp = int.from_bytes(frame[-12:-6], "little")
        stream = (frame[5], frame[6], link_id)
        last = self._streams.get(stream)
        if last is None:
            if timestamp < max(self._timestamp, self.now_timestamp()) - NEW_STREAM_MAX_AGE:
                return "replayed"
            if len(self._streams) >= MAX_COUNTED_KEYS:
                return "bad_signature"  # more streams than any autopilot has: not one of its
        elif timestamp <= last:
            return "replayed"
        if not record:
            return None
        self._streams[stream] = timestamp
        self._timestamp = max(self._timestamp, timestamp)
        return None


class _Budget:
    """A socket's read budget: `budget` datagrams per window of READ_PAUSE_S."""

    def __init__(self, budget: int, reader):
        self.budget, self.reader = budget, reader
        self.sock = None
        self.registered = False
        self.resume_s = 0.0
        self.window_s = -1e9
        self.used = 0


def _starts_with_heartbeat(buf, size: int) -> int:
    """1 when a datagram's first frame header is a HEARTBEAT's (nothing else is parsed), else 0."""
    if size >= HEADER_V2 and buf[0] == MAGIC_V2:
        return int(buf[7] == buf[8] == buf[9] == 0)
    return int(size >= HEADER_V1 and buf[0] == MAGIC_V1 and buf[5] == 0)


class MavlinkGate:
    """See the module docstring. `open()` binds the address and makes MAVSDK's private channel (GateError
    when it cannot), `mavsdk_url` is what MAVSDK opens, `start()` runs the thread, `close()` stops it."""

    def __init__(
        self,
        url: UdpUrl,
        system_id: int = 1,
        component_id: int = 1,
        key: bytes | None = None,
        log_event: Callable[..., None] | None = None,
        link_id: int = 0,
        autopilot_endpoint: tuple[str, int] | None = None,
    ):
        self.url = url
        self.autopilot_endpoint = autopilot_endpoint  # udpin: the only endpoint believed, known beforehand
        self.system_id = system_id
        self.component_id = component_id
        self.signer = Signer(key, link_id) if key is not None else None
        self._log = log_event or (lambda *a, **k: None)
        self.stats = GateStats()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._main: socket.socket | None = None
        self._others: socket.socket | None = None  # everyone but the autopilot, once it is pinned
        self._master: int | None = None  # the pty's master end: MAVSDK holds the other
        self._slave: int | None = None
        self._slave_name = ""
        self._autopilot: tuple[str, int] | None = None
        self._from_mavsdk = bytearray()  # MAVSDK's byte stream, not yet a whole frame
        self._to_mavsdk_pending = bytearray()  # what MAVSDK has not taken yet (whole frames only)
        self._mavsdk_ids = (1, 195)  # the ids MAVSDK speaks with (its latest frame's); the challenge uses them
        self._challenges: dict[tuple[str, int], tuple[int, float]] = {}  # endpoint -> (nonce, deadline)
        self._seq = 0
        self._logged_endpoints = 0
        self._buffer = bytearray(65536)
        self.pinned_event = threading.Event()

    # ---- opening ---------------------------------------------------------------------------------

    def open(self) -> None:
        try:
            main = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            main.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            if self.url.listens:
                main.bind((self.url.host, self.url.port))
            else:
                target = (socket.gethostbyname(self.url.host), self.url.port)
                main.bind(("127.0.0.1" if target[0].startswith("127.") else "0.0.0.0", 0))
            main.setblocking(False)
            self._main = main
            if not self.url.listens:
                self._pin(target)
            elif self.autopilot_endpoint is not None:
                host, port = self.autopilot_endpoint
                self._pin((socket.gethostbyname(host), int(port)))
            # MAVSDK's channel: a pseudo-terminal, which MAVSDK opens as a serial port. Its slave end is a
            # device node of this user's, mode 600: no other user can open it, and no network reaches it.
            self._master, self._slave = os.openpty()
            tty.setraw(self._slave)
            os.set_blocking(self._master, False)
            self._slave_name = os.ttyname(self._slave)
            os.chmod(self._slave_name, 0o600)
        except OSError as exc:
            self.close()
            raise GateError(
                f"cannot open MAVLink address {self.url.mode}://{self.url.host}:{self.url.port}: {exc}"
            ) from exc

    def mavsdk_opened(self) -> None:
        """Call once MAVSDK has opened the channel: MAVSDK 4.1 sets VMIN = 0 on a serial port, and on a
        pseudo-terminal its reader then spins on empty reads (docs/BENCHMARKS.md, "Floods and MAVLink
        signing"); VMIN = 1 makes it wait for a byte, as it does on a UART. The terminal's settings are the
        device's, so the gate's end of the slave sets them for MAVSDK's."""
        if self._slave is None:
            return
        attrs = termios.tcgetattr(self._slave)
        attrs[6][termios.VMIN], attrs[6][termios.VTIME] = 1, 0
        termios.tcsetattr(self._slave, termios.TCSANOW, attrs)

    @property
    def mavsdk_url(self) -> str:
        return f"serial://{self._slave_name}:921600"

    @property
    def local_address(self) -> tuple[str, int]:
        return self._main.getsockname()

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="mavlink-gate", daemon=True)
        self._thread.start()

    # ---- the thread ------------------------------------------------------------------------------

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self._master, selectors.EVENT_READ, "mavsdk")
        # Each UDP socket is read at most `budget` datagrams in any window of READ_PAUSE_S (a token bucket:
        # once spent, the socket is not watched until the window ends; the kernel keeps or drops the rest).
        budgets = {
            "main": _Budget(MAIN_READ_BUDGET, self._read_main),
            "foreign": _Budget(FOREIGN_READ_BUDGET, self._read_foreign),
        }
        budgets["main"].sock = self._main
        try:
            while not self._stop.is_set():
                budgets["foreign"].sock = self._others
                now = time.monotonic()
                timeout = 0.1
                for name, b in budgets.items():
                    if b.sock is None or b.registered:
                        continue
                    if now >= b.resume_s:
                        sel.register(b.sock, selectors.EVENT_READ, name)
                        b.registered = True
                    else:
                        timeout = min(timeout, b.resume_s - now)
                if self._to_mavsdk_pending:
                    timeout = min(timeout, 0.005)
                for key, _ in sel.select(timeout=timeout):
                    if key.data == "mavsdk":
                        if not self._read_mavsdk():
                            return
                        continue
                    b = budgets[key.data]
                    now = time.monotonic()
                    if now - b.window_s >= READ_PAUSE_S:
                        b.window_s, b.used = now, 0
                    b.used += b.reader(b.sock, b.budget - b.used)
                    if b.used >= b.budget:
                        sel.unregister(b.sock)  # spent: the rest waits, or the kernel drops it
                        b.registered = False
                        b.resume_s = b.window_s + READ_PAUSE_S
                self._flush_to_mavsdk()
                self._expire_challenges()
        except Exception as exc:  # never silently: the link's watchdogs will see the silence
            self._log("mavlink_gate_error", error=repr(exc)[:200])
        finally:
            sel.close()

    def _read_main(self, sock: socket.socket, budget: int) -> int:
        """Read and handle at most `budget` datagrams; the number of reads made (budget: it may not be dry)."""
        for n in range(budget):
            try:
                data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return n
            except OSError:  # ECONNREFUSED for an earlier send: the autopilot not listening yet
                continue
            self._from_network(data, addr)
        return budget

    def _read_foreign(self, sock: socket.socket, budget: int) -> int:
        """Count at most `budget` datagrams of other endpoints: into a fixed buffer, nothing parsed but the
        first frame's header (a flood of tiny frames costs what a flood of anything costs)."""
        buf = self._buffer
        for n in range(budget):
            try:
                size, addr = sock.recvfrom_into(buf)
            except (BlockingIOError, InterruptedError):
                return n
            except OSError:
                continue
            if addr == self._autopilot:  # queued on this socket before the pin: the autopilot's own
                self._from_network(bytes(buf[:size]), addr)
                continue
            self._count_foreign(addr, _starts_with_heartbeat(buf, size))
        return budget

    def _from_network(self, data: bytes, addr: tuple[str, int]) -> None:
        with self._lock:
            if self._autopilot is None:
                frames, _ = split_frames(data, PIN_SCAN_FRAMES)
                if not self._try_pin(frames, addr):
                    self.stats.before_pin += 1
                    return
                if self._autopilot is None:
                    return  # a challenge was sent (or answered): nothing of this datagram goes to MAVSDK
            elif addr != self._autopilot:
                self._count_foreign(addr, _starts_with_heartbeat(data, len(data)))
                return
            frames, garbage = split_frames(data, MAX_FRAMES_PER_DATAGRAM)
            if garbage:
                self.stats.garbage += 1
            passed = []
            for frame in frames:
                sysid, compid, _ = frame_ids(frame)
                if sysid != self.system_id or compid != self.component_id:
                    self.stats.wrong_system += 1
                    _count(self.stats.foreign_ids, f"{sysid}/{compid}")
                    continue
                if self.signer is not None:
                    why = self.signer.verify(frame)
                    if why is not None:
                        setattr(self.stats, why, getattr(self.stats, why) + 1)
                        continue
                passed.append(frame)
        if passed:
            self._queue_to_mavsdk(passed)
            self.stats.to_mavsdk += len(passed)

    def _count_foreign(self, addr, heartbeats: int) -> None:
        s = self.stats
        s.foreign_datagrams += 1
        s.foreign_heartbeats += heartbeats
        name = f"{addr[0]}:{addr[1]}"
        first = name not in s.foreign_endpoints
        _count(s.foreign_endpoints, name)
        if first and self._logged_endpoints < LOGGED_ENDPOINTS:
            self._logged_endpoints += 1
            self._log("mavlink_foreign", endpoint=name, heartbeat=bool(heartbeats))

    # ---- pinning ---------------------------------------------------------------------------------

    def _try_pin(self, frames: list[bytes], addr) -> bool:
        """udpin, nothing pinned yet: True when `addr` is (or is being) pinned. Unsigned: the first endpoint
        that sends the autopilot's HEARTBEAT (well formed, the configured ids, an autopilot). Signed: such a
        HEARTBEAT, validly signed, makes `addr` a candidate, which is sent a signed TIMESYNC with a random
        nonce; it is pinned when its signed answer with that nonce comes back from `addr` (a recording of the
        autopilot's frames, replayed from another port, cannot answer)."""
        for frame in frames:
            sysid, compid, msgid = frame_ids(frame)
            if sysid != self.system_id or compid != self.component_id:
                continue
            if msgid == MSG_TIMESYNC and addr in self._challenges:
                if self._answers_challenge(frame, addr):
                    self._challenges.clear()
                    self._pin(addr)
                    return True
                continue
            if msgid != MSG_HEARTBEAT or not _crc_ok(frame, HEARTBEAT_CRC_EXTRA):
                continue
            header = HEADER_V2 if frame[0] == MAGIC_V2 else HEADER_V1
            if frame[1] < 6 or frame[header + 5] == MAV_AUTOPILOT_INVALID:  # autopilot: byte 5 of the payload
                continue
            if self.signer is None:
                self._pin(addr)
                return True
            if self.signer.verify(frame, record=False) is not None:
                continue
            self._challenge(addr)
            return True
        return False

    def _challenge(self, addr) -> None:
        if addr in self._challenges or len(self._challenges) >= MAX_CHALLENGES:
            return
        nonce = int.from_bytes(os.urandom(8), "little") >> 1  # a positive int64
        payload = struct.pack("<qq", 0, nonce)
        self._seq = (self._seq + 1) & 0xFF
        sysid, compid = self._mavsdk_ids
        header = bytes([MAGIC_V2, len(payload), 0, 0, self._seq, sysid, compid, MSG_TIMESYNC, 0, 0])
        frame = self.signer.sign(header + payload + b"\0\0")  # sign() computes the CRC, with the signed flag
        self._challenges[addr] = (nonce, time.monotonic() + CHALLENGE_TIMEOUT_S)
        try:
            self._main.sendto(frame, addr)
        except OSError:
            self._challenges.pop(addr, None)
            return
        self.stats.challenges += 1
        self._log("mavlink_challenge", endpoint=f"{addr[0]}:{addr[1]}")

    def _answers_challenge(self, frame: bytes, addr) -> bool:
        if frame[0] != MAGIC_V2 or not _crc_ok(frame, TIMESYNC_CRC_EXTRA):
            return False
        if self.signer.verify(frame, record=False) is not None:
            return False
        payload = frame[HEADER_V2 : HEADER_V2 + frame[1]].ljust(16, b"\0")
        tc1, ts1 = struct.unpack_from("<qq", payload)
        return tc1 != 0 and ts1 == self._challenges[addr][0]

    def _expire_challenges(self) -> None:
        if self._challenges:
            now = time.monotonic()
            for addr in [a for a, (_, deadline) in self._challenges.items() if deadline < now]:
                del self._challenges[addr]
                self.stats.challenges_unanswered += 1

    def _pin(self, addr: tuple[str, int]) -> None:
        """From now on the main socket hears only `addr`; a second socket on the port counts the rest."""
        port = self._main.getsockname()
        foreign = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        foreign.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        foreign.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, FOREIGN_RCVBUF)
        foreign.bind(port)
        foreign.setblocking(False)
        self._main.connect(addr)
        self._others = foreign
        self._autopilot = addr
        self.stats.pinned = f"{addr[0]}:{addr[1]}"
        self.pinned_event.set()
        self._log("mavlink_pinned", endpoint=self.stats.pinned, system=self.system_id, component=self.component_id)

    # ---- MAVSDK's side ---------------------------------------------------------------------------

    def _queue_to_mavsdk(self, frames: list[bytes]) -> None:
        """Whole frames only: when MAVSDK is not reading and MAX_PENDING_TO_MAVSDK bytes wait already, the
        new frames are dropped whole (what a lossy link does), never cut, so its parser never loses sync."""
        size = sum(len(f) for f in frames)
        if len(self._to_mavsdk_pending) + size > MAX_PENDING_TO_MAVSDK:
            self.stats.mavsdk_backlog_dropped += len(frames)
            return
        for f in frames:
            self._to_mavsdk_pending += f
        self._flush_to_mavsdk()

    def _flush_to_mavsdk(self) -> None:
        pending = self._to_mavsdk_pending
        while pending and self._master is not None:
            try:
                n = os.write(self._master, pending)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                self._log("mavlink_gate_error", error=f"MAVSDK's channel: {exc.strerror}")
                pending.clear()
                return
            del pending[:n]

    def _read_mavsdk(self) -> bool:
        try:
            data = os.read(self._master, 65536)
        except (BlockingIOError, InterruptedError):
            return True
        except OSError as exc:
            if exc.errno != errno.EIO:  # EIO: MAVSDK closed its end (the link is closing)
                self._log("mavlink_gate_error", error=f"MAVSDK's channel: {exc.strerror}")
            return False
        if not data:
            return False
        buf = self._from_mavsdk
        buf += data
        if len(buf) > MAX_MAVSDK_BUFFER:
            buf.clear()
        longest = HEADER_V2 + 255 + 2 + SIGNATURE_LEN
        while buf:
            if buf[0] not in (MAGIC_V1, MAGIC_V2):
                nxt = min((i for i in (buf.find(MAGIC_V2), buf.find(MAGIC_V1)) if i >= 0), default=len(buf))
                del buf[:nxt]
                continue
            frames, _ = split_frames(bytes(buf[:longest]), 1)
            if not frames:
                if len(buf) >= longest or (buf[0] == MAGIC_V2 and len(buf) >= 3 and buf[2] & ~IFLAG_SIGNED):
                    del buf[:1]  # a magic byte that starts nothing
                    continue
                break  # the rest of the frame is still on its way
            frame = frames[0]
            del buf[: len(frame)]
            self._mavsdk_ids = frame_ids(frame)[:2]
            self._to_autopilot(frame)
        return True

    def _to_autopilot(self, frame: bytes) -> None:
        if self._autopilot is None:
            return  # udpin, the autopilot not heard yet: nowhere to send (MAVSDK's own udpin does the same)
        if self.signer is not None:
            signed = self.signer.sign(frame)
            if signed is None:
                self.stats.unsignable += 1
                return
            frame = signed
        try:
            self._main.send(frame)
            self.stats.to_autopilot += 1
        except OSError:  # ECONNREFUSED (nobody there yet), a full buffer: UDP loses it
            pass

    # ---- closing ---------------------------------------------------------------------------------

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)
        for name in ("_main", "_others"):
            sock = getattr(self, name)
            if sock is not None:
                sock.close()
                setattr(self, name, None)
        for name in ("_master", "_slave"):
            fd = getattr(self, name)
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
                setattr(self, name, None)
