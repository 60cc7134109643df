"""The cloud receiver of the flight process: an asyncio UDP endpoint on `udpin://HOST:PORT` that feeds every
datagram to a `flight.cloud_wire.Reassembler` and keeps the newest scan it delivered, whole or with the
sectors that arrived (its `coverage` names the others).

The reassembler is pure and does the judging (docs/cloud-stream.md): garbage, corrupted, duplicated, late
and out-of-order datagrams are counted in its `stats` and never produce a cloud. This module adds the
socket, the receiver's clock (monotonic: a scan with datagrams missing is delivered once no datagram of it
has come for `settle_s`, by a timer on the event loop, if no newer scan settles it first) and the time
each scan was delivered here (for the flight process's own bookkeeping; the Brain judges a cloud's age by
its capture time on the vehicle's clock, not by this).

A full scan is a burst of about 220 datagrams (275 kB), more than Linux's default receive buffer of 208 kB: the
socket asks for 4 MiB, so that a burst that arrives while the event loop is busy with a control tick
waits in the kernel instead of being dropped there, where nothing would count it.
"""

from __future__ import annotations

import asyncio
import socket
import time

from flight.cloud_wire import Reassembler, ReassemblerStats
from flight.udp_url import UdpUrl, UrlError, parse_udp_url
from perception.cloud import Cloud

RECEIVE_BUFFER_BYTES = 4 * 1024 * 1024


class CloudReceiver(asyncio.DatagramProtocol):
    """Datagrams in, the newest delivered `Cloud` out. Use `await CloudReceiver.open(url)`; read `latest`,
    `latest_received_s` (monotonic) and `stats`; wait for the first scan with `first_scan`; `close()`."""

    def __init__(self, url: UdpUrl, reassembler: Reassembler | None = None):
        self.url = url
        self.reassembler = reassembler or Reassembler()
        self.latest: Cloud | None = None
        self.latest_received_s = -float("inf")
        self.scans = 0
        self.first_scan = asyncio.Event()
        self.receive_buffer_bytes = 0
        self._transport: asyncio.DatagramTransport | None = None
        self._timer: asyncio.TimerHandle | None = None

    @classmethod
    async def open(cls, url: str) -> CloudReceiver:
        """Bind `url` (it must be `udpin://HOST:PORT`: the flight process listens for the cloud). Raises
        UrlError for another address and OSError when the port cannot be bound."""
        parsed = parse_udp_url(url)
        if not parsed.listens:
            raise UrlError(
                f"{url!r}: the cloud receiver listens; expected udpin://HOST:PORT, e.g. udpin://0.0.0.0:15000"
            )
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
            sock.bind((parsed.host, parsed.port))
            sock.setblocking(False)
        except OSError:
            sock.close()
            raise
        receiver = cls(parsed)
        receiver.receive_buffer_bytes = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        loop = asyncio.get_running_loop()
        await loop.create_datagram_endpoint(lambda: receiver, sock=sock)
        return receiver

    # asyncio.DatagramProtocol
    def connection_made(self, transport) -> None:
        self._transport = transport

    def datagram_received(self, data: bytes, addr) -> None:
        self._take(self.reassembler.feed(data, time.monotonic()))
        self._arm_settle_timer()

    def _take(self, clouds: list[Cloud]) -> None:
        for cloud in clouds:
            self.latest = cloud
            self.latest_received_s = time.monotonic()
            self.scans += 1
            self.first_scan.set()

    def _arm_settle_timer(self) -> None:
        """A timer at the held scan's settle time, so that a scan with datagrams missing is delivered then,
        not when the next scan begins (a sensor period later)."""
        deadline = self.reassembler.next_deadline_s()
        if deadline is None or self._timer is not None or self._transport is None:
            return
        self._timer = asyncio.get_running_loop().call_later(max(0.0, deadline - time.monotonic()), self._settle)

    def _settle(self) -> None:
        self._timer = None
        self._take(self.reassembler.expire(time.monotonic()))
        self._arm_settle_timer()

    def error_received(self, exc: Exception) -> None:  # e.g. ICMP errors: UDP carries on
        pass

    @property
    def stats(self) -> ReassemblerStats:
        return self.reassembler.stats

    @property
    def local_port(self) -> int:
        if self._transport is None:
            return self.url.port
        return self._transport.get_extra_info("sockname")[1]

    def close(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        if self._transport is not None:
            self._transport.close()
            self._transport = None
