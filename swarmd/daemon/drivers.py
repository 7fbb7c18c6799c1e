"""The flight and SITL drivers of ``swarmd run``, chosen by the config, as ``DronePorts``.

========== ============================================== =======================================
port       flight                                         SITL (``vio.backend = "sitl"``)
========== ============================================== =======================================
autopilot  MAVSDK on ``drones[i].mavlink_url``             same (PX4 SITL or the PX4-like vehicle)
vio        T265 (pyrealsense2) or PX4 odometry (MAVSDK)   the sensor service's emulated T265
ranging    LinkTrack Node_Frame2/3 on ``uwb.port``        the sensor service's ranges
radio      LinkTrack data channel, or UDP                 UDP on loopback
servo      Dynamixel on ``vision.servo_port``             the sensor service's servo
camera     OpenCV capture (``drones[i].camera.device``)   the sensor service's marker corners
command    UDP multicast on ``comms.command_port``        (the UDP radio carries the operator)
========== ============================================== =======================================

Everything opened here is closed by :meth:`OpenedPorts.close`, in reverse order.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass, field
from typing import TypeVar

import structlog

from swarmd.comms.command_channel import daemon_needs_command_channel, open_command_transport
from swarmd.comms.factory import open_transport
from swarmd.comms.transport import Transport
from swarmd.comms.uwb import UwbTransport
from swarmd.config import SwarmConfig
from swarmd.daemon.build import DronePorts
from swarmd.flight.autopilot import MavsdkAutopilot
from swarmd.runtime.clock import Clock
from swarmd.runtime.datums import VioSample
from swarmd.runtime.supervisor import TaskContext, TaskSpec
from swarmd.servo.driver import DynamixelServo, ServoState, open_servo
from swarmd.servo.errors import ServoError, ServoLinkError
from swarmd.vision.task import Frame, OpenCvFrameSource

log = structlog.get_logger(__name__)
_R = TypeVar("_R")


class PortOpenError(Exception):
    """A port the daemon cannot run without (the swarm link, the command channel) did not open."""


@dataclass
class OpenedPorts:
    """The ports, the driver tasks they need (e.g. the LinkTrack read loop), and their closers."""

    ports: DronePorts
    tasks: list[TaskSpec] = field(default_factory=list)
    closers: list[Callable[[], Awaitable[None]]] = field(default_factory=list)

    async def close(self) -> None:
        for close in reversed(self.closers):
            with contextlib.suppress(Exception):
                await close()


class Px4OdometryVio:
    """The ``px4`` VIO backend: PX4's own odometry, once MAVSDK is connected."""

    def __init__(self, cfg: SwarmConfig, autopilot: MavsdkAutopilot, clock: Clock) -> None:
        self.cfg, self.autopilot, self.clock = cfg, autopilot, clock

    async def samples(self) -> AsyncIterator[VioSample]:
        from swarmd.vio import build_vio_source

        while (plugin := self.autopilot.link.telemetry_plugin) is None:
            await self.clock.sleep(0.1)
        source = build_vio_source(self.cfg.vio, self.clock, telemetry=plugin)
        async for sample in source.samples():
            yield sample


class LazyServo:
    """The Dynamixel servo, opened on first use and re-opened after the port went away.

    A drone whose servo adapter is unplugged still starts its daemon: the servo task reports
    the servo unresponsive (each failed open is a :class:`ServoLinkError`, retried at most every
    ``retry_s``) and the camera simply stays where it is.
    """

    def __init__(self, cfg: SwarmConfig, index: int, clock: Clock, *, retry_s: float = 2.0) -> None:
        self.cfg, self.index, self.clock, self.retry_s = cfg, index, clock, retry_s
        self._servo: DynamixelServo | None = None
        self._next_try = -math.inf
        self._open_error = "not opened yet"  # why the last open failed (named in every retry)

    async def _get(self) -> DynamixelServo:
        if self._servo is None:
            now = self.clock.now()
            if now < self._next_try:
                raise ServoLinkError(f"servo port not open ({self._open_error}; retrying)")
            self._next_try = now + self.retry_s
            try:
                self._servo = await open_servo(
                    self.cfg.drone(self.index).servo, self.cfg.vision, self.clock
                )
            except ServoLinkError as exc:
                self._open_error = str(exc)
                raise
            except OSError as exc:
                self._open_error = f"cannot open {self.cfg.vision.servo_port}: {exc}"
                raise ServoLinkError(self._open_error) from exc
        return self._servo

    async def _call(self, fn: Callable[[DynamixelServo], Awaitable[_R]]) -> _R:
        servo = await self._get()
        try:
            return await fn(servo)
        except ServoLinkError:
            await self._drop(servo)  # unplugged: open again later
            raise
        except ServoError:
            raise
        except Exception as exc:  # the port broke in a way the bus could not classify
            await self._drop(servo)
            raise ServoLinkError(f"servo port failed: {exc!r}") from exc

    async def _drop(self, servo: DynamixelServo) -> None:
        self._servo = None
        with contextlib.suppress(Exception):
            await servo.bus.close()

    async def close(self) -> None:
        """Close the port if it is open (the daemon's exit)."""
        if self._servo is not None:
            await self._drop(self._servo)

    async def ping(self) -> int:
        return await self._call(lambda s: s.ping())

    async def set_torque(self, on: bool) -> None:
        await self._call(lambda s: s.set_torque(on))

    async def set_rate_limit(self, rate_rad_s: float) -> None:
        await self._call(lambda s: s.set_rate_limit(rate_rad_s))

    async def set_goal_rad(self, angle_rad: float) -> None:
        await self._call(lambda s: s.set_goal_rad(angle_rad))

    async def read_state(self) -> ServoState:
        return await self._call(lambda s: s.read_state())

    async def reboot(self) -> None:
        await self._call(lambda s: s.reboot())


class LazyFrameSource:
    """The OpenCV camera, opened in the capture thread on first read (a missing device is a
    :class:`CameraError` there: the camera task fails and the supervisor restarts it)."""

    def __init__(self, cfg: SwarmConfig, index: int, clock: Clock) -> None:
        self.cfg, self.index, self.clock = cfg, index, clock
        self._source: OpenCvFrameSource | None = None

    def read(self) -> Frame | None:
        if self._source is None:
            self._source = OpenCvFrameSource(self.cfg.drone(self.index).camera, self.clock)
        return self._source.read()

    def close(self) -> None:
        if self._source is not None:
            self._source.close()
            self._source = None


async def open_ports(cfg: SwarmConfig, index: int, clock: Clock) -> OpenedPorts:
    """Open every driver of drone ``index`` for ``swarmd run``."""
    drone = cfg.drone(index)
    autopilot = MavsdkAutopilot(cfg.flight, cfg.safety, drone.mavlink_url, clock)
    opened = OpenedPorts(DronePorts(vio=None, ranging=None, radio=None, autopilot=autopilot))  # type: ignore[arg-type]
    opened.closers.append(autopilot.close)
    try:
        if cfg.vio.backend == "sitl":
            await _open_sitl(cfg, index, clock, opened)
        else:
            await _open_flight(cfg, index, clock, opened, autopilot)
    except BaseException:
        await opened.close()
        raise
    return opened


async def _open_sitl(cfg: SwarmConfig, index: int, clock: Clock, opened: OpenedPorts) -> None:
    from swarmd.sitl.drivers import open_drivers

    drivers = await open_drivers(cfg, cfg.sitl, index, clock)
    opened.closers.append(drivers.close)
    p = opened.ports
    p.vio, p.ranging, p.servo, p.camera = (
        drivers.vio,
        drivers.ranging,
        drivers.servo,
        drivers.camera,
    )
    p.radio = await _open_udp_link(cfg, index, clock)
    opened.closers.append(p.radio.close)


async def _open_udp_link(cfg: SwarmConfig, index: int, clock: Clock) -> Transport:
    """The UDP swarm link; a failure names what could not be opened."""
    c = cfg.comms
    try:
        return await open_transport(cfg, index, clock)
    except OSError as exc:
        raise PortOpenError(
            f"cannot open the swarm link (udp {c.udp_mode} {c.udp_group}:{c.udp_port} on "
            f"{c.udp_interface}): {exc}"
        ) from exc


async def _open_flight(
    cfg: SwarmConfig, index: int, clock: Clock, opened: OpenedPorts, autopilot: MavsdkAutopilot
) -> None:
    from swarmd.uwb.driver import LinkTrackDriver
    from swarmd.uwb.ranging import LinkTrackRanging
    from swarmd.vio import build_vio_source

    p = opened.ports
    if cfg.vio.backend == "px4":
        p.vio = Px4OdometryVio(cfg, autopilot, clock)
    else:
        vio = build_vio_source(cfg.vio, clock)
        p.vio = vio
        opened.closers.append(vio.close)
    ranging = LinkTrackRanging({d.uwb_node_id: d.index for d in cfg.drones}, index)
    uwb_radio: UwbTransport | None = None

    def fan_out(rx: object) -> None:
        ranging.on_frame(rx)  # type: ignore[arg-type]
        if uwb_radio is not None:
            uwb_radio.on_frame(rx)  # type: ignore[arg-type]

    driver = LinkTrackDriver(cfg.uwb, clock, on_frame=fan_out)
    p.ranging = ranging

    async def uwb_task(ctx: TaskContext) -> None:
        await driver.run()

    opened.tasks.append(TaskSpec("uwb", uwb_task, cancel_on_stop=True))
    opened.closers.append(_sync_closer(driver.stop))
    if cfg.comms.transport == "uwb":
        uwb_radio = UwbTransport(driver)
        p.radio = uwb_radio
    else:
        p.radio = await _open_udp_link(cfg, index, clock)
        opened.closers.append(p.radio.close)
    if daemon_needs_command_channel(cfg):
        try:
            p.command = await open_command_transport(cfg, clock)
        except OSError as exc:
            raise PortOpenError(
                f"cannot open the command channel (udp port {cfg.comms.command_port}): {exc}"
            ) from exc
        opened.closers.append(p.command.close)
    p.servo = servo = LazyServo(cfg, index, clock)
    opened.closers.append(servo.close)
    p.frame_source = LazyFrameSource(cfg, index, clock)  # also with use_vision off: init needs it


def _sync_closer(fn: Callable[[], None]) -> Callable[[], Awaitable[None]]:
    async def close() -> None:
        fn()

    return close
