"""UDP endpoints of the SITL, with fault injection (loss and delay, both directions).

`udpout://HOST:PORT` binds a local port of its own and sends to HOST:PORT, as PX4 SITL does; replies
come back to that port. `udpin://HOST:PORT` listens there and answers whoever spoke to it.
"""

from __future__ import annotations

import heapq
import itertools
import socket
import time
from dataclasses import dataclass

import numpy as np

from flight.udp_url import UdpUrl

Address = tuple[str, int]


@dataclass(frozen=True)
class LinkFaults:
    """Faults applied to every datagram: dropped with probability `loss`, delayed by `delay_s`."""

    loss: float = 0.0
    delay_s: float = 0.0

    def __post_init__(self):
        if not 0.0 <= self.loss < 1.0:
            raise ValueError(f"loss must be in [0, 1), got {self.loss}")
        if not 0.0 <= self.delay_s <= 10.0:
            raise ValueError(f"delay must be in [0, 10] s, got {self.delay_s}")


class UdpEndpoint:
    """A non-blocking UDP socket for one address, with faults. `poll()` moves delayed datagrams along
    and returns what has arrived; call it often."""

    def __init__(self, url: UdpUrl, faults: LinkFaults | None = None, seed: int = 0):
        self.url = url
        self.faults = faults or LinkFaults()
        self._rng = np.random.default_rng(seed)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 * 1024 * 1024)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
        if url.listens:
            self._sock.bind((url.host, url.port))
            self.peers: list[Address] = []
        else:
            self._sock.bind(("0.0.0.0" if url.host not in ("127.0.0.1", "localhost") else "127.0.0.1", 0))
            self.peers = [(socket.gethostbyname(url.host), url.port)]
        self._sock.setblocking(False)
        self._outgoing: list[tuple[float, int, bytes, Address]] = []
        self._incoming: list[tuple[float, int, bytes, Address]] = []
        self._seq = itertools.count()
        self.sent = self.received = self.dropped = self.send_errors = 0

    @property
    def local_address(self) -> Address:
        return self._sock.getsockname()

    def fileno(self) -> int:
        return self._sock.fileno()

    def send(self, data: bytes, to: Address | None = None) -> None:
        """Send to one address, or to every peer (the udpout target, or whoever spoke to a udpin)."""
        targets = [to] if to is not None else self.peers
        for addr in targets:
            if self.faults.loss and self._rng.random() < self.faults.loss:
                self.dropped += 1
                continue
            if self.faults.delay_s:
                heapq.heappush(self._outgoing, (time.monotonic() + self.faults.delay_s, next(self._seq), data, addr))
            else:
                self._sendto(data, addr)

    def _sendto(self, data: bytes, addr: Address) -> None:
        try:
            self._sock.sendto(data, addr)
            self.sent += 1
        except OSError:  # nobody listening yet (ICMP refused), buffer full: UDP loses it, as a radio would
            self.send_errors += 1

    def poll(self) -> list[tuple[bytes, Address]]:
        """Flush due delayed datagrams and return the ones that have arrived, with their senders."""
        now = time.monotonic()
        while self._outgoing and self._outgoing[0][0] <= now:
            _, _, data, addr = heapq.heappop(self._outgoing)
            self._sendto(data, addr)
        while True:
            try:
                data, addr = self._sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ECONNREFUSED reported for an earlier send
                continue
            if self.faults.loss and self._rng.random() < self.faults.loss:
                self.dropped += 1
                continue
            if self.url.listens and addr not in self.peers:
                self.peers.append(addr)
            heapq.heappush(self._incoming, (now + self.faults.delay_s, next(self._seq), data, addr))
        arrived = []
        while self._incoming and self._incoming[0][0] <= now:
            _, _, data, addr = heapq.heappop(self._incoming)
            arrived.append((data, addr))
        self.received += len(arrived)
        return arrived

    def close(self) -> None:
        self._sock.close()
