"""Dynamixel Protocol 2.0 packet codec (pure): framing, byte stuffing, CRC-16.

Packet layout (ROBOTIS e-Manual, "Protocol 2.0")::

    FF FF FD 00 | ID | LEN_L LEN_H | INST | PARAM ... | CRC_L CRC_H

* ``LEN`` (little-endian) counts the bytes after itself: instruction + parameters + CRC, i.e.
  ``number of (stuffed) parameters + 3``. Status packets carry ``INST = 0x55`` followed by the error
  byte, then the parameters (``LEN = params + 4``).
* Byte stuffing: wherever the pattern ``FF FF FD`` occurs in the instruction/error/parameter
  field, an extra ``FD`` is inserted after it (``FF FF FD -> FF FF FD FD``), so the header can never
  appear inside a packet. ``LEN`` counts the stuffed bytes and the CRC covers the packet as sent.
* CRC-16: polynomial ``x^16 + x^15 + x^2 + 1`` (0x8005), initial value 0, MSB first, no
  reflection, no final XOR, over every byte from the first ``FF`` to the last parameter; sent
  little-endian.
* Error byte: bit 7 is the hardware *alert* flag (read Hardware Error Status, address 70, for
  the cause); bits 0..6 are an error number (1 result fail, 2 instruction, 3 CRC, 4 data range,
  5 data length, 6 data limit, 7 access).
"""

from __future__ import annotations

from swarmd.servo.packets import (
    FrameCorruptError,
    Instruction,
    InstructionPacket,
    StatusPacket,
    check_id,
)

HEADER = b"\xff\xff\xfd\x00"
_PATTERN = b"\xff\xff\xfd"
ALERT_BIT = 0x80
MAX_LENGTH = 1024  # longest LEN a frame may claim before it is treated as garbage
_STATUS = int(Instruction.STATUS)  # a plain int: compared per frame

_ERROR_NAMES = {
    1: "result fail",
    2: "instruction error",
    3: "CRC error",
    4: "data range error",
    5: "data length error",
    6: "data limit error",
    7: "access error",
}


def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc16(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC-16/0x8005 (init 0, unreflected) of ``data``, continuing from ``crc``."""
    table = _CRC_TABLE
    for b in data:
        crc = ((crc << 8) & 0xFFFF) ^ table[((crc >> 8) ^ b) & 0xFF]
    return crc


_HEADER_CRC = crc16(HEADER)  # every frame starts with HEADER: its CRC state is a constant


def stuff(payload: bytes) -> bytes:
    """Insert ``FD`` after every ``FF FF FD`` of ``payload`` (instruction/error + parameters)."""
    if _PATTERN not in payload:
        return payload
    out = bytearray()
    for i, b in enumerate(payload):
        out.append(b)
        if b == 0xFD and i >= 2 and payload[i - 1] == 0xFF and payload[i - 2] == 0xFF:
            out.append(0xFD)
    return bytes(out)


def unstuff(stuffed: bytes) -> bytes:
    """Inverse of :func:`stuff`: drop the ``FD`` that follows each ``FF FF FD``."""
    if _PATTERN not in stuffed:
        return stuffed
    out = bytearray()
    skip = False
    for b in stuffed:
        if skip:
            skip = False
            if b == 0xFD:
                continue
        out.append(b)
        if b == 0xFD and len(out) >= 3 and out[-2] == 0xFF and out[-3] == 0xFF:
            skip = True
    return bytes(out)


def _frame(servo_id: int, payload: bytes) -> bytes:
    body = stuff(payload) if _PATTERN in payload else payload
    length = len(body) + 2
    if length > MAX_LENGTH:
        raise ValueError(f"packet too long: LEN {length} > {MAX_LENGTH}")
    rest = bytes((servo_id, length & 0xFF, length >> 8)) + body
    crc = crc16(rest, _HEADER_CRC)  # = crc16(HEADER + rest)
    return HEADER + rest + bytes((crc & 0xFF, crc >> 8))


def encode_instruction(packet: InstructionPacket) -> bytes:
    """Wire bytes of an instruction packet (stuffed, with CRC)."""
    check_id(packet.id, broadcast_ok=True)
    if not 0 <= packet.instruction <= 0xFF:
        raise ValueError(f"instruction must be one byte, got {packet.instruction}")
    return _frame(packet.id, bytes((packet.instruction,)) + packet.params)


def encode_status(packet: StatusPacket) -> bytes:
    """Wire bytes of a status packet (what a servo sends; used by the simulated servo)."""
    check_id(packet.id)
    if not 0 <= packet.error <= 0xFF:
        raise ValueError(f"error must be one byte, got {packet.error}")
    return _frame(packet.id, bytes((_STATUS, packet.error)) + packet.params)


def describe_error(error: int) -> str:
    """Human reading of a status error byte."""
    parts = []
    if error & ALERT_BIT:
        parts.append("hardware alert")
    number = error & 0x7F
    if number:
        parts.append(_ERROR_NAMES.get(number, f"unknown error {number}"))
    return ", ".join(parts) or "ok"


class Framer2:
    """Extract protocol 2.0 frames from a byte stream.

    Bytes before a header are skipped (counted in ``garbage_bytes``); a frame whose CRC fails
    raises :class:`FrameCorruptError` after skipping its first byte, so the framer resynchronises on the
    next header. Frames of the other kind (an instruction when a status is asked for, e.g. an echo
    on a half-duplex adapter) are skipped and counted in ``foreign_frames``.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.garbage_bytes = 0
        self.foreign_frames = 0

    def feed(self, data: bytes) -> None:
        """Append received bytes."""
        self._buf += data

    def clear(self) -> None:
        """Drop everything buffered (before sending a new request)."""
        self.garbage_bytes += len(self._buf)
        self._buf.clear()

    @property
    def buffered(self) -> int:
        """Bytes waiting in the buffer."""
        return len(self._buf)

    def _next_frame(self) -> tuple[int, bytes] | None:
        """The next CRC-valid frame as (id, unstuffed instruction+params), or ``None`` if incomplete."""
        buf = self._buf
        while True:
            if not buf:
                return None
            start = buf.find(HEADER)
            if start < 0:
                keep = 3 if len(buf) >= 3 else len(buf)  # a header may straddle the next read
                while keep and not HEADER.startswith(bytes(buf[len(buf) - keep :])):
                    keep -= 1
                self.garbage_bytes += len(buf) - keep
                del buf[: len(buf) - keep]
                return None
            if start:
                self.garbage_bytes += start
                del buf[:start]
            n = len(buf)
            if n < 7:
                return None
            length = buf[5] | (buf[6] << 8)
            if length < 3 or length > MAX_LENGTH or buf[4] in (0xFD, 0xFF):
                self.garbage_bytes += 1
                del buf[:1]
                continue
            total = 7 + length
            # Stuffing keeps the header out of a frame's body: one there means LEN was corrupt.
            inner = buf.find(HEADER, 4, min(n, total - 2))
            if inner >= 0:
                self.garbage_bytes += inner
                del buf[:inner]
                raise FrameCorruptError("a header inside a protocol 2.0 frame: corrupt length")
            if n < total:
                return None
            end = total - 2
            crc = buf[end] | (buf[end + 1] << 8)
            if crc16(memoryview(buf)[4:end], _HEADER_CRC) != crc:  # buf starts at HEADER
                del buf[:1]
                self.garbage_bytes += 1
                raise FrameCorruptError(f"CRC mismatch in a {total}-byte protocol 2.0 frame")
            servo_id = buf[4]
            payload = bytes(buf[7:end])
            if buf.find(_PATTERN, 7, end) >= 0:
                payload = unstuff(payload)
            del buf[:total]
            return servo_id, payload

    def next_status(self) -> StatusPacket | None:
        """The next complete status packet, or ``None`` (raises :class:`FrameCorruptError`)."""
        while (frame := self._next_frame()) is not None:
            servo_id, payload = frame
            if payload[0] != _STATUS or len(payload) < 2:
                self.foreign_frames += 1
                continue
            return StatusPacket(servo_id, payload[1], payload[2:])
        return None

    def next_instruction(self) -> InstructionPacket | None:
        """The next complete instruction packet, or ``None`` (raises :class:`FrameCorruptError`)."""
        while (frame := self._next_frame()) is not None:
            servo_id, payload = frame
            if payload[0] == _STATUS:
                self.foreign_frames += 1
                continue
            return InstructionPacket(servo_id, payload[0], payload[1:])
        return None


class Protocol2:
    """The protocol 2.0 :class:`~swarmd.servo.packets.Codec`."""

    version = 2

    def encode_instruction(self, packet: InstructionPacket) -> bytes:
        return encode_instruction(packet)

    def encode_status(self, packet: StatusPacket) -> bytes:
        return encode_status(packet)

    def framer(self) -> Framer2:
        return Framer2()

    def describe_error(self, error: int) -> str:
        return describe_error(error)

    def is_hardware_alert(self, error: int) -> bool:
        return bool(error & ALERT_BIT)

    def instruction_failed(self, error: int) -> bool:
        return bool(error & 0x7F)
