"""Byte links to the servo bus: a serial port (pyserial-asyncio) or an in-memory simulated servo."""

from __future__ import annotations

import asyncio
import termios
from typing import Any, Protocol

import serial_asyncio

from swarmd.runtime.clock import Clock
from swarmd.servo.errors import ServoLinkError
from swarmd.servo.simulated import SimulatedServo


class SerialLink(Protocol):
    """A half-duplex byte pipe to the servo bus."""

    async def send(self, data: bytes) -> None:
        """Write ``data`` and wait until it has been handed to the OS."""
        ...

    async def receive(self) -> bytes:
        """Wait for at least one received byte and return what is available."""
        ...

    async def close(self) -> None: ...


# A link may also offer ``discard_input() -> int``: drop every byte received and not yet handed
# over by :meth:`SerialLink.receive`, and return how many. :class:`~swarmd.servo.bus.DynamixelBus`
# calls it right before each send (the Dynamixel SDK clears the port before each transmission),
# so a late reply to an earlier instruction is never matched to the next one: protocol 2.0 tells
# replies apart only by servo id and parameter count.


class StreamLink:
    """A :class:`SerialLink` over an asyncio stream pair (``serial_asyncio``)."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._reader = reader
        self._writer = writer
        # the pyserial port under a serial_asyncio transport (None over another stream)
        serial = writer.transport.get_extra_info("serial")
        self._serial: Any = serial if hasattr(serial, "reset_input_buffer") else None

    async def send(self, data: bytes) -> None:
        self._writer.write(data)
        await self._writer.drain()

    async def receive(self) -> bytes:
        data = await self._reader.read(512)
        if not data:
            raise ConnectionError("servo serial port closed")
        return data

    def discard_input(self) -> int:
        """Drop what the stream reader holds and what the OS has received (``tcflush``).

        Synchronous: called right before :meth:`send`, no byte can be handed to the reader in
        between. The reader's buffer has no public accessor; ``StreamReader.read`` resumes a
        transport paused for a full buffer, so emptying it here is safe.
        """
        if self._writer.transport.is_closing() or (
            self._serial is not None and not self._serial.is_open
        ):  # pyserial-asyncio closes the port when its reader sees the hang-up (unplugged)
            raise ServoLinkError("servo serial port closed")
        n = 0
        buf = getattr(self._reader, "_buffer", None)
        if isinstance(buf, bytearray) and buf:
            n = len(buf)
            buf.clear()
        if self._serial is not None:
            try:
                waiting = int(self._serial.in_waiting)
                if waiting:
                    n += waiting
                    self._serial.reset_input_buffer()
            except OSError:  # a lost port (serial.SerialException): the send reports it
                pass
        return n

    async def close(self) -> None:
        self._writer.close()


async def open_serial_link(port: str, baud: int) -> StreamLink:
    """Open ``port`` at ``baud`` 8N1 (the Dynamixel line format) as a :class:`StreamLink`."""
    try:
        reader, writer = await serial_asyncio.open_serial_connection(url=port, baudrate=baud)
    except (OSError, termios.error) as exc:  # SerialException is an OSError; termios.error not
        raise ServoLinkError(f"cannot open servo port {port}: {exc}") from exc
    return StreamLink(reader, writer)


class SimulatedLink:
    """A :class:`SerialLink` straight into a :class:`SimulatedServo` (no pty; any clock)."""

    def __init__(self, servo: SimulatedServo, clock: Clock) -> None:
        self.servo = servo
        self._clock = clock
        self._rx = bytearray()
        self._ready = asyncio.Event()

    async def send(self, data: bytes) -> None:
        reply = self.servo.handle(data, self._clock.now())
        if reply:
            self._rx += reply
            self._ready.set()

    async def receive(self) -> bytes:
        while not self._rx:
            self._ready.clear()
            await self._ready.wait()
        return self.receive_nowait()

    def discard_input(self) -> int:
        """Drop the received bytes not yet handed over (see :class:`SerialLink`)."""
        n = len(self._rx)
        if n:
            self._rx.clear()
        return n

    def receive_nowait(self) -> bytes:
        """What has been received so far (``b""`` if nothing), without waiting.

        :class:`~swarmd.servo.bus.DynamixelBus` takes a reply complete here at once, without
        :meth:`receive`: a subclass that delays or alters :meth:`receive` must override this too.
        """
        data = bytes(self._rx)
        self._rx.clear()
        return data

    async def close(self) -> None:
        pass
