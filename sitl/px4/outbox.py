"""What the emulated PX4 says: MAVLink messages queued for the runner to send, STATUSTEXTs, and the
events of the ground-truth log. It also holds the time of the call being served (`handle`, `step`,
`telemetry`): the emulation reads no clock."""

from __future__ import annotations

from collections.abc import Callable

from pymavlink.dialects.v20 import common as mavlink

from sitl.px4.topics import Address, Event


class Outbox:
    def __init__(self, mav: mavlink.MAVLink, statustext_hook: Callable[[str], None] | None = None):
        self.mav = mav  # encodes; the runner packs with it (sequence numbers, signing)
        self.events: list[Event] = []
        self.now_s = 0.0
        self._out: list[tuple[mavlink.MAVLink_message, Address | None]] = []
        self._statustext_hook = statustext_hook

    def send(self, msg: mavlink.MAVLink_message, to: Address | None = None) -> None:
        """Queue a message for one peer, or for every peer (None)."""
        self._out.append((msg, to))

    def drain(self) -> list[tuple[mavlink.MAVLink_message, Address | None]]:
        out, self._out = self._out, []
        return out

    def statustext(self, severity: int, text: str) -> None:
        self.send(self.mav.statustext_encode(severity, text[:50].encode()))
        if self._statustext_hook:
            self._statustext_hook(text)

    def event(self, kind: str, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        """An event for the log, also said as a STATUSTEXT."""
        self.log(kind, text)
        self.statustext(severity, text)

    def log(self, kind: str, text: str) -> None:
        """An event for the log only (mode changes: PX4 announces them in HEARTBEAT)."""
        self.events.append(Event(self.now_s, kind, text))

    def time_boot_ms(self) -> int:
        return int(self.now_s * 1000.0) & 0xFFFFFFFF
