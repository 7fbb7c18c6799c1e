"""The servo task: runs the pointing controller at a fixed rate on the servo, publishes the encoder.

Every tick (``VisionConfig.servo_rate_hz``) the task reads the encoder (position, moving flag and,
when the servo raises its alert flag, the hardware error status), publishes a
:class:`~swarmd.runtime.datums.ServoReading` stamped at the middle of the request/response exchange,
asks the :class:`~swarmd.servo.pointing.PointingController` for the next goal and writes it.

Health (:class:`ServoHealth`) is a typed state, published on its own topic whenever it changes:

* ``STARTING`` until the servo answered a ping and took its velocity limit and torque;
* ``OK``; ``DEGRADED`` after a failed exchange (timeouts/CRC errors are retried by the bus first);
* ``UNRESPONSIVE`` once no good reading arrived for ``servo_unresponsive_s``; the task keeps
  polling and re-initialises the servo (torque may have dropped with its power) when it answers;
* ``HARDWARE_FAULT`` when the servo reports a hardware error (it has cut its torque): goals are no
  longer written; :meth:`ServoTask.recover` reboots it and re-initialises. The fault is not
  cleared automatically -- a servo that overheated or stalled should not restart on its own.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import structlog

from swarmd.runtime.clock import Clock, ticks
from swarmd.runtime.datums import ServoReading
from swarmd.runtime.state import Topic
from swarmd.servo.driver import ServoState
from swarmd.servo.errors import ServoError, ServoHardwareError
from swarmd.servo.pointing import PointingCommand, PointingController, PointingInput

log = structlog.get_logger(__name__)


class ServoHealth(enum.Enum):
    STARTING = "starting"
    OK = "ok"
    DEGRADED = "degraded"
    UNRESPONSIVE = "unresponsive"
    HARDWARE_FAULT = "hardware_fault"


_RECOVERING = (ServoHealth.DEGRADED, ServoHealth.STARTING, ServoHealth.UNRESPONSIVE)


@dataclass(frozen=True, slots=True)
class ServoStatus:
    """Health of the servo at ``t`` (a stamped datum for a :class:`Topic`)."""

    t: float
    source: str
    health: ServoHealth
    hardware_error: int = 0
    detail: str = ""
    failures: int = 0  # failed exchanges since the task started


class ServoDevice(Protocol):
    """What the task needs from a servo (:class:`~swarmd.servo.driver.DynamixelServo`)."""

    async def ping(self) -> int: ...

    async def set_torque(self, on: bool) -> None: ...

    async def set_rate_limit(self, rate_rad_s: float) -> None: ...

    async def set_goal_rad(self, angle_rad: float) -> None: ...

    async def read_state(self) -> ServoState: ...

    async def reboot(self) -> None: ...


PointingSource = Callable[[float], PointingInput | None]


class ServoTask:
    """Fixed-rate pointing loop over one servo (see the module docstring)."""

    def __init__(
        self,
        device: ServoDevice,
        controller: PointingController,
        source: PointingSource,
        clock: Clock,
        *,
        readings: Topic[ServoReading],
        status: Topic[ServoStatus] | None = None,
        rate_hz: float = 50.0,
        unresponsive_s: float = 0.5,
        name: str = "servo",
    ) -> None:
        if rate_hz <= 0 or unresponsive_s <= 0:
            raise ValueError("servo task needs rate_hz > 0 and unresponsive_s > 0")
        self.device = device
        self.controller = controller
        self.source = source
        self.clock = clock
        self.readings = readings
        self.status_topic = status
        self.period_s = 1.0 / rate_hz
        self.unresponsive_s = unresponsive_s
        self.name = name
        self.health = ServoHealth.STARTING
        self.hardware_error = 0
        self.failures = 0
        self.source_errors = 0
        self.last_command: PointingCommand | None = None
        self._last_ok_t = -math.inf
        self._started_t = clock.now()
        self._initialised = False

    async def run(self) -> None:
        """Run until cancelled."""
        async for tick in ticks(self.clock, self.period_s):
            await self.step(tick)

    async def step(self, tick: float) -> None:
        """One loop iteration at scheduled time ``tick`` (public for tests and the simulator)."""
        if not self._initialised and self.health is not ServoHealth.HARDWARE_FAULT:
            await self._initialise()  # a failure is counted; the read below tells why
        state = await self._read()
        if state is None:
            return
        if state.hardware_error:
            self._fault(state.hardware_error, f"hardware error: {state.hardware_error_text}")
            return
        if not self._initialised or self.health is ServoHealth.HARDWARE_FAULT:
            return
        try:
            inp = self.source(tick)
        except ValueError as exc:  # bad upstream data: hold the last goal, say so
            self.source_errors += 1
            log.error("servo_source_rejected", task=self.name, error=str(exc))
            inp = None
        cmd = self.controller.update(tick, inp, state.angle_rad)
        self.last_command = cmd
        try:
            await self.device.set_goal_rad(cmd.goal_rad)
        except ServoHardwareError as exc:
            self._fault(exc.hardware_error, str(exc))
        except ServoError as exc:
            self._failed(exc)

    async def recover(self) -> bool:
        """Reboot the servo after a hardware fault and re-initialise it; True on success."""
        try:
            await self.device.reboot()
        except ServoError as exc:
            self._failed(exc)
            return False
        self.hardware_error = 0
        self._initialised = False
        self._set(ServoHealth.STARTING, "rebooted")
        return await self._initialise()

    async def _initialise(self) -> bool:
        try:
            model = await self.device.ping()
            await self.device.set_rate_limit(self.controller.max_rate_rad_s)
            await self.device.set_torque(True)
        except ServoHardwareError as exc:
            self._fault(exc.hardware_error, str(exc))
            return False
        except ServoError as exc:
            self._failed(exc)
            return False
        self._initialised = True
        self.controller.reset()
        log.info("servo_ready", task=self.name, model=model)
        return True

    async def _read(self) -> ServoState | None:
        t0 = self.clock.now()
        try:
            state = await self.device.read_state()
        except ServoError as exc:
            self._failed(exc)
            return None
        t1 = self.clock.now()
        self._last_ok_t = t1
        reading = ServoReading(
            t=0.5 * (t0 + t1) if state.sampled_t is None else state.sampled_t,
            source=self.name,
            angle_rad=state.angle_rad,
            moving=state.moving,
            hardware_error=state.hardware_error,
        )
        self.readings.publish(reading, t1)
        if self._initialised and not state.hardware_error and self.health in _RECOVERING:
            self._set(ServoHealth.OK)
        return state

    def _failed(self, exc: ServoError) -> None:
        self.failures += 1
        if self.health is ServoHealth.OK:
            self._set(ServoHealth.DEGRADED, str(exc))
        self._check_unresponsive(str(exc))

    def _check_unresponsive(self, detail: str = "no answer") -> None:
        since = max(self._last_ok_t, self._started_t)
        if self.health not in (ServoHealth.UNRESPONSIVE, ServoHealth.HARDWARE_FAULT) and (
            self.clock.now() - since >= self.unresponsive_s
        ):
            self._initialised = False  # when it answers again, torque and limits are re-sent
            self._set(ServoHealth.UNRESPONSIVE, detail)

    def _fault(self, bits: int, detail: str) -> None:
        self.hardware_error = bits
        if self.health is not ServoHealth.HARDWARE_FAULT:
            self._set(ServoHealth.HARDWARE_FAULT, detail)

    def _set(self, health: ServoHealth, detail: str = "") -> None:
        if health is self.health and health is not ServoHealth.STARTING:
            return
        previous, self.health = self.health, health
        level = (
            log.warning
            if health in (ServoHealth.UNRESPONSIVE, ServoHealth.HARDWARE_FAULT)
            else log.info
        )
        level(
            "servo_health",
            task=self.name,
            health=health.value,
            previous=previous.value,
            detail=detail,
        )
        if self.status_topic is not None:
            now = self.clock.now()
            self.status_topic.publish(
                ServoStatus(now, self.name, health, self.hardware_error, detail, self.failures), now
            )
