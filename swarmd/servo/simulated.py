"""A simulated Dynamixel servo answering real protocol packets (pure core, optional pty edge).

:class:`SimulatedServo` keeps a control table and a shaft that slews towards the goal position at
the commanded velocity limit (or its maximum speed), quantised by the encoder. It is driven purely
by ``handle(packet_bytes, t) -> reply_bytes``, so the simulator can use it in virtual time;
:class:`PtyServoPort` serves it on a pseudo-terminal for driver tests on a real serial line.
Faults can be injected: a hardware error (torque off, alert flag), silence, corrupted replies.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import tty
from collections.abc import Callable

from swarmd.servo.control_table import Register, ServoModel
from swarmd.servo.packets import (
    BROADCAST_ID,
    Codec,
    FrameCorruptError,
    Instruction,
    InstructionPacket,
    StatusPacket,
)
from swarmd.servo.protocol1 import Protocol1
from swarmd.servo.protocol2 import ALERT_BIT, Protocol2

# Model numbers reported by PING / address 0 (ROBOTIS e-Manual).
MODEL_NUMBERS = {"x/2.0": 1030, "x/1.0": 1030, "mx/2.0": 30, "mx/1.0": 29, "ax/1.0": 12}
FIRMWARE_VERSION = 45

_ERR2_INSTRUCTION, _ERR2_DATA_LENGTH, _ERR2_DATA_LIMIT, _ERR2_ACCESS = 2, 5, 6, 7
_ERR1_ANGLE_LIMIT, _ERR1_RANGE, _ERR1_INSTRUCTION = 0x02, 0x08, 0x40
TABLE_SIZE = 256
# instruction codes as plain ints (compared per packet; an IntEnum member costs a lookup)
_PING, _READ, _WRITE, _REBOOT = (
    int(i) for i in (Instruction.PING, Instruction.READ, Instruction.WRITE, Instruction.REBOOT)
)


def codec_for(model: ServoModel) -> Codec:
    """The packet codec of the model's protocol version."""
    return Protocol2() if model.protocol == 2 else Protocol1()


class SimulatedServo:
    """One servo on the bus: control table, slew-rate-limited shaft, encoder, fault injection.

    ``max_speed_rad_s`` is the no-load speed (the XM430-W210 does ~77 rpm at 12 V); the shaft moves
    at ``min(velocity limit, max speed)`` towards the goal while torque is on.
    """

    def __init__(
        self,
        model: ServoModel,
        servo_id: int = 1,
        *,
        start_tick: int | None = None,
        max_speed_rad_s: float = 8.0,
    ) -> None:
        self.model = model
        self.id = servo_id
        self.codec = codec_for(model)
        self.max_speed_rad_s = max_speed_rad_s
        self._framer = self.codec.framer()
        self._table = bytearray(TABLE_SIZE)
        self._put(Register(0, 2), MODEL_NUMBERS.get(model.name, 0))
        self._position_tick = float(model.center_tick if start_tick is None else start_tick)
        self._put(model.goal_position, round(self._position_tick))
        self._last_t: float | None = None
        self.hardware_error = 0
        self.muted = False  # True: never answer (unplugged / dead servo)
        self.corrupt_replies = 0  # number of upcoming replies to corrupt (one flipped byte)
        self.requests = 0

    # -- shaft ----------------------------------------------------------------------------------
    @property
    def torque_on(self) -> bool:
        return self._get(self.model.torque_enable) == 1

    @property
    def goal_tick(self) -> int:
        return self._get(self.model.goal_position)

    @property
    def position_tick(self) -> float:
        """True (unquantised) shaft position in ticks."""
        return self._position_tick

    def angle_rad(self) -> float:
        """True shaft angle from the centre tick (rad, rising with ticks)."""
        return (self._position_tick - self.model.center_tick) * self.model.rad_per_tick

    def camera_angle_rad(self, *, ticks_ccw_from_above: bool = True) -> float:
        """True camera angle in swarmd's convention (from the mount, clockwise seen from above)."""
        return -self.angle_rad() if ticks_ccw_from_above else self.angle_rad()

    def rate_rad_s(self) -> float:
        """Current slew rate: the velocity limit register, capped by the motor's speed."""
        limit = self.model.velocity_value_to_rate(self._get(self.model.velocity_limit))
        return min(limit, self.max_speed_rad_s)

    def advance(self, t: float) -> None:
        """Move the shaft to its position at time ``t`` (seconds, monotonic)."""
        if self._last_t is None:
            self._last_t = t
        if t <= self._last_t:
            return
        dt = t - self._last_t
        self._last_t = t
        if not self.torque_on or self.hardware_error:
            return
        err = self.goal_tick - self._position_tick
        step = self.rate_rad_s() * dt / self.model.rad_per_tick
        self._position_tick += math.copysign(min(abs(err), step), err)

    def inject_hardware_error(self, bits: int) -> None:
        """Raise a hardware fault: torque drops, the alert flag is set until a reboot."""
        self.hardware_error = bits
        self._put(self.model.torque_enable, 0)

    def poke(self, address: int, data: bytes) -> None:
        """Set control-table bytes directly (test and simulator set-up; no range checks)."""
        self._table[address : address + len(data)] = data

    # -- protocol -------------------------------------------------------------------------------
    def handle(self, data: bytes, t: float) -> bytes:
        """Consume received bytes at time ``t``; return the bytes the servo sends back."""
        self.advance(t)
        self._framer.feed(data)
        out = b""
        while True:
            try:
                packet = self._framer.next_instruction()
            except FrameCorruptError:
                continue  # a real servo stays silent on a corrupt instruction
            if packet is None:
                break
            if packet.id not in (self.id, BROADCAST_ID):
                continue
            self.requests += 1
            reply = self._execute(packet)
            if reply is None or packet.id == BROADCAST_ID or self.muted:
                continue
            wire = self.codec.encode_status(reply)
            if self.corrupt_replies > 0:
                self.corrupt_replies -= 1
                corrupted = bytearray(wire)
                corrupted[-3] ^= 0x5A
                wire = bytes(corrupted)
            out = out + wire if out else wire
        return out

    def _status(self, error: int = 0, params: bytes = b"") -> StatusPacket:
        if self.hardware_error:
            error |= ALERT_BIT if self.model.protocol == 2 else self.hardware_error
        return StatusPacket(self.id, error, params)

    def _execute(self, packet: InstructionPacket) -> StatusPacket | None:
        p2 = self.model.protocol == 2
        inst, params = packet.instruction, packet.params
        if inst == _PING:
            if p2:
                number = self._get(Register(0, 2))
                return self._status(
                    params=number.to_bytes(2, "little") + bytes((FIRMWARE_VERSION,))
                )
            return self._status()
        if inst == _REBOOT and p2:
            self.hardware_error = 0
            self._put(self.model.torque_enable, 0)
            return self._status()
        if inst in (_READ, _WRITE):
            alen = 2 if p2 else 1
            if len(params) < alen + (2 if p2 and inst == _READ else 1):
                return self._status(_ERR2_DATA_LENGTH if p2 else _ERR1_RANGE)
            address = int.from_bytes(params[:alen], "little")
            if inst == _READ:
                length = int.from_bytes(params[alen:], "little")
                return self._read(address, length)
            return self._write(address, params[alen:])
        return self._status(_ERR2_INSTRUCTION if p2 else _ERR1_INSTRUCTION)

    def _read(self, address: int, length: int) -> StatusPacket:
        if address + length > TABLE_SIZE or length == 0:
            return self._status(_ERR2_ACCESS if self.model.protocol == 2 else _ERR1_RANGE)
        m = self.model
        self._put(m.present_position, round(self._position_tick))
        self._put(m.moving, int(abs(self.goal_tick - self._position_tick) > 0.5 and self.torque_on))
        if m.hardware_error_status is not None:
            self._put(m.hardware_error_status, self.hardware_error)
        return self._status(params=bytes(self._table[address : address + length]))

    def _write(self, address: int, data: bytes) -> StatusPacket:
        m = self.model
        p2 = m.protocol == 2
        if not data or address + len(data) > TABLE_SIZE:
            return self._status(_ERR2_ACCESS if p2 else _ERR1_RANGE)
        goal = m.goal_position
        if address <= goal.address < address + len(data):
            if address != goal.address or len(data) < goal.size:
                return self._status(_ERR2_DATA_LENGTH if p2 else _ERR1_RANGE)
            tick = goal.decode(data[: goal.size])
            if not m.min_tick <= tick <= m.max_tick:
                return self._status(_ERR2_DATA_LIMIT if p2 else _ERR1_ANGLE_LIMIT)
        torque = m.torque_enable.address
        if (
            self.hardware_error
            and address <= torque < address + len(data)
            and data[torque - address]
        ):
            return self._status(_ERR2_ACCESS if p2 else _ERR1_RANGE)  # torque stays off
        self._table[address : address + len(data)] = data
        return self._status()

    def _get(self, reg: Register) -> int:
        data = self._table[reg.address : reg.address + reg.size]
        if len(data) != reg.size:  # past the table's end: the register's own error
            return reg.decode(bytes(data))
        return int.from_bytes(data, "little", signed=reg.signed)

    def _put(self, reg: Register, value: int) -> None:
        self._table[reg.address : reg.address + reg.size] = reg.encode(value)


class PtyServoPort:
    """Serve a :class:`SimulatedServo` on the master side of a pty (``slave_path`` is the port).

    Bytes are handled as they arrive on the event loop, with ``clock_now()`` as the servo's time.
    """

    def __init__(self, servo: SimulatedServo, clock_now: Callable[[], float]) -> None:
        self.servo = servo
        self._now = clock_now
        self.master_fd, self._slave_fd = os.openpty()
        tty.setraw(self._slave_fd)
        self.slave_path = os.ttyname(self._slave_fd)
        self._loop: asyncio.AbstractEventLoop | None = None

    def start(self) -> None:
        """Begin answering (call from within the running loop)."""
        self._loop = asyncio.get_running_loop()
        os.set_blocking(self.master_fd, False)
        self._loop.add_reader(self.master_fd, self._on_readable)

    def _on_readable(self) -> None:
        try:
            data = os.read(self.master_fd, 4096)
        except (BlockingIOError, OSError):
            return
        reply = self.servo.handle(data, self._now())
        if reply:
            os.write(self.master_fd, reply)

    def close(self) -> None:
        """Stop answering and close both pty ends."""
        if self._loop is not None:
            self._loop.remove_reader(self.master_fd)
            self._loop = None
        for fd in (self.master_fd, self._slave_fd):
            with contextlib.suppress(OSError):
                os.close(fd)
