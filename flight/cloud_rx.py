"""The cloud receiver of the flight process: an asyncio UDP endpoint on `udpin://HOST:PORT` that feeds every
datagram to a `flight.cloud_wire.Reassembler` and keeps the newest complete scan.

The reassembler is pure and does the judging (docs/cloud-stream.md): garbage, corrupted, duplicated, late
and out-of-order datagrams are counted in its `stats` and never produce a cloud. This module adds only the
socket and the time each scan completed here (monotonic, for the flight process's own bookkeeping; the
Brain judges a cloud's age by its capture time on the vehicle's clock, not by this).

A full scan is a burst of 185 datagrams (272 kB), more than Linux's default receive buffer of 208 kB: the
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
    """Datagrams in, the newest complete `Cloud` out. Use `await CloudReceiver.open(url)`; read `latest`,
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
        for cloud in self.reassembler.feed(data):
            self.latest = cloud
            self.latest_received_s = time.monotonic()
            self.scans += 1
            self.first_scan.set()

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
        if self._transport is not None:
            self._transport.close()
            self._transport = None
