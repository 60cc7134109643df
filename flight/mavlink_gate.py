"""The MAVLink gate: the only socket of the flight process that the network can reach, between the
autopilot and MAVSDK. MAVSDK 4.1 believes any sender on its port (a HEARTBEAT from another port that
claims system 1 in POSCTL ended a mission; one from system 42 was taken for the autopilot) and cannot
sign MAVLink 2: its C API (libcmavsdk) has no signing call. So MAVSDK no longer listens on the network.
It connects over TCP to this gate on 127.0.0.1 (a private connection: the gate accepts exactly one,
checks through /proc that its other end is a socket of this very process, and closes its listener), and
the gate passes on only what comes from the one autopilot:

- **One endpoint.** `udpout://HOST:PORT`: the autopilot is HOST:PORT, fixed. `udpin://HOST:PORT` with a
  configured `autopilot_endpoint`: that one, fixed. `udpin://HOST:PORT` alone: the first endpoint that
  sends a well-formed HEARTBEAT (CRC checked) from the configured system and component (1, 1 as PX4),
  and, with a key, validly signed; that endpoint is pinned for the life of the process. Without a key or
  a configured endpoint, a forger heard before the autopilot would be pinned instead: on a shared network
  configure one of the two (docs/companion.md, Security). Once pinned, the main socket is `connect()`ed
  to it, so the kernel itself delivers only the autopilot's datagrams there; a second socket on the same
  port (SO_REUSEPORT; only a process of the same user may join the port) takes everything else, and the
  gate reads it at a bounded rate only to count it (at most `FOREIGN_READ_BUDGET` datagrams, then a pause
  of `FOREIGN_PAUSE_S` before it is read again; beyond that the kernel drops them from its small buffer):
  a flood from another port can neither delay the autopilot's datagrams nor take the gate's time, and the
  GIL from the event loop, beyond that budget.
- **One system.** From the pinned endpoint, only frames whose system and component ids are the
  configured autopilot's go on to MAVSDK; others are dropped and counted by id.
- **Signing** (with a 32-byte key, flight/keys.py): every frame to the autopilot is signed as MAVLink 2
  specifies (https://mavlink.io/en/guide/message_signing.html: incompat flag 0x01, a 13-byte signature:
  link id, a 48-bit timestamp in 10 us units since 2015-01-01, and the first 6 bytes of
  SHA-256(key, frame, link id, timestamp)), and every frame from it must carry a valid signature with a
  timestamp newer than the last of its stream (a replayed frame is refused) and, for a stream's first
  frame, not more than a minute old. Unsigned, badly signed and replayed frames are dropped and counted.
  PX4 verifies signatures since PX4-Autopilot#25284 (2026); the SITL does it with pymavlink.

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
import threading
import time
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

FOREIGN_READ_BUDGET = 64  # datagrams read from the foreign socket per pass (to count them), at most
FOREIGN_PAUSE_S = 0.01  # after a full pass, the foreign socket is not read for this long: 6,400 datagrams/s
FOREIGN_RCVBUF = 64 * 1024  # the kernel drops what overflows: a flood costs the gate nothing more
MAX_COUNTED_KEYS = 64  # distinct endpoints / ids counted one by one; the rest as "other"
LOGGED_ENDPOINTS = 8  # foreign endpoints logged by name
MAX_TCP_BUFFER = 1 << 20  # MAVSDK's stream, unparsed, at most (it never comes near)
ACCEPT_TIMEOUT_S = 5.0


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


def split_frames(data: bytes) -> tuple[list[bytes], int]:
    """The MAVLink frames of one datagram, in order, and the number of bytes that were not part of one.
    A UDP datagram holds whole frames: anything that does not parse ends the datagram."""
    frames: list[bytes] = []
    i, n = 0, len(data)
    while i < n:
        magic = data[i]
        if magic == MAGIC_V2 and i + HEADER_V2 <= n:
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


def _socket_inodes_of_this_process() -> set[int]:
    inodes = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(int(target[8:-1]))
    return inodes


def _tcp_inode(local: tuple[str, int]) -> int | None:
    """The inode of the TCP socket whose local address is `local` (IPv4), from /proc/net/tcp."""
    want = f"{socket.inet_aton(local[0])[::-1].hex().upper()}:{local[1]:04X}"
    try:
        with open("/proc/net/tcp") as f:
            next(f)
            for line in f:
                parts = line.split()
                if len(parts) > 9 and parts[1] == want:
                    return int(parts[9])
    except OSError:
        return None
    return None


def peer_is_this_process(peer: tuple[str, int]) -> bool:
    """Whether the other end of an accepted loopback TCP connection is a socket of this process (Linux,
    through /proc; elsewhere, True: the listener's few milliseconds open are then the only guard)."""
    if not os.path.isdir("/proc/self/fd"):
        return True
    inode = _tcp_inode(peer)
    return inode is not None and inode in _socket_inodes_of_this_process()


class MavlinkGate:
    """See the module docstring. `open()` binds the address and the private listener (GateError when it
    cannot), `mavsdk_url` is what MAVSDK connects to, `start()` runs the thread, `close()` stops it."""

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
        self._listener: socket.socket | None = None
        self._mavsdk: socket.socket | None = None
        self._autopilot: tuple[str, int] | None = None
        self._tcp_buffer = bytearray()
        self._logged_endpoints = 0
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
            listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            listener.bind(("127.0.0.1", 0))
            listener.listen(1)
            self._listener = listener
        except OSError as exc:
            self.close()
            raise GateError(
                f"cannot open MAVLink address {self.url.mode}://{self.url.host}:{self.url.port}: {exc}"
            ) from exc

    @property
    def mavsdk_url(self) -> str:
        return f"tcpout://127.0.0.1:{self._listener.getsockname()[1]}"

    @property
    def local_address(self) -> tuple[str, int]:
        return self._main.getsockname()

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="mavlink-gate", daemon=True)
        self._thread.start()

    def _accept_mavsdk(self) -> bool:
        """Accept MAVSDK's connection (one, from this process); then no listener is left open."""
        deadline = time.monotonic() + ACCEPT_TIMEOUT_S
        self._listener.settimeout(0.1)
        while not self._stop.is_set() and time.monotonic() < deadline:
            try:
                conn, peer = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return False
            if peer_is_this_process(peer):
                conn.setblocking(False)
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self._mavsdk = conn
                self._listener.close()
                self._listener = None
                return True
            self._log("mavlink_gate_refused", peer=f"{peer[0]}:{peer[1]}", why="not this process")
            conn.close()
        self._log("mavlink_gate_error", error="MAVSDK did not connect to the gate")
        return False

    # ---- the thread ------------------------------------------------------------------------------

    def _run(self) -> None:
        if not self._accept_mavsdk():
            return
        sel = selectors.DefaultSelector()
        sel.register(self._main, selectors.EVENT_READ, "main")
        sel.register(self._mavsdk, selectors.EVENT_READ, "mavsdk")
        foreign_registered = False
        foreign_resume_s = 0.0  # the foreign socket paused until then (monotonic), after a full pass
        try:
            while not self._stop.is_set():
                timeout = 0.1
                if self._others is not None and not foreign_registered:
                    wait = foreign_resume_s - time.monotonic()
                    if wait <= 0:
                        sel.register(self._others, selectors.EVENT_READ, "foreign")
                        foreign_registered = True
                    else:
                        timeout = min(timeout, wait)
                for key, _ in sel.select(timeout=timeout):
                    if key.data == "main":
                        self._read_udp(self._main, budget=256)
                    elif key.data == "foreign":
                        if self._read_udp(self._others, budget=FOREIGN_READ_BUDGET) >= FOREIGN_READ_BUDGET:
                            sel.unregister(self._others)  # a flood: the rest waits, or the kernel drops it
                            foreign_registered = False
                            foreign_resume_s = time.monotonic() + FOREIGN_PAUSE_S
                    else:
                        if not self._read_mavsdk():
                            return
        except Exception as exc:  # never silently: the link's watchdogs will see the silence
            self._log("mavlink_gate_error", error=repr(exc)[:200])
        finally:
            sel.close()

    def _read_udp(self, sock: socket.socket, budget: int) -> int:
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

    def _from_network(self, data: bytes, addr: tuple[str, int]) -> None:
        frames, garbage = split_frames(data)
        with self._lock:
            if self._autopilot is None:
                if not self._try_pin(frames, addr):
                    self.stats.before_pin += 1
                    return
            elif addr != self._autopilot:
                self._count_foreign(addr, frames, garbage)
                return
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
            self._to_mavsdk(b"".join(passed))
            self.stats.to_mavsdk += len(passed)

    def _count_foreign(self, addr, frames, garbage) -> None:
        s = self.stats
        s.foreign_datagrams += 1
        name = f"{addr[0]}:{addr[1]}"
        first = name not in s.foreign_endpoints
        _count(s.foreign_endpoints, name)
        heartbeats = sum(1 for f in frames if frame_ids(f)[2] == MSG_HEARTBEAT)
        s.foreign_heartbeats += heartbeats
        if first and self._logged_endpoints < LOGGED_ENDPOINTS:
            self._logged_endpoints += 1
            self._log("mavlink_foreign", endpoint=name, frames=len(frames), heartbeats=heartbeats, garbage=garbage)

    def _try_pin(self, frames: list[bytes], addr) -> bool:
        """udpin, nothing pinned yet: pin `addr` if it sent the autopilot's HEARTBEAT (well formed, from the
        configured ids, an autopilot, signed when signing is on)."""
        for frame in frames:
            sysid, compid, msgid = frame_ids(frame)
            if msgid != MSG_HEARTBEAT or sysid != self.system_id or compid != self.component_id:
                continue
            if not _crc_ok(frame, HEARTBEAT_CRC_EXTRA):
                continue
            header = HEADER_V2 if frame[0] == MAGIC_V2 else HEADER_V1
            if frame[1] < 6 or frame[header + 5] == MAV_AUTOPILOT_INVALID:  # autopilot: byte 5 of the payload
                continue
            if self.signer is not None and self.signer.verify(frame, record=False) is not None:
                continue
            self._pin(addr)
            return True
        return False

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

    def _to_mavsdk(self, data: bytes) -> None:
        try:
            self._mavsdk.sendall(data)
        except (BlockingIOError, InterruptedError):
            pass  # MAVSDK not reading: it is the one that is stuck; a lost frame is what UDP would do
        except OSError as exc:
            self._log("mavlink_gate_error", error=f"MAVSDK's connection: {exc}")

    def _read_mavsdk(self) -> bool:
        try:
            data = self._mavsdk.recv(65536)
        except (BlockingIOError, InterruptedError):
            return True
        except OSError as exc:
            if exc.errno not in (errno.ECONNRESET,):
                self._log("mavlink_gate_error", error=f"MAVSDK's connection: {exc}")
            return False
        if not data:
            return False
        buf = self._tcp_buffer
        buf += data
        if len(buf) > MAX_TCP_BUFFER:
            buf.clear()
        while buf:
            if buf[0] not in (MAGIC_V1, MAGIC_V2):
                nxt = min((i for i in (buf.find(MAGIC_V2), buf.find(MAGIC_V1)) if i >= 0), default=len(buf))
                del buf[:nxt]
                continue
            frames, _ = split_frames(bytes(buf[: HEADER_V2 + 255 + 2 + SIGNATURE_LEN]))
            if not frames:
                if len(buf) >= HEADER_V2 + 255 + 2 + SIGNATURE_LEN:
                    del buf[:1]  # a magic byte that starts nothing
                    continue
                break  # the rest of the frame is still on its way
            frame = frames[0]
            del buf[: len(frame)]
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
        for name in ("_mavsdk", "_listener", "_main", "_others"):
            sock = getattr(self, name)
            if sock is not None:
                sock.close()
                setattr(self, name, None)
