"""The cloud receiver of the flight process: an asyncio UDP endpoint on `udpin://HOST:PORT` that feeds every
datagram to a `flight.cloud_wire.Reassembler` and keeps the newest scan it delivered, whole or with the
sectors that arrived (its `coverage` names the others).

The reassembler is pure and does the judging (docs/cloud-stream.md): unauthenticated (not signed with the
stream's key), garbage, corrupted, duplicated, late and out-of-order datagrams are counted in its `stats`
and never produce a cloud. This module gives it each datagram's source address, so that the sender is
pinned (only by a fresh datagram: a replayed old capture is `stale_replays` and pins nothing; another
address is `wrong_sender`; a re-pin only after the pinned sender has sent nothing fresh for `repin_after_s`,
logged; `sender_host` / `sender_port`, the flight process's `cloud_sender`, restrict who may be pinned at
all), and the vehicle's clock, so that a scan stamped in the future or too old is
refused (`from_future`, `too_old`; before the clock is synced nothing is delivered: `unsynced`). This module adds the
socket, the receiver's clock (monotonic: a scan with datagrams missing is delivered once no datagram of it
has come for `settle_s`, by a timer on the event loop, if no newer scan settles it first) and the time
each scan was delivered here (for the flight process's own bookkeeping; the Brain judges a cloud's age by
its capture time on the vehicle's clock, not by this).

A full scan is a burst of about 220 datagrams (275 kB), more than Linux's default receive buffer of 208 kB: the
socket asks for 4 MiB, so that a burst that arrives while the event loop is busy with a control tick
waits in the kernel instead of being dropped there, where nothing would count it.

Floods. The event loop reads at most `MAIN_READ_BUDGET` datagrams each time the socket is ready, so a
flood cannot hold the loop. Once a sender is pinned, the socket is `connect()`ed to it: the kernel then
delivers only the sensor's datagrams there, and a second socket on the same port (SO_REUSEPORT; only a
process of the same user may join a port) takes everyone else's, read at most `OTHERS_READ_BUDGET`
datagrams every `OTHERS_PAUSE_S` (to count them, and to see a restarted sensor, which the reassembler
re-pins); beyond that the kernel drops them from its small buffer. A flood from another address then
costs the flight process a bounded share of its event loop, and never delays the sensor's datagrams.
"""

from __future__ import annotations

import asyncio
import math
import socket
import time
from collections.abc import Callable

from flight.cloud_wire import Reassembler, ReassemblerStats
from flight.udp_url import UdpUrl, UrlError, parse_udp_url
from perception.cloud import Cloud

RECEIVE_BUFFER_BYTES = 4 * 1024 * 1024
MAIN_READ_BUDGET = 512  # datagrams read per readiness of the main socket (a full scan is about 220)
OTHERS_READ_BUDGET = 64  # datagrams read from the others' socket in any OTHERS_PAUSE_S, at most
OTHERS_READ_BYTES = 128 * 1024  # and bytes (each is MAC-checked: big datagrams cost more)
OTHERS_PAUSE_S = 0.01
OTHERS_RECEIVE_BUFFER_BYTES = 256 * 1024


class CloudReceiver:
    """Datagrams in, the newest delivered `Cloud` out. Use `await CloudReceiver.open(url, key=...,
    vehicle_clock=...)`; read `latest`, `latest_received_s` (monotonic) and `stats`; wait for the first
    scan with `first_scan`; `close()`.

    vehicle_clock(monotonic_s) -> the vehicle's clock then (s; NaN before it is synced), e.g.
    `flight.link.VehicleClock.now`. on_event(kind, **fields): told of each sender pinned (kind
    "cloud_sender_pinned", with `sender`, `previous`, `repin`), e.g. the flight log's log_event."""

    def __init__(
        self,
        url: UdpUrl,
        reassembler: Reassembler,
        vehicle_clock: Callable[[float], float],
        on_event: Callable[..., None] | None = None,
    ):
        self.url = url
        self.reassembler = reassembler
        self.vehicle_clock = vehicle_clock
        self.on_event = on_event
        self._latest: Cloud | None = None
        self.latest_received_s = -float("inf")
        self.scans = 0
        self.withdrawn = 0  # clouds dropped after delivery because the vehicle's clock went back past them
        self.first_scan = asyncio.Event()
        self.receive_buffer_bytes = 0
        self._sock: socket.socket | None = None  # the main socket: connected to the pinned sender
        self._others: socket.socket | None = None  # the same port, everyone else (once a sender is pinned)
        self._others_timer: asyncio.TimerHandle | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._timer: asyncio.TimerHandle | None = None
        self.others_read = 0
        self._others_window_s = -1e9
        self._others_used = 0
        self._others_bytes = 0  # datagrams read from the others' socket (all also in the reassembler's stats)

    @classmethod
    async def open(
        cls,
        url: str,
        *,
        key: bytes | None,
        vehicle_clock: Callable[[float], float],
        insecure: bool = False,
        max_age_s: float = 0.3,
        future_tolerance_s: float = 0.1,
        repin_after_s: float = 1.0,
        sender_host: str | None = None,
        sender_port: int | None = None,
        on_event: Callable[..., None] | None = None,
    ) -> CloudReceiver:
        """Bind `url` (it must be `udpin://HOST:PORT`: the flight process listens for the cloud) and read
        the stream signed with `key` (32 bytes; `key=None, insecure=True` reads it unauthenticated, an
        explicit opt-out). Raises UrlError for another address, ValueError for a bad key, and OSError when
        the port cannot be bound."""
        reassembler = Reassembler(
            key,
            insecure=insecure,
            vehicle_clock=lambda: vehicle_clock(time.monotonic()),
            max_age_s=max_age_s,
            future_tolerance_s=future_tolerance_s,
            repin_after_s=repin_after_s,
            sender_host=sender_host,
            sender_port=sender_port,
        )
        parsed = parse_udp_url(url)
        if not parsed.listens:
            raise UrlError(
                f"{url!r}: the cloud receiver listens; expected udpin://HOST:PORT, e.g. udpin://127.0.0.1:15000"
            )
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
            sock.bind((parsed.host, parsed.port))
            sock.setblocking(False)
        except OSError:
            sock.close()
            raise
        receiver = cls(parsed, reassembler, vehicle_clock, on_event)
        receiver.receive_buffer_bytes = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        receiver._sock = sock
        receiver._loop = asyncio.get_running_loop()
        receiver._loop.add_reader(sock.fileno(), receiver._read_main)
        return receiver

    def _read_main(self) -> None:
        for _ in range(MAIN_READ_BUDGET):
            if not self._read_one(self._sock):
                break
        self._arm_settle_timer()

    def _read_others(self) -> None:
        """A token bucket: at most OTHERS_READ_BUDGET datagrams and OTHERS_READ_BYTES bytes in any window of
        OTHERS_PAUSE_S; once spent, the socket is not watched until the window ends (the kernel keeps or
        drops the rest). Counted per window, not per readiness: a flood of big datagrams, a few of which fill
        the buffer at a time, is bounded too."""
        now = time.monotonic()
        if now - self._others_window_s >= OTHERS_PAUSE_S:
            self._others_window_s, self._others_used, self._others_bytes = now, 0, 0
        while self._others_used < OTHERS_READ_BUDGET and self._others_bytes < OTHERS_READ_BYTES:
            size = self._read_one(self._others)
            if not size:
                break
            self.others_read += 1
            self._others_used += 1
            self._others_bytes += size
        else:
            if self._others is not None and self._loop is not None:
                self._loop.remove_reader(self._others.fileno())
                resume = max(0.0, self._others_window_s + OTHERS_PAUSE_S - time.monotonic())
                self._others_timer = self._loop.call_later(resume, self._resume_others)
        self._arm_settle_timer()

    def _resume_others(self) -> None:
        self._others_timer = None
        if self._others is not None and self._loop is not None:
            self._loop.add_reader(self._others.fileno(), self._read_others)

    def _read_one(self, sock: socket.socket | None) -> int:
        """Read and handle one datagram: its size (at least 1 when one was read or an error taken), 0 when dry."""
        if sock is None:
            return 0
        try:
            data, addr = sock.recvfrom(65535)
        except (BlockingIOError, InterruptedError):
            return 0
        except OSError:  # an ICMP error for something sent earlier: UDP carries on
            return 1
        self.datagram_received(data, addr)
        return max(1, len(data))

    def datagram_received(self, data: bytes, addr) -> None:
        pins = len(self.reassembler.pin_history)
        self._take(self.reassembler.feed(data, time.monotonic(), addr))
        if len(self.reassembler.pin_history) != pins:
            previous, sender = self.reassembler.pin_history[-1]
            self._pin_socket(sender)
            if self.on_event is not None:
                self.on_event(
                    "cloud_sender_pinned",
                    sender=f"{sender[0]}:{sender[1]}",
                    previous=None if previous is None else f"{previous[0]}:{previous[1]}",
                    repin=previous is not None,
                )

    def _pin_socket(self, sender) -> None:
        """The main socket hears only `sender` from now on; the others' socket (made the first time) the rest."""
        if self._sock is None or self._loop is None:
            return
        if self._others is None:
            others = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                others.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
                others.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, OTHERS_RECEIVE_BUFFER_BYTES)
                others.bind(self._sock.getsockname())
                others.setblocking(False)
            except OSError:
                others.close()
                return  # the port stays unconnected: everything keeps coming through the main socket
            self._others = others
            self._loop.add_reader(others.fileno(), self._read_others)
        try:
            self._sock.connect(sender)
        except OSError:
            pass

    @property
    def latest(self) -> Cloud | None:
        """The newest scan delivered, or None. None too when the vehicle's clock now puts its capture time
        more than the tolerance in the future (the clock went back, e.g. the vehicle rebooted): a cloud from
        the future never counts as fresh (the reassembler already refused such scans on delivery)."""
        cloud = self._latest
        if cloud is None:
            return None
        now = self.vehicle_clock(time.monotonic())
        if math.isfinite(now) and cloud.capture_time_s > now + self.reassembler.future_tolerance_s:
            self.withdrawn += 1
            self._latest = None
            return None
        return cloud

    def _take(self, clouds: list[Cloud]) -> None:
        for cloud in clouds:
            self._latest = cloud
            self.latest_received_s = time.monotonic()
            self.scans += 1
            self.first_scan.set()

    def _arm_settle_timer(self) -> None:
        """A timer at the held scan's settle time, so that a scan with datagrams missing is delivered then,
        not when the next scan begins (a sensor period later)."""
        deadline = self.reassembler.next_deadline_s()
        if deadline is None or self._timer is not None or self._sock is None:
            return
        self._timer = asyncio.get_running_loop().call_later(max(0.0, deadline - time.monotonic()), self._settle)

    def _settle(self) -> None:
        self._timer = None
        self._take(self.reassembler.expire(time.monotonic()))
        self._arm_settle_timer()

    @property
    def stats(self) -> ReassemblerStats:
        return self.reassembler.stats

    @property
    def local_port(self) -> int:
        if self._sock is None:
            return self.url.port
        return self._sock.getsockname()[1]

    def close(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        if self._others_timer is not None:
            self._others_timer.cancel()
            self._others_timer = None
        for name in ("_sock", "_others"):
            sock = getattr(self, name)
            if sock is not None:
                if self._loop is not None and not self._loop.is_closed():
                    self._loop.remove_reader(sock.fileno())
                sock.close()
                setattr(self, name, None)
