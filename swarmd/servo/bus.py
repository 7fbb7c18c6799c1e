"""Async Dynamixel bus: request/response with per-try timeout, retries and health counters."""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from dataclasses import dataclass

import structlog

from swarmd.runtime.clock import Clock, wait_for
from swarmd.servo.errors import (
    ServoCrcError,
    ServoError,
    ServoLinkError,
    ServoProtocolError,
    ServoStatusError,
    ServoTimeoutError,
)
from swarmd.servo.link import SerialLink
from swarmd.servo.packets import (
    Codec,
    FrameCorruptError,
    Framer,
    Instruction,
    InstructionPacket,
    StatusPacket,
    check_id,
)

log = structlog.get_logger(__name__)


@dataclass(slots=True)
class BusHealth:
    """Counters of one bus since it was opened (monotonic; read them, never reset them)."""

    requests: int = 0  # transactions asked for
    tries: int = 0  # packets sent, retries included
    ok: int = 0  # transactions that got a valid status packet
    failed: int = 0  # transactions that exhausted their retries
    timeouts: int = 0
    crc_errors: int = 0
    protocol_errors: int = 0  # wrong id / wrong parameter count
    status_errors: int = 0  # the servo flagged the instruction
    garbage_bytes: int = 0
    stale_bytes: int = 0  # received outside a transaction (late replies), dropped before a send
    last_ok_t: float = float("-inf")  # clock time of the last valid reply


class DynamixelBus:
    """One serial bus speaking one protocol version.

    Each transaction clears stale input, sends the instruction and waits up to ``timeout_s`` for the
    addressed servo's status packet. Timeouts, CRC failures and malformed replies are retried up
    to ``retries`` times; a status packet whose error field flags the instruction raises
    :class:`ServoStatusError` at once (it would fail again). Transactions are serialised by a lock.
    The timeout runs on the injected ``clock`` (:func:`swarmd.runtime.clock.wait_for`: the same
    in flight and in virtual time), which also stamps the health counters. A link that can hand
    over its received bytes without waiting (``receive_nowait() -> bytes``, the simulated one) is
    read at once after the send: a reply already complete is taken without arming the timeout,
    exactly what the timed wait would return; anything less goes on through the timed wait.

    Protocol 2.0 matches a reply to its instruction only by servo id and parameter count, so a
    reply that comes after its timeout would be taken by the next transaction, and every read
    after it would return the one before. Right before each send the bus therefore drops all
    pending input, in the framer and, if the link offers ``discard_input() -> int`` (both links
    in :mod:`swarmd.servo.link` do), in the link (counted in ``stale_bytes``, logged), as the
    Dynamixel SDK clears the port before each transmission. The discard and the write run
    without an ``await`` between them. A reply that is still on the wire when the next
    instruction goes out can still be taken for its answer: no protocol-2.0 field tells them
    apart.
    """

    def __init__(
        self,
        link: SerialLink,
        codec: Codec,
        clock: Clock,
        *,
        timeout_s: float = 0.05,
        retries: int = 2,
    ) -> None:
        if timeout_s <= 0 or retries < 0:
            raise ValueError("servo bus needs timeout_s > 0 and retries >= 0")
        self.link = link
        self.codec = codec
        self.clock = clock
        self.timeout_s = timeout_s
        self.retries = retries
        self.health = BusHealth()
        #: (sent, answered) clock times of the last successful transaction's own attempt: a
        #: reading is stamped from these, not from around the retries before it
        self.last_exchange_s: tuple[float, float] = (math.nan, math.nan)
        self._framer: Framer = codec.framer()
        self._lock = asyncio.Lock()
        self._poll: Callable[[], bytes] | None = getattr(link, "receive_nowait", None)
        self._discard: Callable[[], int] | None = getattr(link, "discard_input", None)

    async def transact(
        self, packet: InstructionPacket, *, n_params: int | None = None
    ) -> StatusPacket:
        """Send ``packet`` and return the servo's status (``n_params``: expected parameter count)."""
        check_id(packet.id)
        wire = self.codec.encode_instruction(packet)
        h = self.health
        h.requests += 1
        last: ServoError | None = None
        async with self._lock:
            for attempt in range(self.retries + 1):
                h.tries += 1
                self._framer.clear()
                if self._discard is not None and (stale := self._discard()):
                    h.stale_bytes += stale
                    log.info("servo_stale_input_dropped", servo=packet.id, n_bytes=stale)
                try:
                    t_sent = self.clock.now()
                    await self.link.send(wire)
                    status = self._received(packet.id)
                    if status is None:
                        status = await wait_for(
                            self.clock, self._receive(packet.id), self.timeout_s
                        )
                except TimeoutError:
                    h.timeouts += 1
                    last = ServoTimeoutError(
                        f"servo {packet.id}: no reply within {self.timeout_s * 1e3:.0f} ms"
                    )
                    continue
                except FrameCorruptError as exc:
                    h.crc_errors += 1
                    last = ServoCrcError(f"servo {packet.id}: {exc}")
                    continue
                except OSError as exc:
                    h.failed += 1
                    raise ServoLinkError(f"servo bus link failed: {exc}") from exc
                finally:
                    h.garbage_bytes = self._framer.garbage_bytes
                if self.codec.instruction_failed(status.error):
                    h.status_errors += 1
                    raise ServoStatusError(
                        packet.id, status.error, self.codec.describe_error(status.error)
                    )
                if n_params is not None and len(status.params) != n_params:
                    h.protocol_errors += 1
                    last = ServoProtocolError(
                        f"servo {packet.id}: {len(status.params)} parameters, expected {n_params}"
                    )
                    continue
                h.ok += 1
                h.last_ok_t = self.clock.now()
                self.last_exchange_s = (t_sent, h.last_ok_t)
                if attempt:
                    log.debug("servo_retry_ok", servo=packet.id, attempt=attempt)
                return status
        h.failed += 1
        if last is None:  # no attempt at all (retries set below 0 after construction)
            last = ServoTimeoutError(f"servo {packet.id}: no reply")
        log.warning("servo_request_failed", servo=packet.id, error=str(last))
        raise last

    def _received(self, servo_id: int) -> StatusPacket | None:
        """The addressed status from the bytes already received, without waiting (else ``None``:
        :meth:`_receive` goes on from what this fed to the framer)."""
        if self._poll is None:
            return None
        self._framer.feed(self._poll())
        while (status := self._framer.next_status()) is not None:
            if status.id == servo_id:
                return status
            self.health.protocol_errors += 1
        return None

    async def _receive(self, servo_id: int) -> StatusPacket:
        while True:
            status = self._framer.next_status()
            if status is None:
                self._framer.feed(await self.link.receive())
            elif status.id == servo_id:
                return status
            else:
                self.health.protocol_errors += 1

    # -- instructions ---------------------------------------------------------------------------
    async def ping(self, servo_id: int) -> StatusPacket:
        """PING: the servo answers (protocol 2.0: model number and firmware version)."""
        n = 3 if self.codec.version == 2 else 0
        return await self.transact(InstructionPacket(servo_id, Instruction.PING), n_params=n)

    async def read(self, servo_id: int, address: int, length: int) -> StatusPacket:
        """READ ``length`` bytes of the control table from ``address``."""
        return await self.transact(
            InstructionPacket(
                servo_id, Instruction.READ, read_params(self.codec.version, address, length)
            ),
            n_params=length,
        )

    async def write(self, servo_id: int, address: int, data: bytes) -> StatusPacket:
        """WRITE ``data`` to the control table at ``address``."""
        return await self.transact(
            InstructionPacket(
                servo_id, Instruction.WRITE, write_params(self.codec.version, address, data)
            ),
            n_params=0,
        )

    async def reboot(self, servo_id: int) -> StatusPacket:
        """REBOOT (protocol 2.0 only): clears a hardware error; torque comes back off."""
        if self.codec.version != 2:
            raise ServoProtocolError("REBOOT needs protocol 2.0")
        return await self.transact(InstructionPacket(servo_id, Instruction.REBOOT), n_params=0)

    async def close(self) -> None:
        await self.link.close()


def read_params(version: int, address: int, length: int) -> bytes:
    """READ parameters: address and length, 2 bytes each LE (2.0) or 1 byte each (1.0)."""
    size = 2 if version == 2 else 1
    return address.to_bytes(size, "little") + length.to_bytes(size, "little")


def write_params(version: int, address: int, data: bytes) -> bytes:
    """WRITE parameters: address (2 bytes LE in 2.0, 1 byte in 1.0) then the data."""
    return address.to_bytes(2 if version == 2 else 1, "little") + data
