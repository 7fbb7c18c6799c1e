"""Async serial driver of a LinkTrack module (pyserial-asyncio): frames in, user data out.

    driver = LinkTrackDriver(config.uwb, clock, on_frame=handle)   # handle(rx: ReceivedFrame)
    task = asyncio.create_task(driver.run())                        # reads, reconnects forever
    async for rx in driver.frames(): ...                            # or, without on_frame
    await driver.send(payload)                                      # broadcast over the UWB link
    driver.health()                                                 # LinkHealth figures

The read loop feeds every chunk to an :class:`~swarmd.uwb.nlink_decoder.NLinkDecoder` and stamps
each frame with the daemon-clock time of the read that brought its last byte (a frame held back
behind a candidate that later failed keeps its own time, never the time of its release). A
candidate whose declared rest has not come within its line time at ``baud`` (plus
:data:`HOLD_SLACK_S`) is given up, so a stray header (say inside user data, after a resync)
delays the frames behind it by about that, not by the seconds a 4 KB length takes to fill.

When the port fails (USB unplug: the read raises, or the port reaches end of file) the driver
closes it and reopens it with a doubling delay capped at ``reconnect_max_s``; the delays are
slept on the injected :class:`~swarmd.runtime.clock.Clock`.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import termios
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import structlog

from swarmd.runtime.clock import Clock
from swarmd.uwb.nlink_codec import LINKTRACK_OUTPUT, encode_user_data
from swarmd.uwb.nlink_decoder import DecoderStats, NLinkDecoder
from swarmd.uwb.nlink_frames import NLinkFrame

if TYPE_CHECKING:
    from swarmd.uwb.config import UwbConfig

log = structlog.get_logger(__name__)

#: Beyond the line time of a held candidate's declared length: serial-adapter latency and read
#: jitter before it is given up, s.
HOLD_SLACK_S = 0.05


class ByteReader(Protocol):
    """The read half of a serial stream (``asyncio.StreamReader`` satisfies it)."""

    async def read(self, n: int = -1) -> bytes: ...


class ByteWriter(Protocol):
    """The write half of a serial stream (``asyncio.StreamWriter`` satisfies it)."""

    def write(self, data: bytes) -> None: ...

    async def drain(self) -> None: ...

    def close(self) -> None: ...


class SerialOpener(Protocol):
    """Opens ``port`` at ``baud``; raises ``OSError`` (pyserial's ``SerialException``) if absent."""

    async def __call__(self, port: str, baud: int) -> tuple[ByteReader, ByteWriter]: ...


async def open_serial(port: str, baud: int) -> tuple[ByteReader, ByteWriter]:
    """The real opener: pyserial-asyncio on ``port`` (a device path or a pyserial URL)."""
    import serial_asyncio

    reader, writer = await serial_asyncio.open_serial_connection(url=port, baudrate=baud)
    return reader, writer


class LinkDownError(ConnectionError):
    """No module is connected right now (unplugged, or not opened yet)."""


class PayloadTooLargeError(ValueError):
    """User data longer than the module accepts in one write (``max_tx_bytes``)."""


@dataclass(frozen=True, slots=True)
class ReceivedFrame:
    """A decoded frame and the daemon-clock time its bytes were read, s."""

    t: float
    frame: NLinkFrame


@dataclass(frozen=True, slots=True)
class LinkHealth:
    """Health figures of the serial link and its decoder."""

    port: str
    connected: bool
    frames_total: int
    frame_rate_hz: float  # over the last ``rate_window_s``
    last_frame_age_s: float | None  # None before the first frame
    bytes_rx: int
    bytes_tx: int
    messages_tx: int
    connects: int  # successful opens (1 + reconnects)
    open_failures: int
    link_losses: int  # read errors / EOFs that dropped an open link
    queue_dropped: int  # frames dropped because the async iterator's queue was full
    decoder: DecoderStats


class LinkTrackDriver:
    """One LinkTrack module on one serial port; run :meth:`run` as a task.

    Frames go to ``on_frame`` (called synchronously from the read loop: keep it short) when it is
    given, else into a bounded queue read by :meth:`frames` (oldest dropped, and counted, when
    the consumer falls behind).
    """

    def __init__(
        self,
        config: UwbConfig,
        clock: Clock,
        *,
        on_frame: Callable[[ReceivedFrame], None] | None = None,
        opener: SerialOpener = open_serial,
        frame_kinds: frozenset[type[Any]] = LINKTRACK_OUTPUT,
    ) -> None:
        self._cfg = config
        self._clock = clock
        self._on_frame = on_frame
        self._opener = opener
        self._decoder = NLinkDecoder(frame_kinds, max_frame_bytes=config.max_frame_bytes)
        # (stream offset just past a chunk, its read time) for the chunks the decoder holds
        # bytes of, the last one included
        self._arrivals: collections.deque[tuple[int, float]] = collections.deque()
        self._byte_s = 10.0 / config.baud  # 8N1: ten bit times a byte
        self._queue: asyncio.Queue[ReceivedFrame] = asyncio.Queue(config.frame_queue_size)
        self._writer: ByteWriter | None = None
        self._stopping = asyncio.Event()
        self._rate: collections.deque[tuple[float, int]] = collections.deque()
        self._frames_total = 0
        self._last_frame_t: float | None = None
        self._bytes_rx = 0
        self._bytes_tx = 0
        self._messages_tx = 0
        self._connects = 0
        self._open_failures = 0
        self._link_losses = 0
        self._queue_dropped = 0
        self.backoff_delays: list[float] = []  # every reconnect delay slept, s (for health/tests)

    @property
    def connected(self) -> bool:
        """Whether the port is open now."""
        return self._writer is not None

    def stop(self) -> None:
        """Ask :meth:`run` to close the port and return."""
        self._stopping.set()

    async def run(self) -> None:
        """Open, read and reopen until :meth:`stop` (or cancellation)."""
        delay = self._cfg.reconnect_initial_s
        while not self._stopping.is_set():
            try:
                reader, writer = await self._opener(self._cfg.port, self._cfg.baud)
            except (OSError, termios.error) as exc:  # termios.error is no OSError
                self._open_failures += 1
                log.warning("uwb_open_failed", port=self._cfg.port, error=str(exc), retry_s=delay)
                if await self._pause(delay):
                    return
                delay = min(2.0 * delay, self._cfg.reconnect_max_s)
                continue
            delay = self._cfg.reconnect_initial_s
            self._connects += 1
            self._decoder.reset()
            self._arrivals.clear()
            self._writer = writer
            log.info("uwb_connected", port=self._cfg.port, baud=self._cfg.baud)
            try:
                await self._read_until_lost(reader)
            finally:
                self._writer = None
                with contextlib.suppress(Exception):
                    writer.close()
            if self._stopping.is_set():
                return
            if await self._pause(delay):
                return

    async def _pause(self, delay: float) -> bool:
        """Sleep ``delay`` on the clock unless stopped first; True if stopping."""
        self.backoff_delays.append(delay)
        stop = asyncio.ensure_future(self._stopping.wait())
        sleep = asyncio.ensure_future(self._clock.sleep(delay))
        try:
            await asyncio.wait({stop, sleep}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for fut in (stop, sleep):
                fut.cancel()
        return self._stopping.is_set()

    async def _read_until_lost(self, reader: ByteReader) -> None:
        stop = asyncio.ensure_future(self._stopping.wait())
        try:
            while True:
                read = asyncio.ensure_future(reader.read(self._cfg.read_chunk_bytes))
                done, _ = await asyncio.wait({read, stop}, return_when=asyncio.FIRST_COMPLETED)
                if stop in done:
                    read.cancel()
                    return
                try:
                    chunk = read.result()
                except OSError as exc:  # pyserial's SerialException is an OSError
                    self._lost(str(exc))
                    return
                if not chunk:
                    self._lost("end of file")
                    return
                self._ingest(chunk)
        finally:
            stop.cancel()

    def _lost(self, why: str) -> None:
        self._link_losses += 1
        log.warning("uwb_link_lost", port=self._cfg.port, error=why)

    def _ingest(self, chunk: bytes) -> None:
        t = self._clock.now()
        self._bytes_rx += len(chunk)
        dec = self._decoder
        arrivals = self._arrivals
        frames = dec.feed(chunk)
        arrivals.append((dec.stats.bytes_in, t))
        if frames:
            self._deliver(frames, dec.frame_ends)
        if dec.pending_length:
            self._give_up_overdue(t)
        held = dec.buffered
        if not held:
            arrivals.clear()
            return
        first = dec.stats.bytes_in - held  # stream offset of the first held byte
        while arrivals[0][0] <= first:
            arrivals.popleft()

    def _arrival(self, end: int) -> float:
        """Read time of the chunk that brought the stream byte just before offset ``end``."""
        for past, t in self._arrivals:
            if end <= past:
                return t
        return self._arrivals[-1][1]

    def _deliver(self, frames: list[Any], ends: list[int]) -> None:
        arrivals = self._arrivals
        t = arrivals[-1][1]
        if len(arrivals) > 1 and ends[0] <= arrivals[-2][0]:  # some came in earlier reads
            stamps = [self._arrival(e) for e in ends]
        else:
            stamps = [t] * len(frames)
        self._frames_total += len(frames)
        self._last_frame_t = stamps[-1]
        rate = self._rate
        rate.append((t, len(frames)))
        while rate[0][0] < t - self._cfg.rate_window_s:  # bounded whether or not health() runs
            rate.popleft()
        on_frame = self._on_frame
        for ts, frame in zip(stamps, frames, strict=True):
            rx = ReceivedFrame(ts, frame)
            if on_frame is not None:
                on_frame(rx)
                continue
            if self._queue.full():
                self._queue.get_nowait()
                self._queue_dropped += 1
            self._queue.put_nowait(rx)

    def _give_up_overdue(self, t: float) -> None:
        """Skip held candidates whose declared rest is overdue at the line rate."""
        dec = self._decoder
        while length := dec.pending_length:
            t0 = self._arrival(dec.stats.bytes_in - dec.buffered + 1)
            if t - t0 <= length * self._byte_s + HOLD_SLACK_S:
                return
            log.warning(
                "uwb_candidate_stalled",
                port=self._cfg.port,
                declared_bytes=length,
                held_bytes=dec.buffered,
                waited_s=round(t - t0, 3),
            )
            frames = dec.skip_pending()
            if frames:
                self._deliver(frames, dec.frame_ends)

    async def frames(self) -> AsyncIterator[ReceivedFrame]:
        """Frames as they arrive (a bounded queue: the oldest are dropped if not consumed).

        Only for a driver built without ``on_frame`` (raises ``RuntimeError`` otherwise).
        """
        if self._on_frame is not None:
            raise RuntimeError("this driver delivers its frames to on_frame")
        while True:
            yield await self._queue.get()

    async def send(self, data: bytes) -> None:
        """Send ``data`` over the UWB data channel (framed per ``tx_framing``).

        Raises :class:`PayloadTooLargeError` above ``max_tx_bytes`` and :class:`LinkDownError`
        while no module is connected.
        """
        if len(data) > self._cfg.max_tx_bytes:
            raise PayloadTooLargeError(
                f"{len(data)} bytes of user data; the module takes {self._cfg.max_tx_bytes}"
            )
        writer = self._writer
        if writer is None:
            raise LinkDownError(f"no LinkTrack module on {self._cfg.port}")
        wire = encode_user_data(data, framing=self._cfg.tx_framing)
        writer.write(wire)
        try:
            await writer.drain()
        except (OSError, ConnectionError) as exc:
            raise LinkDownError(f"write to {self._cfg.port} failed: {exc}") from exc
        self._bytes_tx += len(wire)
        self._messages_tx += 1

    def health(self) -> LinkHealth:
        """Current figures; the frame rate counts frames of the last ``rate_window_s``."""
        now = self._clock.now()
        window = self._cfg.rate_window_s
        while self._rate and self._rate[0][0] < now - window:
            self._rate.popleft()
        return LinkHealth(
            port=self._cfg.port,
            connected=self.connected,
            frames_total=self._frames_total,
            frame_rate_hz=sum(n for _, n in self._rate) / window,
            last_frame_age_s=None if self._last_frame_t is None else now - self._last_frame_t,
            bytes_rx=self._bytes_rx,
            bytes_tx=self._bytes_tx,
            messages_tx=self._messages_tx,
            connects=self._connects,
            open_failures=self._open_failures,
            link_losses=self._link_losses,
            queue_dropped=self._queue_dropped,
            decoder=self._decoder.stats.snapshot(),
        )
