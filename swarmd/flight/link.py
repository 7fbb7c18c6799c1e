"""The PX4 link: one MAVSDK (4.x native binding) instance, its plugins, telemetry and supervision.

:class:`Px4Link` owns the ``mavsdk.asyncio.Mavsdk`` instance of the daemon and the plugins on the
first autopilot it finds. Every await on MAVSDK goes through :meth:`Px4Link.call`, which puts a
deadline on it (on the injected clock) and maps MAVSDK's per-plugin errors onto
:mod:`swarmd.flight.errors`. A watcher task tracks the telemetry age and MAVSDK's connection
state; when the link stays lost it re-adds the connection with capped exponential backoff (MAVSDK
also re-discovers a system on its own once heartbeats come back). MAVSDK's own log is routed into
structlog (logger ``mavsdk``).

Telemetry arrives on MAVSDK's callback thread and is handed to the loop; :attr:`Px4Link.telemetry`
is an immutable :class:`VehicleTelemetry` snapshot in local NED (PX4's EKF frame).
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import math
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass, replace
from typing import Any, Protocol, TypeVar

import numpy as np
import structlog
from mavsdk import LogLevel, log_subscribe
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, System
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.mocap import MocapAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

from swarmd.flight.config import FlightConfig
from swarmd.flight.errors import FlightError, LinkLostError, LinkTimeoutError, from_mavsdk
from swarmd.runtime.clock import Clock, ticks, wait_for
from swarmd.runtime.datums import Vec3

log = structlog.get_logger(__name__)
mavsdk_log = structlog.get_logger("mavsdk")

T = TypeVar("T")


class LandedState(enum.Enum):
    """PX4's land detector state (EXTENDED_SYS_STATE.landed_state)."""

    UNKNOWN = "unknown"
    ON_GROUND = "on_ground"
    IN_AIR = "in_air"
    TAKING_OFF = "taking_off"
    LANDING = "landing"


@dataclass(frozen=True, slots=True)
class VehicleHealth:
    """PX4's health flags as MAVSDK reads them (SYS_STATUS, LOCAL_POSITION_NED, HOME_POSITION)."""

    local_position_ok: bool = False
    home_position_ok: bool = False
    armable: bool = False
    sensors_ok: bool = False


@dataclass(frozen=True, slots=True)
class VehicleTelemetry:
    """Latest autopilot state: positions in PX4's local NED frame, attitude of body FRD in NED."""

    t: float  # daemon-clock arrival of the most recent telemetry message
    source: str
    pos_ned: Vec3
    vel_ned: Vec3
    roll_rad: float = math.nan
    pitch_rad: float = math.nan
    yaw_rad: float = math.nan
    armed: bool = False
    landed_state: LandedState = LandedState.UNKNOWN
    flight_mode: str = "UNKNOWN"
    battery_pct: float = math.nan
    battery_v: float = math.nan
    health: VehicleHealth = VehicleHealth()
    home_ned: Vec3 | None = None
    pos_t: float = -math.inf  # arrival time of the last LOCAL_POSITION_NED
    last_status_text: str = ""


@dataclass(frozen=True, slots=True)
class LinkStatus:
    """How the link is doing, for status displays and the health task."""

    connected: bool
    telemetry_age_s: float
    reconnects: int
    system_id: int | None


class TelemetrySource(Protocol):
    """What other layers (e.g. swarmd.vio's PX4 backend) need from the link."""

    @property
    def telemetry(self) -> VehicleTelemetry | None: ...

    async def wait_telemetry(self) -> VehicleTelemetry: ...


_LEVELS = {
    LogLevel.DEBUG: "debug",
    LogLevel.INFO: "info",
    LogLevel.WARN: "warning",
    LogLevel.ERROR: "error",
}
_log_routed = False


def route_mavsdk_log(min_level: LogLevel = LogLevel.INFO) -> None:
    """Send MAVSDK's core log to structlog (process-wide; MAVSDK has one log sink)."""
    global _log_routed
    if _log_routed:
        return

    def sink(level: LogLevel, message: str, file: str | None, line: int) -> bool:
        if level >= min_level:
            getattr(mavsdk_log, _LEVELS.get(level, "info"))(message, src=f"{file}:{line}")
        return True  # suppress MAVSDK's own console print

    log_subscribe(sink)
    _log_routed = True


async def with_deadline(clock: Clock, aw: Awaitable[T], timeout_s: float, operation: str) -> T:
    """Await ``aw`` but give up after ``timeout_s`` of ``clock`` time with :class:`LinkTimeoutError`."""
    try:
        return await wait_for(clock, aw, timeout_s)
    except TimeoutError:
        raise LinkTimeoutError(
            f"{operation}: no answer within {timeout_s:.2f} s", operation=operation
        ) from None


class Px4Link:
    """The daemon's single MAVSDK connection to its PX4 autopilot."""

    def __init__(self, cfg: FlightConfig, url: str, clock: Clock, *, name: str = "px4") -> None:
        self.cfg = cfg
        self.url = url
        self.clock = clock
        self.name = name
        self._mavsdk: Mavsdk | None = None
        self._conn: Any = None
        self._system: System | None = None
        self._telemetry_plugin: TelemetryAsync | None = None
        self._action: ActionAsync | None = None
        self._param: ParamAsync | None = None
        self._mocap: MocapAsync | None = None
        self._offboard: OffboardAsync | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._tel: VehicleTelemetry | None = None
        self._tel_event = asyncio.Event()
        self._connected = False
        self._connected_at = -math.inf
        self._reconnects = 0
        self._system_id: int | None = None

    # ------------------------------------------------------------------ lifecycle

    async def connect(self) -> None:
        """Open the connection, wait for the autopilot (``connect_timeout_s``), start telemetry.

        Once connected, a further call does nothing (the link re-adds a lost connection by
        itself). MAVSDK accepts the same port twice, and two readers of one serial device split
        its byte stream, so an attempt never leaves its connection to the next: a failed one
        removes it, a cancelled one (a caller's deadline, a stop) leaves it for the next attempt
        to remove first -- no MAVSDK call is awaited under a cancellation.
        """
        if self._system is not None:
            return
        route_mavsdk_log()
        if self._mavsdk is None:
            config = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
            self._mavsdk = Mavsdk(config)
        await self._remove_connection()  # a cancelled attempt's
        await self._add_connection()
        try:
            system = await with_deadline(
                self.clock,
                self._mavsdk.first_autopilot(timeout_s=self.cfg.connect_timeout_s),
                self.cfg.connect_timeout_s + 1.0,
                "first_autopilot",
            )
            if system is None:
                raise LinkLostError(
                    f"no autopilot on {self.url} within {self.cfg.connect_timeout_s:.1f} s",
                    operation="connect",
                )
            system_id = await system.get_system_id()
        except asyncio.CancelledError:
            raise
        except BaseException:
            await self._remove_connection()
            raise
        self._system, self._system_id = system, system_id
        self._telemetry_plugin = TelemetryAsync(system)
        self._action = ActionAsync(system)
        self._param = ParamAsync(system)
        self._mocap = MocapAsync(system)
        self._connected = True
        self._connected_at = self.clock.now()
        log.info("px4 link connected", url=self.url, system_id=self._system_id)
        self._start_telemetry()
        self._tasks.append(asyncio.create_task(self._watch(), name=f"{self.name}-watch"))

    async def _add_connection(self) -> None:
        assert self._mavsdk is not None
        try:
            self._conn = await with_deadline(
                self.clock,
                self._mavsdk.add_any_connection(self.url),
                self.cfg.command_timeout_s,
                "add_connection",
            )
        except LinkTimeoutError:
            raise
        except Exception as exc:
            raise LinkLostError(f"cannot open {self.url}: {exc}", operation="connect") from exc

    async def _remove_connection(self) -> None:
        conn, self._conn = self._conn, None
        if self._mavsdk is None or conn is None:
            return
        with contextlib.suppress(Exception):
            await with_deadline(
                self.clock,
                self._mavsdk.remove_connection(conn),
                self.cfg.command_timeout_s,
                "remove_connection",
            )

    async def close(self) -> None:
        """Stop the watcher and telemetry, release the plugins and MAVSDK itself."""
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        self._tasks.clear()
        self.release_offboard()
        for plugin in (self._telemetry_plugin, self._action, self._param, self._mocap):
            if plugin is not None:
                plugin.destroy()
        self._telemetry_plugin = self._action = self._param = self._mocap = None
        self._system = None
        if self._mavsdk is not None:
            self._mavsdk.destroy()
            self._mavsdk = None
        self._connected = False

    async def __aenter__(self) -> Px4Link:
        await self.connect()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # ------------------------------------------------------------------ calls

    async def call(
        self, make: Callable[[], Awaitable[T]], operation: str, timeout_s: float | None = None
    ) -> T:
        """Run one MAVSDK request with a deadline; MAVSDK errors become :class:`FlightError`."""
        if self._system is None:
            raise LinkLostError(f"{operation}: not connected", operation=operation)
        try:
            return await with_deadline(
                self.clock, make(), timeout_s or self.cfg.command_timeout_s, operation
            )
        except FlightError:
            raise
        except Exception as exc:
            raise from_mavsdk(exc, operation) from exc

    @property
    def telemetry_plugin(self) -> TelemetryAsync | None:
        """MAVSDK's telemetry plugin once connected (the ``px4`` VIO backend reads it)."""
        return self._telemetry_plugin

    @property
    def action(self) -> ActionAsync:
        return self._require(self._action, "action")

    @property
    def param(self) -> ParamAsync:
        return self._require(self._param, "param")

    @property
    def mocap(self) -> MocapAsync:
        return self._require(self._mocap, "mocap")

    @property
    def offboard(self) -> OffboardAsync:
        """The offboard plugin, created on first use (again after :meth:`release_offboard`)."""
        if self._offboard is None:
            self._offboard = OffboardAsync(self._require(self._system, "offboard"))
        return self._offboard

    def release_offboard(self) -> None:
        """Destroy the offboard plugin: MAVSDK stops re-sending the last setpoint at once.

        No mode change is commanded, so if PX4 is still in OFFBOARD its own offboard-loss
        failsafe (COM_OF_LOSS_T, then COM_OBL_RC_ACT) takes over. Safe from any thread.
        """
        plugin, self._offboard = self._offboard, None
        if plugin is not None:
            plugin.destroy()

    def _require(self, plugin: T | None, what: str) -> T:
        if plugin is None:
            raise LinkLostError(f"{what}: not connected", operation=what)
        return plugin

    # ------------------------------------------------------------------ commands

    async def arm(self) -> None:
        await self.call(lambda: self.action.arm(), "arm")

    async def disarm(self) -> None:
        await self.call(lambda: self.action.disarm(), "disarm")

    async def takeoff(self, altitude_m: float) -> None:
        """Take off to ``altitude_m`` above home (PX4 AUTO.TAKEOFF with MIS_TAKEOFF_ALT)."""
        await self.call(
            lambda: self.action.set_takeoff_altitude(altitude_m), "set_takeoff_altitude"
        )
        await self.call(lambda: self.action.takeoff(), "takeoff")

    async def land(self) -> None:
        await self.call(lambda: self.action.land(), "land")

    async def hold(self) -> None:
        """Switch to PX4 Hold (AUTO.LOITER)."""
        await self.call(lambda: self.action.hold(), "hold")

    async def get_param(self, name: str, is_int: bool) -> float:
        if is_int:
            return float(await self.call(lambda: self.param.get_param_int(name), f"get {name}"))
        return float(await self.call(lambda: self.param.get_param_float(name), f"get {name}"))

    async def set_param(self, name: str, value: float, is_int: bool) -> None:
        if is_int:
            await self.call(lambda: self.param.set_param_int(name, int(value)), f"set {name}")
        else:
            await self.call(lambda: self.param.set_param_float(name, float(value)), f"set {name}")

    # ------------------------------------------------------------------ telemetry

    @property
    def telemetry(self) -> VehicleTelemetry | None:
        return self._tel

    async def wait_telemetry(self) -> VehicleTelemetry:
        """The next telemetry update."""
        self._tel_event.clear()
        await self._tel_event.wait()
        assert self._tel is not None
        return self._tel

    async def wait_for(
        self, predicate: Callable[[VehicleTelemetry], bool], timeout_s: float, operation: str
    ) -> VehicleTelemetry:
        """Wait until telemetry satisfies ``predicate`` (``LinkTimeoutError`` after ``timeout_s``)."""

        async def until() -> VehicleTelemetry:
            while True:
                tel = self._tel
                if tel is not None and predicate(tel):
                    return tel
                await self.wait_telemetry()

        return await with_deadline(self.clock, until(), timeout_s, operation)

    @property
    def status(self) -> LinkStatus:
        last = self._connected_at if self._tel is None else self._tel.t
        age = self.clock.now() - last
        return LinkStatus(self._connected, age, self._reconnects, self._system_id)

    def _update(self, **fields: Any) -> None:
        now = self.clock.now()
        base = self._tel or VehicleTelemetry(
            t=now, source=self.name, pos_ned=np.full(3, np.nan), vel_ned=np.full(3, np.nan)
        )
        self._tel = replace(base, t=now, **fields)
        self._tel_event.set()

    def _start_telemetry(self) -> None:
        tp = self._telemetry_plugin
        assert tp is not None

        def pv(d: Any) -> None:
            self._update(
                pos_ned=np.array([d.position.north_m, d.position.east_m, d.position.down_m]),
                vel_ned=np.array([d.velocity.north_m_s, d.velocity.east_m_s, d.velocity.down_m_s]),
                pos_t=self.clock.now(),
            )

        def att(d: Any) -> None:
            self._update(
                roll_rad=math.radians(d.roll_deg),
                pitch_rad=math.radians(d.pitch_deg),
                yaw_rad=math.radians(d.yaw_deg),
            )

        def health(d: Any) -> None:
            self._update(
                health=VehicleHealth(
                    local_position_ok=bool(d.is_local_position_ok),
                    home_position_ok=bool(d.is_home_position_ok),
                    armable=bool(d.is_armable),
                    sensors_ok=bool(
                        d.is_gyrometer_calibration_ok
                        and d.is_accelerometer_calibration_ok
                        and d.is_magnetometer_calibration_ok
                    ),
                )
            )

        def battery(d: Any) -> None:
            self._update(battery_pct=float(d.remaining_percent), battery_v=float(d.voltage_v))

        def home(d: Any) -> None:
            h = np.array([d.local_north_m, d.local_east_m, d.local_down_m])
            self._update(home_ned=h if np.isfinite(h).all() else None)

        def text(d: Any) -> None:
            log.info("px4 says", text=d.text, severity=d.type.name)
            self._update(last_status_text=str(d.text))

        streams: list[tuple[Callable[[], AsyncIterator[Any]], Callable[[Any], None]]] = [
            (tp.subscribe_position_velocity_ned, pv),
            (tp.subscribe_attitude_euler, att),
            (tp.subscribe_armed, lambda d: self._update(armed=bool(d))),
            (tp.subscribe_landed_state, lambda d: self._update(landed_state=_landed(d.name))),
            (tp.subscribe_flight_mode, lambda d: self._update(flight_mode=str(d.name))),
            (tp.subscribe_health, health),
            (tp.subscribe_battery, battery),
            (tp.subscribe_home, home),
            (tp.subscribe_status_text, text),
        ]
        for subscribe, handler in streams:
            self._tasks.append(asyncio.create_task(_pump(subscribe, handler)))

    # ------------------------------------------------------------------ supervision

    async def _watch(self) -> None:
        """Mark the link lost on telemetry silence; re-add the connection with capped backoff."""
        backoff = self.cfg.reconnect_backoff_min_s
        lost_since: float | None = None
        next_retry = math.inf
        async for now in ticks(self.clock, 0.25):
            assert self._system is not None
            age = self.status.telemetry_age_s
            connected = age <= self.cfg.heartbeat_timeout_s and await self._system.is_connected()
            if connected:
                if not self._connected:
                    log.warning(
                        "px4 link re-established", url=self.url, reconnects=self._reconnects
                    )
                self._connected = True
                lost_since = None
                backoff = self.cfg.reconnect_backoff_min_s
                continue
            if self._connected:
                log.error("px4 link lost", url=self.url, telemetry_age_s=round(age, 2))
                self._connected = False
            if lost_since is None:
                lost_since = now
                next_retry = now + backoff
            if now >= next_retry:
                await self._reconnect()
                backoff = min(backoff * 2.0, self.cfg.reconnect_backoff_max_s)
                next_retry = now + backoff

    async def _reconnect(self) -> None:
        assert self._mavsdk is not None
        self._reconnects += 1
        log.warning("px4 link: re-adding connection", url=self.url, attempt=self._reconnects)
        await self._remove_connection()
        try:
            await self._add_connection()
        except FlightError as exc:
            log.error("px4 link: reconnect failed", error=str(exc))


def _landed(name: str) -> LandedState:
    try:
        return LandedState[name]
    except KeyError:
        return LandedState.UNKNOWN


async def _pump(
    subscribe: Callable[[], AsyncIterator[Any]], handler: Callable[[Any], None]
) -> None:
    async for item in subscribe():
        try:
            handler(item)
        except Exception:
            log.exception("telemetry handler failed")
