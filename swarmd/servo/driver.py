"""One Dynamixel servo on a bus, in swarmd's units: radians from the camera mount.

Angle convention: ``angle_rad`` is the camera's yaw relative to its mount angle about body ``z``
(FRD: positive turns the camera to the right, clockwise seen from above), 0 at the model's centre
tick. ``ticks_ccw_from_above`` says how the servo is mounted: Dynamixel ticks rise counter-clockwise
seen from the horn, so a horn-up servo (the default) has ``angle = -(tick - centre) * rad_per_tick``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from swarmd.runtime.clock import Clock
from swarmd.servo.bus import DynamixelBus
from swarmd.servo.control_table import Register, ServoModel, servo_model
from swarmd.servo.errors import ServoHardwareError, ServoProtocolError
from swarmd.servo.link import SerialLink, open_serial_link
from swarmd.servo.packets import StatusPacket
from swarmd.servo.protocol1 import Protocol1
from swarmd.servo.protocol1 import describe_error as describe1
from swarmd.servo.protocol2 import Protocol2

if TYPE_CHECKING:  # runtime import would cycle through swarmd.config when imported first
    from swarmd.vision.config import ServoConfig, VisionConfig

_HW_BITS2 = (
    "input voltage",
    "bit 1",
    "overheating",
    "motor encoder",
    "electrical shock",
    "overload",
    "bit 6",
    "bit 7",
)


def describe_hardware_error(bits: int, protocol: int) -> str:
    """Human reading of Hardware Error Status bits (2.0) or status error bits (1.0)."""
    if protocol == 1:
        return describe1(bits)
    return ", ".join(name for k, name in enumerate(_HW_BITS2) if bits & (1 << k)) or "none"


@dataclass(frozen=True, slots=True)
class ServoState:
    """One encoder read-back."""

    angle_rad: float  # from the mount, body-yaw sense
    moving: bool
    hardware_error: int  # 0 = healthy; bits as in :func:`describe_hardware_error`
    hardware_error_text: str = ""
    #: clock time the servo sampled it (the middle of the exchange that read it), if known
    sampled_t: float | None = None


class DynamixelServo:
    """Ping, torque, goal, velocity limit, read-back and hardware status of one servo."""

    def __init__(
        self, bus: DynamixelBus, servo_id: int, model: ServoModel, *, ticks_ccw_from_above: bool
    ) -> None:
        if bus.codec.version != model.protocol:
            raise ValueError(f"servo model {model.name} on a protocol {bus.codec.version} bus")
        self.bus = bus
        self.id = servo_id
        self.model = model
        self._sign = -1.0 if ticks_ccw_from_above else 1.0
        regs = [model.present_position, model.moving]
        self._state_start = min(r.address for r in regs)
        self._state_len = max(r.address + r.size for r in regs) - self._state_start

    # -- conversions ----------------------------------------------------------------------------
    def angle_to_tick(self, angle_rad: float) -> int:
        return self.model.angle_to_tick(self._sign * angle_rad)

    def tick_to_angle(self, tick: int) -> float:
        return self._sign * self.model.tick_to_angle(tick) + 0.0  # no -0.0

    @property
    def reach_rad(self) -> tuple[float, float]:
        """Lowest and highest angle the model's ticks can express, in this mounting's sense."""
        a = self.tick_to_angle(self.model.min_tick)
        b = self.tick_to_angle(self.model.max_tick)
        return (min(a, b), max(a, b))

    # -- instructions ---------------------------------------------------------------------------
    async def ping(self) -> int:
        """Model number reported by the servo (raises on no answer)."""
        if self.model.protocol == 2:
            status = await self.bus.ping(self.id)
            return int.from_bytes(status.params[:2], "little")
        await self.bus.ping(self.id)
        return await self._read(Register(0, 2))

    async def set_torque(self, on: bool) -> None:
        await self._write(self.model.torque_enable, int(on))

    async def set_goal_rad(self, angle_rad: float) -> None:
        """Command the goal position (raises ``ValueError`` outside the model's ticks)."""
        await self._write(self.model.goal_position, self.angle_to_tick(angle_rad))

    async def set_rate_limit(self, rate_rad_s: float) -> None:
        """Profile Velocity (2.0 table) / Moving Speed (1.0 table) for ``rate_rad_s``."""
        reg = self.model.velocity_limit
        await self._write(reg, self.model.rate_to_velocity_value(rate_rad_s))

    async def read_angle_rad(self) -> float:
        return self.tick_to_angle(await self._read(self.model.present_position))

    async def read_hardware_error(self) -> int:
        """Hardware Error Status (2.0 table) or the hardware bits of a status packet (1.0 table)."""
        reg = self.model.hardware_error_status
        if reg is None:
            status = await self.bus.ping(self.id)
            return status.error & 0x25
        return await self._read(reg, check_alert=False)

    async def read_state(self) -> ServoState:
        """Present position and moving flag in one READ, plus the hardware status if alerted."""
        status = await self.bus.read(self.id, self._state_start, self._state_len)
        t_sent, t_answered = self.bus.last_exchange_s  # before any hardware-status read below
        pos = self._slice(status, self.model.present_position)
        moving = self._slice(status, self.model.moving)
        hw = await self._alert_bits(status) if self.bus.codec.is_hardware_alert(status.error) else 0
        text = describe_hardware_error(hw, self.model.protocol) if hw else ""
        return ServoState(
            self.tick_to_angle(pos), bool(moving), hw, text, 0.5 * (t_sent + t_answered)
        )

    async def reboot(self) -> None:
        await self.bus.reboot(self.id)

    # -- helpers --------------------------------------------------------------------------------
    def _slice(self, status: StatusPacket, reg: Register) -> int:
        off = reg.address - self._state_start
        return reg.decode(status.params[off : off + reg.size])

    async def _alert_bits(self, status: StatusPacket) -> int:
        if not self.bus.codec.is_hardware_alert(status.error):
            return 0
        if self.model.protocol == 1 or self.model.hardware_error_status is None:
            return status.error & 0x25
        bits = await self._read(self.model.hardware_error_status, check_alert=False)
        return bits or 0x80  # alert without a readable cause still is an alert

    async def _read(self, reg: Register, *, check_alert: bool = True) -> int:
        status = await self.bus.read(self.id, reg.address, reg.size)
        if check_alert and (bits := await self._alert_bits(status)):
            self._raise_hw(bits)
        return reg.decode(status.params)

    async def _write(self, reg: Register, value: int) -> None:
        status = await self.bus.write(self.id, reg.address, reg.encode(value))
        if self.bus.codec.is_hardware_alert(status.error) and (
            bits := await self._alert_bits(status)
        ):
            self._raise_hw(bits)

    def _raise_hw(self, bits: int) -> None:
        raise ServoHardwareError(self.id, bits, describe_hardware_error(bits, self.model.protocol))


async def open_servo(
    servo_cfg: ServoConfig,
    vision_cfg: VisionConfig,
    clock: Clock,
    *,
    link: SerialLink | None = None,
) -> DynamixelServo:
    """Build the bus and servo from config (``link`` overrides the serial port, e.g. simulated).

    Checks that the configured range fits the model's ticks.
    """
    model = servo_model(servo_cfg.model, vision_cfg.servo_protocol)
    if link is None:
        link = await open_serial_link(vision_cfg.servo_port, vision_cfg.servo_baud)
    codec = Protocol2() if model.protocol == 2 else Protocol1()
    bus = DynamixelBus(
        link, codec, clock, timeout_s=vision_cfg.servo_timeout_s, retries=vision_cfg.servo_retries
    )
    servo = DynamixelServo(
        bus, servo_cfg.id, model, ticks_ccw_from_above=servo_cfg.ticks_ccw_from_above
    )
    lo, hi = servo.reach_rad
    slack = model.rad_per_tick  # angle_to_tick clamps one tick at the ends
    if math.radians(servo_cfg.min_deg) < lo - slack or math.radians(servo_cfg.max_deg) > hi + slack:
        await bus.close()
        raise ServoProtocolError(
            f"servo range {servo_cfg.min_deg}..{servo_cfg.max_deg} deg exceeds the {model.name} "
            f"reach {math.degrees(lo):.1f}..{math.degrees(hi):.1f} deg"
        )
    return servo
