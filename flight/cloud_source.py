"""What the flight loop reads of a cloud source that hands scans over from a thread of its own (the zenoh
source, flight/cloud_zenoh.py; the Ouster source, flight/cloud_ouster.py): the newest scan taken, and its
bookkeeping. The UDP cloud stream's receiver (flight/cloud_rx.py) keeps its own, with its sectors."""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable

from perception.cloud import Cloud


def with_refusals(line: str, counts) -> str:
    """A source's one-line summary: `line` and what it refused, each count that is not 0 with what it
    counts (`counts`: (n, what) pairs), or "nothing refused"."""
    refused = [f"{n} {what}" for n, what in counts if n]
    return line + (f"; refused {', '.join(refused)}" if refused else "; nothing refused")


class NewestCloud:
    """`latest`, `latest_received_s` (monotonic), `scans`, `first_scan`; a source calls `_deliver` on the
    event loop with each scan it takes."""

    vehicle_clock: Callable[[float], float]
    future_tolerance_s: float

    def _init_newest(self) -> None:
        self.scans = 0
        self.latest_received_s = -math.inf
        self.first_scan = asyncio.Event()
        self._latest: Cloud | None = None

    def _deliver(self, cloud: Cloud) -> None:
        self._latest = cloud
        self.scans += 1
        self.stats.scans_delivered += 1
        self.latest_received_s = time.monotonic()
        self.first_scan.set()

    @property
    def latest(self) -> Cloud | None:
        """The newest scan taken, or None (and None too once the vehicle's clock puts it in the future: the
        vehicle rebooted)."""
        cloud = self._latest
        if cloud is None:
            return None
        now = self.vehicle_clock(time.monotonic())
        if math.isfinite(now) and cloud.capture_time_s > now + self.future_tolerance_s:
            self._latest = None
            return None
        return cloud
