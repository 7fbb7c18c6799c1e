"""``AutopilotPort`` on real PX4 through MAVSDK: what the daemon's flight task talks to.

A thin adapter over :class:`~swarmd.flight.link.Px4Link` (see :mod:`swarmd.daemon.ports`):

* ``connect``: MAVSDK connection, first autopilot, telemetry, then the safety parameters
  (written first if ``flight.set_params``); again after a task restart, the same connection;
* ``preflight_problems``: every reason from :mod:`swarmd.flight.readiness` (parameters, local
  position, home, pre-arm, landed state, battery), never global position;
* ``send_setpoint``: ``set_position_velocity_acceleration_ned`` with NaN position (velocity +
  acceleration feed-forward, see :mod:`swarmd.flight.offboard`); a wall-clock
  :class:`~swarmd.flight.offboard.Deadman` releases MAVSDK's offboard plugin if the calls stop
  (stalled loop), so MAVSDK's own 20 Hz re-sending cannot hide the stall from PX4; while a
  command waits for its ACK (arm, OFFBOARD, land) the loop keeps the deadman quiet;
* ``send_odometry``: the VIO as external-vision ODOMETRY (:mod:`swarmd.flight.odometry`), at
  most ``odometry_rate_hz``, never a sample twice, never a LOST one;
* ``land``: AUTO.LAND, and the offboard plugin is released so nothing re-sends setpoints.

Every failure is an :class:`~swarmd.daemon.ports.AutopilotError` carrying PX4's/MAVSDK's reason.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Awaitable
from typing import TypeVar

import numpy as np
import structlog

from swarmd.control.config import SafetyConfig
from swarmd.daemon.ports import AutopilotError, AutopilotStatus
from swarmd.flight.config import FlightConfig
from swarmd.flight.errors import CommandDeniedError, FlightError, NotReadyError
from swarmd.flight.link import LandedState, Px4Link
from swarmd.flight.odometry import to_mavsdk, vio_to_odometry
from swarmd.flight.offboard import Deadman, OffboardCommand, mavsdk_setpoint
from swarmd.flight.readiness import check_params, check_state, ensure_params, read_params
from swarmd.runtime.clock import Clock
from swarmd.runtime.datums import Setpoint, VioSample, VioStatus

log = structlog.get_logger(__name__)
T = TypeVar("T")


class MavsdkAutopilot:
    """PX4 behind MAVSDK, shaped as the daemon's ``AutopilotPort``."""

    def __init__(self, flight: FlightConfig, safety: SafetyConfig, url: str, clock: Clock) -> None:
        self.cfg = flight
        self.safety = safety
        self.clock = clock
        self.link = Px4Link(flight, url, clock)
        self._deadman: Deadman | None = None  # a fresh thread per connect (threads run once)
        self._last_sp: Setpoint | None = None
        self._last_odom_t = -math.inf
        self._last_odom_sample: VioSample | None = None
        self.setpoints_sent = 0
        self.odometry_sent = 0

    async def connect(self) -> None:
        try:
            await self.link.connect()
            await ensure_params(self.link, self.cfg.model_copy(update={"check_params": False}))
        except FlightError as exc:
            raise AutopilotError(str(exc)) from exc
        if self.cfg.deadman_s is not None and self._deadman is None:
            self._deadman = Deadman(self.cfg.deadman_s, self._deadman_trip)
            self._deadman.start()

    async def close(self) -> None:
        if self._deadman is not None:
            self._deadman.stop()
            self._deadman = None
        await self.link.close()

    async def preflight_problems(self) -> list[str]:
        try:
            values = await read_params(self.link, self.cfg)
        except FlightError as exc:
            return [str(exc)]
        problems = check_params(values, self.cfg) if self.cfg.check_params else []
        return problems + check_state(self.link.telemetry, self.clock.now(), self.cfg)

    async def arm(self) -> None:
        await self._do(self._loop_alive_during(self.link.arm()), "arm")

    async def start_offboard(self) -> None:
        for attempt in range(3):
            try:
                await self._loop_alive_during(
                    self.link.call(lambda: self.link.offboard.start(), "offboard start")
                )
                return
            except CommandDeniedError as exc:
                # MAVSDK forgets its setpoint when a non-OFFBOARD heartbeat lands between our
                # calls (offboard_impl.cpp process_heartbeat) and only a set_*() call sets one
                # again: retry that case, with the last setpoint sent once more
                if exc.result != "NO_SETPOINT_SET" or attempt == 2 or self._last_sp is None:
                    raise AutopilotError(f"PX4 refused OFFBOARD: {exc}") from exc
            except FlightError as exc:
                raise AutopilotError(str(exc)) from exc
            await self.send_setpoint(self._last_sp)

    async def send_setpoint(self, sp: Setpoint) -> None:
        vel = np.asarray(sp.vel_ned, dtype=np.float64)
        acc = np.asarray(sp.acc_ned, dtype=np.float64)
        if not (np.isfinite(vel).all() and np.isfinite(acc).all() and math.isfinite(sp.yaw_rad)):
            raise AutopilotError(f"setpoint from {sp.source} is not finite; not sent")
        pos, v, a = mavsdk_setpoint(OffboardCommand(vel, acc, sp.yaw_rad))
        await self._do(
            self.link.call(
                lambda: self.link.offboard.set_position_velocity_acceleration_ned(pos, v, a),
                "offboard setpoint",
                timeout_s=max(4.0 / self.cfg.setpoint_rate_hz, 0.2),
            ),
            "setpoint",
        )
        self.setpoints_sent += 1
        self._last_sp = sp
        if self._deadman is not None:
            self._deadman.beat()

    async def send_odometry(self, vio: VioSample) -> None:
        now = self.clock.now()
        if (
            vio is self._last_odom_sample
            or now - self._last_odom_t < 0.9 / self.cfg.odometry_rate_hz
        ):
            return
        if vio.status is VioStatus.LOST or now - vio.t > self.safety.vio_timeout_s:
            return
        self._last_odom_sample, self._last_odom_t = vio, now
        msg = to_mavsdk(vio_to_odometry(vio, self.cfg))
        await self._do(
            self.link.call(lambda: self.link.mocap.set_odometry(msg), "odometry", timeout_s=0.2),
            "odometry",
        )
        self.odometry_sent += 1

    async def land(self) -> None:
        if self._deadman is not None:
            self._deadman.disarm()
        try:
            await self._do(self._loop_alive_during(self.link.land()), "land")
        finally:
            self.link.release_offboard()

    def status(self) -> AutopilotStatus:
        tel = self.link.telemetry
        link = self.link.status
        if tel is None:
            return AutopilotStatus(
                connected=False, armed=False, in_air=False, landed=True, offboard=False
            )
        return AutopilotStatus(
            connected=link.connected,
            armed=tel.armed,
            in_air=tel.landed_state
            in (LandedState.IN_AIR, LandedState.TAKING_OFF, LandedState.LANDING),
            landed=tel.landed_state is LandedState.ON_GROUND,
            offboard=tel.flight_mode == "OFFBOARD",
            battery_v=tel.battery_v,
            battery_pct=tel.battery_pct,
            mode=tel.flight_mode.lower(),
        )

    async def _do(self, aw: Awaitable[object], what: str) -> None:
        try:
            await aw
        except NotReadyError as exc:
            raise AutopilotError(str(exc)) from exc
        except FlightError as exc:
            raise AutopilotError(f"{what}: {exc}") from exc

    async def _loop_alive_during(self, aw: Awaitable[T]) -> T:
        """Await a PX4 command (which may wait seconds for its ACK) while the event loop tells
        the deadman it is alive: a command in flight is no stalled loop, and the deadman must not
        release the offboard plugin under it. A stalled loop stops these beats too."""
        deadman = self._deadman
        if deadman is None:
            return await aw

        async def keep_alive() -> None:
            while True:
                deadman.keep_alive()
                await self.clock.sleep(deadman.timeout_s / 4)

        beats = asyncio.create_task(keep_alive())
        try:
            return await aw
        finally:
            beats.cancel()

    def _deadman_trip(self) -> None:
        self.link.release_offboard()  # thread-safe; PX4's offboard-loss failsafe takes over
        log.critical("autopilot deadman: setpoints stopped, MAVSDK re-sending stopped")
