"""Addresses as MAVSDK writes them (DESIGN.md): `udpin://HOST:PORT` listens on HOST:PORT, and
`udpout://HOST:PORT` sends to HOST:PORT from a bound port of its own. One parser for the SITL, the flight
process and the command line."""

from __future__ import annotations

from dataclasses import dataclass


class UrlError(ValueError):
    """An address that is not `udpin://HOST:PORT` or `udpout://HOST:PORT`."""


@dataclass(frozen=True)
class UdpUrl:
    mode: str  # "udpin" (listen) or "udpout" (send)
    host: str
    port: int

    @property
    def listens(self) -> bool:
        return self.mode == "udpin"

    def __str__(self) -> str:
        return f"{self.mode}://{self.host}:{self.port}"


def parse_udp_url(text: str) -> UdpUrl:
    """Parse `udpin://HOST:PORT` or `udpout://HOST:PORT`; raises UrlError saying what is expected."""
    expected = "expected udpin://HOST:PORT (listen) or udpout://HOST:PORT (send), e.g. udpout://127.0.0.1:14540"
    mode, sep, rest = text.partition("://")
    if not sep or mode not in ("udpin", "udpout"):
        raise UrlError(f"{text!r}: {expected}")
    host, sep, port_text = rest.rpartition(":")
    if not sep or not host or not port_text.isdigit():
        raise UrlError(f"{text!r}: {expected}")
    port = int(port_text)
    if not 0 < port < 65536:
        raise UrlError(f"{text!r}: port {port} is not in 1..65535")
    if mode == "udpout" and host in ("0.0.0.0", "::"):
        raise UrlError(f"{text!r}: udpout needs the address of the receiver, not {host}")
    return UdpUrl(mode, host.strip("[]"), port)
