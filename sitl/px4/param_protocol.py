"""PX4's mavlink parameter protocol: PARAM_REQUEST_LIST, PARAM_REQUEST_READ (by name or index) and
PARAM_SET, on the table of sitl/px4/params.py. Every set is clamped to the parameter's range and echoed
to every peer, as PX4 does."""

from __future__ import annotations

from collections.abc import Callable

from pymavlink.dialects.v20 import common as mavlink

from sitl.px4.outbox import Outbox
from sitl.px4.params import ParamError, ParamTable
from sitl.px4.topics import Address


def _param_name(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return raw.rstrip("\x00")


class ParamProtocol:
    def __init__(self, params: ParamTable, outbox: Outbox, on_set: Callable[[], None]):
        self._params = params
        self._out = outbox
        self._on_set = on_set  # after a value changed: the vehicle obeys it at once

    def _param_value(self, name: str) -> mavlink.MAVLink_param_value_message:
        params = self._params
        spec = params.spec(name)
        return self._out.mav.param_value_encode(
            name.encode(), params.wire_value(name), spec.kind, len(params), params.index(name)
        )

    def on_param_request_list(self, msg, sender: Address | None) -> None:
        for name in self._params.names():
            self._out.send(self._param_value(name), sender)

    def on_param_request_read(self, msg, sender: Address | None) -> None:
        name = _param_name(msg.param_id)
        names = self._params.names()
        if msg.param_index >= 0:
            if msg.param_index < len(names):
                self._out.send(self._param_value(names[msg.param_index]), sender)
        elif name in names:
            self._out.send(self._param_value(name), sender)

    def on_param_set(self, msg, sender: Address | None) -> None:
        name = _param_name(msg.param_id)
        params = self._params
        try:
            value = params.from_wire(name, msg.param_value, msg.param_type) if name in params.names() else None
            if value is None:
                raise ParamError(f"unknown parameter {name!r}")
            params.set(name, value)
        except ParamError as exc:
            self._out.statustext(mavlink.MAV_SEVERITY_WARNING, f"Param set refused: {exc}"[:50])
            return
        self._on_set()
        self._out.send(self._param_value(name))  # every set is echoed, to every peer, as PX4 does
