"""Dynamixel Protocol 1.0 packet codec (pure): framing and checksum.

Packet layout (ROBOTIS e-Manual, "Protocol 1.0")::

    instruction:  FF FF | ID | LEN | INST  | PARAM ... | CHKSUM
    status:       FF FF | ID | LEN | ERROR | PARAM ... | CHKSUM

``LEN = number of parameters + 2``; ``CHKSUM = ~(ID + LEN + INST/ERROR + sum(PARAM)) & 0xFF``.
There is no byte stuffing. The error byte is a bit field: 0 input voltage, 1 angle limit,
2 overheating, 3 range, 4 checksum, 5 overload, 6 instruction. Protocol 1.0 has no REBOOT and no
SYNC_READ; instruction and status frames look alike, so the caller says which one it expects.
"""

from __future__ import annotations

from swarmd.servo.packets import FrameCorruptError, InstructionPacket, StatusPacket, check_id

HEADER = b"\xff\xff"
HARDWARE_BITS = 0x01 | 0x04 | 0x20  # input voltage, overheating, overload
COMMAND_BITS = 0x02 | 0x08 | 0x10 | 0x40  # angle limit, range, checksum, instruction

_ERROR_NAMES = (
    "input voltage error",
    "angle limit error",
    "overheating error",
    "range error",
    "checksum error",
    "overload error",
    "instruction error",
    "bit 7",
)


def checksum(body: bytes | bytearray | memoryview) -> int:
    """``~sum(body) & 0xFF`` over ID, LEN, INST/ERROR and the parameters."""
    return ~sum(body) & 0xFF


def _frame(servo_id: int, first: int, params: bytes) -> bytes:
    length = len(params) + 2
    if length > 0xFF:
        raise ValueError(f"protocol 1.0 packet too long: LEN {length} > 255")
    body = bytes((servo_id, length, first)) + params
    return HEADER + body + bytes((checksum(body),))


def encode_instruction(packet: InstructionPacket) -> bytes:
    """Wire bytes of a protocol 1.0 instruction packet."""
    check_id(packet.id, broadcast_ok=True)
    if not 0 <= packet.instruction <= 0xFF:
        raise ValueError(f"instruction must be one byte, got {packet.instruction}")
    return _frame(packet.id, packet.instruction, packet.params)


def encode_status(packet: StatusPacket) -> bytes:
    """Wire bytes of a protocol 1.0 status packet (simulated servo side)."""
    check_id(packet.id)
    return _frame(packet.id, packet.error, packet.params)


def describe_error(error: int) -> str:
    """Human reading of a protocol 1.0 status error byte."""
    names = [name for bit, name in enumerate(_ERROR_NAMES) if error & (1 << bit)]
    return ", ".join(names) or "ok"


class Framer1:
    """Extract protocol 1.0 frames from a byte stream (see :class:`~swarmd.servo.protocol2.Framer2`)."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.garbage_bytes = 0
        self.foreign_frames = 0

    def feed(self, data: bytes) -> None:
        """Append received bytes."""
        self._buf += data

    def clear(self) -> None:
        """Drop everything buffered."""
        self.garbage_bytes += len(self._buf)
        self._buf.clear()

    def _next_frame(self) -> tuple[int, int, bytes] | None:
        buf = self._buf
        while True:
            if not buf:
                return None
            start = buf.find(HEADER)
            if start < 0:
                keep = 1 if buf[-1:] == b"\xff" else 0
                self.garbage_bytes += len(buf) - keep
                del buf[: len(buf) - keep]
                return None
            if start:
                self.garbage_bytes += start
                del buf[:start]
            if len(buf) < 4:
                return None
            servo_id, length = buf[2], buf[3]
            if servo_id == 0xFF or length < 2:  # FF FF FF ...: the header starts one byte later
                self.garbage_bytes += 1
                del buf[:1]
                continue
            total = 4 + length
            if len(buf) < total:
                return None
            if checksum(memoryview(buf)[2 : total - 1]) != buf[total - 1]:
                del buf[:1]
                self.garbage_bytes += 1
                raise FrameCorruptError(f"checksum mismatch in a {total}-byte protocol 1.0 frame")
            frame = (servo_id, buf[4], bytes(buf[5 : total - 1]))
            del buf[:total]
            return frame

    def next_status(self) -> StatusPacket | None:
        """The next complete frame read as a status packet (raises :class:`FrameCorruptError`)."""
        frame = self._next_frame()
        return None if frame is None else StatusPacket(*frame)

    def next_instruction(self) -> InstructionPacket | None:
        """The next complete frame read as an instruction packet (raises :class:`FrameCorruptError`)."""
        frame = self._next_frame()
        return None if frame is None else InstructionPacket(*frame)


class Protocol1:
    """The protocol 1.0 :class:`~swarmd.servo.packets.Codec`."""

    version = 1

    def encode_instruction(self, packet: InstructionPacket) -> bytes:
        return encode_instruction(packet)

    def encode_status(self, packet: StatusPacket) -> bytes:
        return encode_status(packet)

    def framer(self) -> Framer1:
        return Framer1()

    def describe_error(self, error: int) -> str:
        return describe_error(error)

    def is_hardware_alert(self, error: int) -> bool:
        return bool(error & HARDWARE_BITS)

    def instruction_failed(self, error: int) -> bool:
        return bool(error & COMMAND_BITS)
