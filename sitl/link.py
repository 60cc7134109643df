"""UDP endpoints of the SITL, with fault injection (loss and delay, both directions).

`udpout://HOST:PORT` binds a local port of its own and sends to HOST:PORT, as PX4 SITL does; replies
come back to that port. `udpin://HOST:PORT` listens there and answers whoever spoke to it: at most
`max_peers` of them (docs/sitl.md, "Floods").

`poll()` reads at most what its caller allows (a count of datagrams and of bytes): under a flood, the rest
waits in the kernel's receive buffer, and the kernel drops what overflows it. On Linux the socket reports
how many it dropped (SO_RXQ_OVFL), in `kernel_drops`.
"""

from __future__ import annotations

import heapq
import itertools
import socket
import struct
import sys
import time
from dataclasses import dataclass

import numpy as np

from flight.udp_url import UdpUrl

Address = tuple[str, int]

# Linux's SO_RXQ_OVFL (asm-generic/socket.h), which Python's socket module does not name: with it on, each
# datagram read carries the socket's count of datagrams the kernel dropped for want of buffer space.
SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)
_ANCILLARY_BYTES = socket.CMSG_SPACE(4)
MAX_DATAGRAM_BYTES = 65535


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

    def __init__(
        self,
        url: UdpUrl,
        faults: LinkFaults | None = None,
        seed: int = 0,
        *,
        receive_buffer_bytes: int = 4 * 1024 * 1024,
        max_peers: int = 8,
        peer_silence_s: float = 5.0,
        auto_peers: bool = True,
    ):
        """`max_peers`, `peer_silence_s`, `auto_peers`: the peers of a udpin endpoint (`admit`). With
        `auto_peers` every sender is admitted as it is read; without, the owner admits the senders it
        trusts (the SITL: those that sent a valid, and with signing on validly signed, MAVLink message)."""
        self.url = url
        self.faults = faults or LinkFaults()
        self._rng = np.random.default_rng(seed)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 * 1024 * 1024)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, receive_buffer_bytes)
        self._drop_counts = False
        if sys.platform.startswith("linux"):
            try:
                self._sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
                self._drop_counts = True
            except OSError:
                pass
        self.max_peers = max_peers
        self.peer_silence_s = peer_silence_s
        self.auto_peers = auto_peers
        self._heard: dict[Address, float] = {}  # peer -> when it was last admitted (monotonic s)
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
        self.exhausted = False  # the last poll() stopped at its limit: more may be waiting in the kernel
        self.read = self.read_bytes = 0  # datagrams and bytes read from the socket (before faults)
        self.kernel_drops = 0  # datagrams the kernel dropped, its receive buffer full (Linux; 0 elsewhere)
        self.peers_refused = 0  # udpin: senders not admitted, every peer still talking
        self.peers_evicted = 0  # udpin: peers replaced by a new one after `peer_silence_s` of silence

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

    def admit(self, addr: Address, now: float | None = None) -> bool:
        """Take `addr` as a peer of a udpin endpoint (telemetry goes to every peer), or note that a peer spoke.
        At most `max_peers`: when full, the peer silent the longest is replaced if it has been silent for
        `peer_silence_s`; otherwise the newcomer is refused (a peer that keeps talking is never evicted).
        A udpout endpoint's one peer is fixed: this does nothing there. Returns whether `addr` is a peer."""
        if not self.url.listens:
            return addr in self.peers
        now = time.monotonic() if now is None else now
        if addr in self._heard:
            self._heard[addr] = now
            return True
        if len(self.peers) >= self.max_peers:
            oldest = min(self.peers, key=self._heard.__getitem__)
            if now - self._heard[oldest] < self.peer_silence_s:
                self.peers_refused += 1
                return False
            self.peers.remove(oldest)
            del self._heard[oldest]
            self.peers_evicted += 1
        self.peers.append(addr)
        self._heard[addr] = now
        return True

    def poll(self, max_datagrams: int | None = None, max_bytes: int | None = None) -> list[tuple[bytes, Address]]:
        """Flush due delayed datagrams and return the ones that have arrived, with their senders. Reads at
        most `max_datagrams` datagrams and stops once `max_bytes` have been read (None: until the socket is
        empty); `exhausted` then says whether a limit stopped it, so that more may be waiting."""
        now = time.monotonic()
        while self._outgoing and self._outgoing[0][0] <= now:
            _, _, data, addr = heapq.heappop(self._outgoing)
            self._sendto(data, addr)
        count = nbytes = 0
        max_datagrams = -1 if max_datagrams is None else max_datagrams
        max_bytes = -1 if max_bytes is None else max_bytes
        self.exhausted = False
        while True:
            if count == max_datagrams or (max_bytes >= 0 and nbytes >= max_bytes):
                self.exhausted = True
                break
            try:
                if self._drop_counts:
                    data, ancillary, _, addr = self._sock.recvmsg(MAX_DATAGRAM_BYTES, _ANCILLARY_BYTES)
                    for level, kind, value in ancillary:
                        if level == socket.SOL_SOCKET and kind == SO_RXQ_OVFL and len(value) >= 4:
                            self.kernel_drops = struct.unpack("=I", value[:4])[0]
                else:
                    data, addr = self._sock.recvfrom(MAX_DATAGRAM_BYTES)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ECONNREFUSED reported for an earlier send
                count += 1  # counted against the limit all the same: a loop of errors stays bounded
                continue
            count += 1
            nbytes += len(data)
            if self.faults.loss and self._rng.random() < self.faults.loss:
                self.dropped += 1
                continue
            if self.auto_peers:
                self.admit(addr, now)
            heapq.heappush(self._incoming, (now + self.faults.delay_s, next(self._seq), data, addr))
        self.read += count
        self.read_bytes += nbytes
        arrived = []
        while self._incoming and self._incoming[0][0] <= now:
            _, _, data, addr = heapq.heappop(self._incoming)
            arrived.append((data, addr))
        self.received += len(arrived)
        return arrived

    def close(self) -> None:
        self._sock.close()
