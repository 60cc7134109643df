"""The MAVSDK side of the flight process: one connection to PX4 through mavsdk 4.1.0's native asyncio API
(`mavsdk.asyncio`, the ctypes binding of libcmavsdk; no mavsdk_server, no gRPC).

What the rest of the flight process sees:
- `Telemetry`, kept current by one task per MAVSDK subscription (position and velocity, attitude, flight
  mode, armed, landed state, health, connection state, PX4's STATUSTEXT), each value with the monotonic
  time it arrived, so that the loop's watchdogs can tell stale from fresh;
- `VehicleClock`, the vehicle's boot clock (MAVLink time_boot_ms / 1000: the clock of the cloud's
  capture times) at any instant, from the time stamps of ATTITUDE_QUATERNION;
- setpoints (`set_velocity_ned`, `set_position_ned`), offboard start, arm, hold, land, disarm;
- `cut_setpoint_stream()`, which the stall watchdog calls from its own thread.

Stopping MAVSDK's setpoint stream without a mode change. MAVSDK's offboard plugin re-sends the last
setpoint at 20 Hz from its own thread (OffboardImpl's `add_call_every`), so a stalled loop would keep
the vehicle flying its last velocity. The Offboard API has no call that stops this and nothing else:
`offboard.stop()` stops it but also commands HOLD (a mode change, which is not the flight process's to
make when its loop is broken: PX4's own offboard-loss failsafe, COM_OBL_RC_ACT, is what the pilot
configured), and the plugin stops on its own only when a heartbeat shows that the vehicle has left
OFFBOARD. What does stop it is destroying the plugin: `OffboardAsync.destroy()` calls
`mavsdk_offboard_destroy`, whose C++ `~OffboardImpl` runs `deinit()` -> `stop_sending_setpoints()`
(removes the 20 Hz call), and sends nothing. Checked against the SITL: after the destroy the last
setpoint's age grows from that instant, and PX4's failsafe fires COM_OF_LOSS_T later; a new Offboard
plugin on the same system works afterwards. The flight process never sends another setpoint after a cut.

Setpoints are sent with the plugin's synchronous native call (it stores the setpoint, sends it once, and
returns; it does not block), made on the event loop's thread under a lock that `cut_setpoint_stream`
also takes: the plugin can then never be destroyed in the middle of a call, and a stalled event loop
never holds that lock (a call made through the executor, as OffboardAsync.set_velocity_ned does, could
leave the lock to be released only when the stalled loop resumes).
"""

from __future__ import annotations

import asyncio
import json
import math
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from mavsdk import LogLevel, log_subscribe
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, MavsdkConnectionError
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.offboard import OffboardError, PositionNedYaw, VelocityNedYaw
from mavsdk.plugins.telemetry import FlightMode, LandedState

from flight.mavlink_gate import GateError, MavlinkGate
from flight.udp_url import UrlError, parse_udp_url

ACTION_TIMEOUT_S = 5.0  # an action (arm, land, ...) that has not been acknowledged by then has failed


class LinkError(RuntimeError):
    """The vehicle could not be reached, or refused what was asked of it."""


class LinkAddressError(LinkError):
    """The MAVLink address could not be opened (bad input: nothing was started)."""


class VehicleClock:
    """The vehicle's boot clock at any monotonic instant.

    Each time-stamped telemetry message gives offset = (monotonic arrival) - (vehicle stamp), which is the
    true offset plus the message's latency (the link, MAVSDK's thread, the event loop). The smallest offset
    of the last `window_s` seconds is the one with the least latency, so now(m) = m - min(offset). A stamp
    more than 0.5 s older than the last one means the vehicle rebooted: the window starts again.
    """

    def __init__(self, window_s: float = 2.0):
        self.window_s = window_s
        self._window: deque[tuple[float, float]] = deque()  # (arrival, offset), offsets increasing
        self._last_stamp_s: float | None = None

    def observe(self, stamp_s: float, arrival_s: float) -> None:
        if self._last_stamp_s is not None and stamp_s < self._last_stamp_s - 0.5:
            self._window.clear()
        self._last_stamp_s = stamp_s
        offset = arrival_s - stamp_s
        while self._window and self._window[-1][1] >= offset:
            self._window.pop()
        self._window.append((arrival_s, offset))
        while self._window[0][0] < arrival_s - self.window_s:
            self._window.popleft()

    @property
    def synced(self) -> bool:
        return bool(self._window)

    def now(self, monotonic_s: float) -> float:
        """The vehicle's clock at `monotonic_s`, seconds (nan before the first stamp)."""
        return monotonic_s - self._window[0][1] if self._window else math.nan


class RoundTrip:
    """The link's round trip, from MAVLink TIMESYNC: the flight process sends TIMESYNC(tc1 = 0, ts1 = its
    monotonic clock in ns), the autopilot answers TIMESYNC(tc1 = its clock, ts1 = the same ts1), as PX4's
    mavlink module does (and the SITL), and the round trip is the time between. Only answers to requests
    of its own count (a ts1 it sent within the last 5 s; a forged or stray TIMESYNC is ignored). The
    estimate is the median of the last `window` round trips, seconds (nan before the first)."""

    def __init__(self, window: int = 9, max_pending: int = 32):
        self.window = window
        self.max_pending = max_pending
        self._pending: deque[int] = deque()
        self._samples: deque[float] = deque(maxlen=window)
        self.replies = 0
        self.ignored = 0
        # the two-way clock offset (the autopilot's boot clock less this computer's monotonic clock, s) of the
        # answer with the shortest round trip so far: within half that round trip of the truth
        self.best_offset_s = math.nan
        self.best_rtt_s = math.inf
        self._last_tc1_ns = 0

    def sent(self, ts1_ns: int) -> None:
        self._pending.append(ts1_ns)
        while len(self._pending) > self.max_pending:
            self._pending.popleft()

    def reply(self, ts1_ns: int, now_ns: int, tc1_ns: int = 0) -> float | None:
        """The round trip (s) of an answer to one of our requests, or None (not ours, or too old). `tc1_ns`,
        the autopilot's clock when it answered (PX4: its boot clock, ns), gives the two-way clock offset."""
        if ts1_ns not in self._pending or not 0 <= now_ns - ts1_ns <= 5_000_000_000:
            self.ignored += 1
            return None
        self._pending.remove(ts1_ns)
        rtt_s = (now_ns - ts1_ns) / 1e9
        self._samples.append(rtt_s)
        self.replies += 1
        if tc1_ns > 0 and tc1_ns < self._last_tc1_ns - 500_000_000:  # the autopilot rebooted: its clock restarted
            self.best_offset_s, self.best_rtt_s = math.nan, math.inf
        self._last_tc1_ns = max(tc1_ns, 0)
        if tc1_ns > 0 and rtt_s < self.best_rtt_s:
            self.best_rtt_s = rtt_s
            self.best_offset_s = tc1_ns / 1e9 - (ts1_ns + now_ns) / 2e9
        return rtt_s

    @property
    def estimate_s(self) -> float:
        return float(np.median(self._samples)) if self._samples else math.nan


@dataclass
class Telemetry:
    """The latest of each telemetry stream and when it arrived (monotonic seconds; -inf: never)."""

    position_ned: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    velocity_ned: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    position_at_s: float = -math.inf
    quaternion_wxyz: np.ndarray = field(default_factory=lambda: np.full(4, np.nan))
    attitude_at_s: float = -math.inf
    flight_mode: FlightMode | None = None
    flight_mode_at_s: float = -math.inf
    armed: bool | None = None
    landed_state: LandedState | None = None
    health: Any = None
    connected: bool = False
    received_at_s: float = -math.inf  # the last message of any stream
    round_trip_s: float = math.nan  # the link's round trip (RoundTrip.estimate_s); nan until measured
    attitude_px4_s: float = math.nan  # the attitude sample's own stamp, on PX4's boot clock
    # PX4's SYSTEM_TIME: its Unix time (GPS or RTC) less its boot clock, s; nan until it says (0: unknown)
    px4_unix_minus_boot_s: float = math.nan

    def position_age_s(self, now_s: float) -> float:
        return now_s - self.position_at_s

    def silence_s(self, now_s: float) -> float:
        return now_s - self.received_at_s


class Link:
    """One vehicle over MAVSDK. `await connect(url, timeout_s)`, then the telemetry runs until `close()`.

    log_event(name, **fields): where the link reports what happens (connection changes, STATUSTEXT,
    MAVSDK's own warnings, a cut stream); it may be called from any thread.
    """

    def __init__(
        self,
        log_event: Callable[..., None],
        *,
        system_id: int = 1,
        component_id: int = 1,
        signing_key: bytes | None = None,
        autopilot_endpoint: tuple[str, int] | None = None,
    ):
        self._log = log_event
        self.autopilot_endpoint = autopilot_endpoint
        self.system_id = system_id
        self.component_id = component_id
        self._signing_key = signing_key
        self.gate: MavlinkGate | None = None
        self.telemetry = Telemetry()
        self.clock = VehicleClock()
        self._mavsdk: Mavsdk | None = None
        self._system = None
        self._action: ActionAsync | None = None
        self._offboard: OffboardAsync | None = None
        self._offboard_lock = threading.Lock()
        self._tasks: list[asyncio.Task] = []
        self.stream_cut = False
        self.setpoints_sent = 0
        self._direct = None  # MAVSDK's MavlinkDirect plugin, for TIMESYNC (the round trip)
        self.round_trip = RoundTrip()
        self.url = ""

    # ---- connection ------------------------------------------------------------------------------

    async def connect(self, url: str, timeout_s: float) -> None:
        """Listen (or connect) on `url` and wait up to timeout_s for an autopilot; then start telemetry.
        Raises LinkError when the address cannot be opened or no autopilot is heard."""
        global _closing
        _closing = False
        _route_mavsdk_log(self._log)
        self.url = url
        mavsdk_url = url
        if url.startswith(("udpin://", "udpout://")):  # through the gate (flight/mavlink_gate.py)
            try:
                self.gate = MavlinkGate(
                    parse_udp_url(url),
                    self.system_id,
                    self.component_id,
                    self._signing_key,
                    self._log,
                    autopilot_endpoint=self.autopilot_endpoint,
                )
                self.gate.open()
            except (UrlError, GateError) as exc:
                raise LinkAddressError(str(exc)) from exc
            self.gate.start()
            mavsdk_url = self.gate.mavsdk_url
        elif self._signing_key is not None:
            raise LinkAddressError(f"{url}: MAVLink signing is done by the gate, which speaks UDP only")
        self._mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
        try:
            await self._mavsdk.add_any_connection(mavsdk_url)
        except MavsdkConnectionError as exc:
            raise LinkAddressError(f"cannot open MAVLink address {url}: {exc}") from exc
        if self.gate is not None:
            self.gate.mavsdk_opened()
        system = await self._mavsdk.first_autopilot(timeout_s=timeout_s)  # through the gate: the pinned one only
        if system is None:
            raise LinkError(
                f"no autopilot (system {self.system_id}, component {self.component_id}) heard on {url} "
                f"within {timeout_s:g} s{self._gate_note()}"
            )
        self._system = system
        self._action = ActionAsync(system)
        self._offboard = OffboardAsync(system)
        self.telemetry.connected = True
        self.telemetry.received_at_s = time.monotonic()
        self._start_telemetry(system)

    def _gate_note(self) -> str:
        if self.gate is None:
            return ""
        s = self.gate.stats
        parts = []
        if s.foreign_datagrams:
            parts.append(f"{s.foreign_datagrams} datagrams from {len(s.foreign_endpoints)} other endpoints ignored")
        if s.wrong_system:
            parts.append(f"{s.wrong_system} frames of other systems ignored")
        if s.unsigned or s.bad_signature:
            parts.append(f"{s.unsigned} unsigned and {s.bad_signature} badly signed frames refused")
        return f" ({'; '.join(parts)})" if parts else ""

    def _start_telemetry(self, system) -> None:
        tel = TelemetryAsync(system)
        self._telemetry_plugin = tel
        t = self.telemetry

        def position_velocity(pv) -> None:
            p, v = pv.position, pv.velocity
            t.position_ned = np.array([p.north_m, p.east_m, p.down_m], dtype=float)
            t.velocity_ned = np.array([v.north_m_s, v.east_m_s, v.down_m_s], dtype=float)
            t.position_at_s = time.monotonic()

        def attitude(q) -> None:
            now = time.monotonic()
            t.quaternion_wxyz = np.array([q.w, q.x, q.y, q.z], dtype=float)
            t.attitude_at_s = now
            if q.timestamp_us:
                t.attitude_px4_s = q.timestamp_us / 1e6
                self.clock.observe(q.timestamp_us / 1e6, now)

        def flight_mode(mode) -> None:
            if mode != t.flight_mode:
                self._log("flight_mode", mode=mode.name)
            t.flight_mode, t.flight_mode_at_s = mode, time.monotonic()

        def armed(value) -> None:
            if value != t.armed:
                self._log("armed" if value else "disarmed")
            t.armed = bool(value)

        def landed(state) -> None:
            if state != t.landed_state:
                self._log("landed_state", state=state.name)
            t.landed_state = state

        def health(h) -> None:
            t.health = h

        def status_text(s) -> None:
            self._log("statustext", severity=s.type.name, text=s.text)

        streams = [
            ("position_velocity_ned", tel.subscribe_position_velocity_ned(), position_velocity),
            ("attitude_quaternion", tel.subscribe_attitude_quaternion(), attitude),
            ("flight_mode", tel.subscribe_flight_mode(), flight_mode),
            ("armed", tel.subscribe_armed(), armed),
            ("landed_state", tel.subscribe_landed_state(), landed),
            ("health", tel.subscribe_health(), health),
            ("status_text", tel.subscribe_status_text(), status_text),
        ]
        for name, agen, handler in streams:
            self._tasks.append(asyncio.create_task(self._consume(name, agen, handler), name=f"telemetry:{name}"))
        self._tasks.append(asyncio.create_task(self._connection(system), name="telemetry:connection"))
        self._tasks.append(asyncio.create_task(self._round_trips(system), name="telemetry:timesync"))

    def clock_report(self) -> dict[str, float]:
        """The clocks, for the log's `clocks` metadata: the vehicle's boot clock against this computer's
        monotonic clock by two means (the stamps' least latency, VehicleClock; TIMESYNC's shortest round trip,
        RoundTrip), this computer's Unix time against its monotonic clock now, and PX4's own Unix time against
        its boot clock (SYSTEM_TIME; nan when it has none)."""
        now = time.monotonic()
        stamps = self.clock.now(now) - now
        return {
            "vehicle_boot_minus_monotonic_stamps_s": stamps,
            "vehicle_boot_minus_monotonic_timesync_s": self.round_trip.best_offset_s,
            "timesync_best_round_trip_s": self.round_trip.best_rtt_s if self.round_trip.replies else math.nan,
            "unix_minus_monotonic_s": time.time() - now,
            "px4_unix_minus_boot_s": self.telemetry.px4_unix_minus_boot_s,
        }

    async def _round_trips(self, system, period_s: float = 0.5) -> None:
        """Measure the link's round trip with TIMESYNC every period_s (RoundTrip), into telemetry.round_trip_s.
        The brake guard adds it to the vehicle's dead time: a state that arrives late and a command that
        arrives late are both time the vehicle flies on (policies.guard)."""
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
        from mavsdk.plugins.mavlink_direct import MavlinkMessage

        direct = MavlinkDirectAsync(system)
        self._direct = direct
        trips = self.round_trip

        async def listen() -> None:
            async for message in direct.subscribe_message("TIMESYNC"):
                now_ns = time.monotonic_ns()
                try:
                    fields = json.loads(message.fields_json)
                    tc1 = int(fields.get("tc1", 0))
                    if tc1 == 0:
                        continue  # a request (the autopilot syncing to us), not an answer
                    if trips.reply(int(fields["ts1"]), now_ns, tc1) is not None:
                        self.telemetry.round_trip_s = trips.estimate_s
                except (ValueError, KeyError, TypeError):
                    trips.ignored += 1

        async def system_time() -> None:
            """PX4's SYSTEM_TIME (1 Hz): its Unix time and its boot clock together, for the log's clocks."""
            async for message in direct.subscribe_message("SYSTEM_TIME"):
                try:
                    fields = json.loads(message.fields_json)
                    unix_us, boot_ms = int(fields["time_unix_usec"]), int(fields["time_boot_ms"])
                except (ValueError, KeyError, TypeError):
                    continue
                if unix_us > 1_000_000_000_000_000 and boot_ms >= 0:  # after 2001: a real time, not 0
                    self.telemetry.px4_unix_minus_boot_s = unix_us / 1e6 - boot_ms / 1e3

        listener = asyncio.create_task(listen(), name="telemetry:timesync-listen")
        self._tasks.append(asyncio.create_task(system_time(), name="telemetry:system-time"))
        try:
            while True:
                ts1 = time.monotonic_ns()
                trips.sent(ts1)
                request = MavlinkMessage("TIMESYNC", 0, 0, 1, 1, json.dumps({"tc1": 0, "ts1": ts1}))
                try:
                    await direct.send_message(request)
                except Exception as exc:  # no TIMESYNC: the guard flies without the link's round trip
                    self._log("telemetry_error", stream="timesync", error=repr(exc))
                    return
                await asyncio.sleep(period_s)
        except asyncio.CancelledError:
            raise
        finally:
            listener.cancel()

    async def _consume(self, name: str, agen, handler) -> None:
        try:
            async for value in agen:
                self.telemetry.received_at_s = time.monotonic()
                handler(value)
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # a stream that breaks is a stale stream: the watchdogs see it
            self._log("telemetry_error", stream=name, error=repr(exc))

    async def _connection(self, system) -> None:
        try:
            async for connected in system.is_connected_state():
                if connected != self.telemetry.connected:
                    self._log("connection", connected=bool(connected))
                self.telemetry.connected = bool(connected)
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            self._log("telemetry_error", stream="connection", error=repr(exc))

    # ---- setpoints -------------------------------------------------------------------------------

    def _send(self, method: str, setpoint) -> bool:
        with self._offboard_lock:
            plugin = self._offboard
            if plugin is None:
                return False
            try:
                getattr(plugin._plugin, method)(setpoint)  # native, non-blocking (see the module docstring)
            except (OffboardError, RuntimeError) as exc:
                self._log("setpoint_error", method=method, error=str(exc))
                return False
        self.setpoints_sent += 1
        return True

    def set_velocity_ned(self, velocity_ned: np.ndarray, yaw_rad: float) -> bool:
        """Command a velocity (NED, m/s) and a heading (rad). False when the stream has been cut."""
        v = [float(x) for x in velocity_ned]
        return self._send("set_velocity_ned", VelocityNedYaw(v[0], v[1], v[2], math.degrees(yaw_rad)))

    def set_position_ned(self, position_ned: np.ndarray, yaw_rad: float) -> bool:
        """Command a position (NED, m) and a heading (rad). False when the stream has been cut."""
        p = [float(x) for x in position_ned]
        return self._send("set_position_ned", PositionNedYaw(p[0], p[1], p[2], math.degrees(yaw_rad)))

    def cut_setpoint_stream(self, reason: str) -> bool:
        """Stop every setpoint from now on, MAVSDK's 20 Hz re-send included, without commanding a mode:
        PX4's offboard-loss failsafe takes over after COM_OF_LOSS_T. Thread-safe and idempotent; True
        the first time."""
        with self._offboard_lock:
            plugin, self._offboard = self._offboard, None
        if plugin is None:
            return False
        plugin.destroy()
        self.stream_cut = True
        self._log("setpoint_stream_cut", reason=reason)
        return True

    async def start_offboard(self) -> None:
        """Ask PX4 for OFFBOARD (a setpoint must already be set). Raises LinkError when refused."""
        plugin = self._offboard
        if plugin is None:
            raise LinkError("offboard: the setpoint stream was cut")
        try:
            await asyncio.wait_for(plugin.start(), ACTION_TIMEOUT_S)
        except (TimeoutError, OffboardError) as exc:
            raise LinkError(f"offboard refused: {exc or 'no answer'}") from exc

    # ---- actions ---------------------------------------------------------------------------------

    async def _action_call(self, name: str, *args) -> None:
        if self._action is None:
            raise LinkError(f"{name}: not connected")
        try:
            await asyncio.wait_for(getattr(self._action, name)(*args), ACTION_TIMEOUT_S)
        except TimeoutError as exc:
            raise LinkError(f"{name}: no answer from the vehicle within {ACTION_TIMEOUT_S:g} s") from exc
        except Exception as exc:  # ActionError and MAVSDK's other errors
            raise LinkError(f"{name} refused: {exc}") from exc

    async def arm(self) -> None:
        await self._action_call("arm")

    async def disarm(self) -> None:
        await self._action_call("disarm")

    async def hold(self) -> None:
        await self._action_call("hold")

    async def land(self) -> None:
        await self._action_call("land")

    # ---- shutdown --------------------------------------------------------------------------------

    async def close(self) -> None:
        """Stop the telemetry tasks and release MAVSDK (which stops every stream it sends)."""
        for task in self._tasks:
            task.cancel()
        if self._tasks:
            await asyncio.wait(self._tasks, timeout=1.0)
        self._tasks.clear()
        with self._offboard_lock:
            plugin, self._offboard = self._offboard, None
        if plugin is not None:
            plugin.destroy()
        direct, self._direct = self._direct, None
        if direct is not None:
            direct.destroy()
        global _closing
        _closing = True
        if self._mavsdk is not None:
            self._mavsdk.destroy()
            self._mavsdk = None
        if self.gate is not None:
            self.gate.close()


_log_sink: list[Callable[..., None]] = []
_closing = False  # a link is being closed (MAVSDK's channel going away is then expected)


def _route_mavsdk_log(log_event: Callable[..., None]) -> None:
    """MAVSDK's own log lines go to the flight log (debug lines are dropped) instead of stdout; warnings and
    errors also go to stderr. MAVSDK's log callback is process-wide: the latest link's sink is used."""
    first = not _log_sink
    _log_sink[:] = [log_event]
    if not first:
        return

    def on_log(level: LogLevel, message: str, file: str | None, line: int) -> bool:
        if level == LogLevel.DEBUG or (_closing and "Read failure" in message):
            return True  # (MAVSDK's serial reader on the gate's channel as MAVSDK is destroyed: not news)
        for sink in list(_log_sink):
            sink("mavsdk", level=level.name, message=message)
        if level >= LogLevel.WARN:
            print(f"mavsdk {level.name.lower()}: {message}", file=sys.stderr, flush=True)
        return True  # handled: MAVSDK prints nothing itself

    log_subscribe(on_log)
