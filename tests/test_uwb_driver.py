"""LinkTrack serial driver over a real pty pair: frames in, data out, unplug and reconnect."""

from __future__ import annotations

import asyncio
import contextlib
import os
import termios
from collections.abc import AsyncIterator, Callable, Iterator
from pathlib import Path

import pytest

import swarmd.config  # noqa: F401  (imports the config schema before the uwb section)
from swarmd.runtime.clock import MonotonicClock, VirtualClock
from swarmd.uwb import (
    DataNode,
    DropReason,
    LinkTrackNodeFrame0,
    LinkTrackNodeFrame3,
    LinkTrackRole,
    LinkTrackUserFrame1,
    RangeNode,
    decode_frame,
    encode_frame,
)
from swarmd.uwb.config import UwbConfig
from swarmd.uwb.driver import (
    ByteReader,
    ByteWriter,
    LinkDownError,
    LinkTrackDriver,
    PayloadTooLargeError,
    ReceivedFrame,
)

NODE = LinkTrackRole.NODE


def nf3(t_ms: int) -> LinkTrackNodeFrame3:
    nodes = (RangeNode(NODE, 1, 2.5, -85.0, -79.5), RangeNode(NODE, 2, 4.25, -90.0, -80.0))
    return LinkTrackNodeFrame3(NODE, 0, t_ms, t_ms, 4.95, nodes)


class PtyModule:
    """The module's end of a pty pair; ``port`` is a symlink the driver opens (like by-id)."""

    def __init__(self, port: Path) -> None:
        self.port = port
        self.master = -1
        self.slave = -1

    def plug(self) -> None:
        self.master, self.slave = os.openpty()
        os.set_blocking(self.master, False)
        self.port.symlink_to(os.ttyname(self.slave))

    def unplug(self) -> None:
        self.port.unlink()
        os.close(self.master)
        os.close(self.slave)
        self.master = self.slave = -1

    def write(self, data: bytes) -> None:
        os.write(self.master, data)

    async def read(self, n: int) -> bytes:
        """At least ``n`` bytes the host wrote (the caller bounds the wait)."""
        got = b""
        async with asyncio.timeout(3.0):
            while len(got) < n:
                try:
                    got += os.read(self.master, 4096)
                except BlockingIOError:
                    await asyncio.sleep(0.005)
        return got


@pytest.fixture
def module(tmp_path: Path) -> Iterator[PtyModule]:
    m = PtyModule(tmp_path / "ttyLinkTrack")
    m.plug()
    yield m
    if m.master >= 0:
        m.unplug()


async def until(pred: Callable[[], bool]) -> None:
    """Poll ``pred`` until it holds (3 s at most)."""
    async with asyncio.timeout(3.0):
        while not pred():  # noqa: ASYNC110  (the conditions are plain counters: poll them)
            await asyncio.sleep(0.005)


@contextlib.asynccontextmanager
async def running(driver: LinkTrackDriver) -> AsyncIterator[asyncio.Task[None]]:
    task = asyncio.create_task(driver.run())
    try:
        yield task
    finally:
        driver.stop()
        await asyncio.wait_for(task, 3.0)


def config(port: Path, **kw: object) -> UwbConfig:
    return UwbConfig(port=str(port), reconnect_initial_s=0.02, reconnect_max_s=0.08, **kw)  # type: ignore[arg-type]


async def test_frames_arrive_through_the_callback(module: PtyModule) -> None:
    got: list[ReceivedFrame] = []
    driver = LinkTrackDriver(config(module.port), MonotonicClock(), on_frame=got.append)
    async with running(driver):
        await until(lambda: driver.connected)
        frames = [nf3(1000 + 20 * k) for k in range(10)]
        wire = b"".join(encode_frame(f) for f in frames)
        size = len(wire) // 10
        # garbage inside the second frame: it is lost, every other frame arrives
        module.write(wire[: size + 1] + b"\x00\x55garbage" + wire[size + 1 :])
        await until(lambda: len(got) == 9)
        assert [rx.frame for rx in got] == [frames[0], *frames[2:]]
        assert got[0].t <= got[-1].t
        with pytest.raises(RuntimeError):
            await anext(driver.frames())
        health = driver.health()
        assert health.connected
        assert health.frames_total == 9
        assert health.frame_rate_hz == pytest.approx(9 / 2.0)  # all inside the 2 s window
        assert health.bytes_rx == len(wire) + 9
        assert health.decoder.dropped >= 1
        assert health.decoder.bytes_discarded == size + 9
        assert health.last_frame_age_s is not None and 0.0 <= health.last_frame_age_s < 1.0
        assert health.queue_dropped == 0


async def test_frames_arrive_through_the_iterator(module: PtyModule) -> None:
    driver = LinkTrackDriver(config(module.port), MonotonicClock())
    async with running(driver):
        await until(lambda: driver.connected)
        frames = [nf3(k) for k in range(3)]
        module.write(b"".join(encode_frame(f) for f in frames))
        it = driver.frames()
        got = [(await asyncio.wait_for(anext(it), 2.0)).frame for _ in range(3)]
        assert got == frames


async def test_send_writes_raw_user_data(module: PtyModule) -> None:
    driver = LinkTrackDriver(config(module.port), MonotonicClock())
    async with running(driver):
        await until(lambda: driver.connected)
        await driver.send(b"\x55\x02swarm-state")
        assert await module.read(13) == b"\x55\x02swarm-state"
        with pytest.raises(PayloadTooLargeError):
            await driver.send(bytes(225))
        assert driver.health().messages_tx == 1
        assert driver.health().bytes_tx == 13


async def test_send_user_frame1_framing(module: PtyModule) -> None:
    driver = LinkTrackDriver(config(module.port, tx_framing="user_frame1"), MonotonicClock())
    async with running(driver):
        await until(lambda: driver.connected)
        await driver.send(b"hello")
        wire = await module.read(16)
        assert decode_frame(wire) == LinkTrackUserFrame1(NODE, 0xFF, b"hello")


async def test_send_without_module_raises(tmp_path: Path) -> None:
    driver = LinkTrackDriver(config(tmp_path / "absent"), MonotonicClock())
    with pytest.raises(LinkDownError):
        await driver.send(b"x")


async def test_unplug_and_replug_reconnects(module: PtyModule) -> None:
    got: list[ReceivedFrame] = []
    driver = LinkTrackDriver(config(module.port), MonotonicClock(), on_frame=got.append)
    async with running(driver):
        await until(lambda: driver.connected)
        module.write(encode_frame(nf3(1)) + encode_frame(nf3(2))[:30])  # unplugged mid-frame
        await until(lambda: len(got) == 1)
        module.unplug()
        await until(lambda: not driver.connected)
        await until(lambda: driver.health().open_failures >= 3)
        with pytest.raises(LinkDownError):
            await driver.send(b"lost")
        module.plug()
        await until(lambda: driver.connected)
        data = LinkTrackNodeFrame0(NODE, 0, (DataNode(NODE, 3, b"peer state"),))
        module.write(encode_frame(data))
        await until(lambda: len(got) == 2)
        assert got[1].frame == data  # the stub of the cut frame did not glue onto it
        health = driver.health()
        assert health.connects == 2
        assert health.link_losses == 1
        assert health.open_failures >= 3
        # after the loss: initial delay, then doubling while the port is absent, capped
        delays = driver.backoff_delays
        assert delays[:4] == [0.02, 0.02, 0.04, 0.08]
        assert max(delays) == 0.08


class _AbsentPort:
    """An opener for a port that is not there (what pyserial raises for a missing device)."""

    def __init__(self) -> None:
        self.calls = 0

    async def __call__(self, port: str, baud: int) -> tuple[ByteReader, ByteWriter]:
        self.calls += 1
        raise FileNotFoundError(2, "No such file or directory", port)


async def test_backoff_doubles_to_the_cap_on_the_injected_clock() -> None:
    clock = VirtualClock()
    opener = _AbsentPort()
    cfg = UwbConfig(port="/dev/absent", reconnect_initial_s=0.1, reconnect_max_s=1.0)
    driver = LinkTrackDriver(cfg, clock, opener=opener)
    task = asyncio.create_task(driver.run())
    await clock.run_until(5.0)
    assert driver.backoff_delays[:6] == pytest.approx([0.1, 0.2, 0.4, 0.8, 1.0, 1.0])
    # opens at t = 0, 0.1, 0.3, 0.7, 1.5, 2.5, 3.5, 4.5
    assert opener.calls == 8
    assert driver.health().open_failures == 8
    driver.stop()
    await asyncio.wait_for(task, 1.0)


async def test_queue_keeps_the_newest_frames(module: PtyModule) -> None:
    driver = LinkTrackDriver(config(module.port, frame_queue_size=4), MonotonicClock())
    async with running(driver):
        await until(lambda: driver.connected)
        module.write(b"".join(encode_frame(nf3(k)) for k in range(10)))
        await until(lambda: driver.health().frames_total == 10)
        assert driver.health().queue_dropped == 6
        it = driver.frames()
        kept = [(await anext(it)).frame.local_time for _ in range(4)]
        assert kept == [6, 7, 8, 9]


# a plausible Node_Frame0 start claiming 4095 bytes (one 4079-byte data block): no check can tell
# it from a real long frame until its length has arrived, 1.6 s of Node_Frame3 at 50 Hz
STRAY_NF0 = bytes.fromhex("5502ff0f000000000000010001ef0f")


async def test_a_stalled_candidate_is_given_up_and_frames_keep_their_arrival_time(
    module: PtyModule,
) -> None:
    """Node_Frame3 at 50 Hz behind a stray header: the candidate is given up after its line
    time at 921600 baud (44 ms) plus the slack, and every frame carries the time it was read,
    not the time it was released (before: none came out for 1.6 s, then a burst stamped fresh)."""
    clock = MonotonicClock()
    got: list[tuple[float, ReceivedFrame]] = []  # (time delivered, frame)
    driver = LinkTrackDriver(
        config(module.port), clock, on_frame=lambda rx: got.append((clock.now(), rx))
    )
    written: list[float] = []
    async with running(driver):
        await until(lambda: driver.connected)
        module.write(STRAY_NF0)
        for k in range(15):
            written.append(clock.now())
            module.write(encode_frame(nf3(k)))
            await clock.sleep(0.02)
        await until(lambda: len(got) == 15)
        assert [rx.frame for _, rx in got] == [nf3(k) for k in range(15)]
        for (delivered, rx), w in zip(got, written, strict=True):
            assert w <= rx.t < w + 0.1  # read right after it was written
            assert rx.t <= delivered
        # held back at most the line time of 4095 bytes plus the slack (and a loaded machine)
        assert max(delivered - w for (delivered, _), w in zip(got, written, strict=True)) < 0.5
        assert max(delivered - rx.t for delivered, rx in got) > 0.04  # some were held back
        assert driver.health().decoder.drops[DropReason.STALLED] == 1


async def test_a_long_frame_at_line_rate_is_not_given_up(module: PtyModule) -> None:
    """A real 4 KB Node_Frame0 arriving in pieces within its line time is waited for."""
    got: list[ReceivedFrame] = []
    clock = MonotonicClock()
    driver = LinkTrackDriver(config(module.port), clock, on_frame=got.append)
    big = LinkTrackNodeFrame0(NODE, 1, (DataNode(NODE, 2, bytes(range(256)) * 15),))
    wire = encode_frame(big)
    async with running(driver):
        await until(lambda: driver.connected)
        for o in range(0, len(wire), 512):
            module.write(wire[o : o + 512])
            await clock.sleep(0.004)  # 512 bytes take 5.6 ms at 921600 baud
        module.write(encode_frame(nf3(1)))
        await until(lambda: len(got) == 2)
        assert [rx.frame for rx in got] == [big, nf3(1)]
        assert driver.health().decoder.drops[DropReason.STALLED] == 0


class _StreamingModule:
    """An in-memory LinkTrack streaming one Node_Frame3 every 20 ms of the virtual clock; the
    first ``fail_opens`` opens fail as a port vanishing mid-open does (``termios.error``)."""

    def __init__(self, clock: VirtualClock, fail_opens: int = 0) -> None:
        self.clock, self.fail_opens, self.k = clock, fail_opens, 0

    async def __call__(self, port: str, baud: int) -> tuple[ByteReader, ByteWriter]:
        if self.fail_opens:
            self.fail_opens -= 1
            raise termios.error(5, "Input/output error")
        return self, self  # type: ignore[return-value]

    async def read(self, n: int = -1) -> bytes:
        await self.clock.sleep(0.02)
        self.k += 1
        return encode_frame(nf3(self.k))

    def write(self, data: bytes) -> None: ...

    async def drain(self) -> None: ...

    def close(self) -> None: ...


async def test_a_port_failing_mid_open_is_retried_and_the_rate_window_stays_bounded() -> None:
    clock = VirtualClock()
    module = _StreamingModule(clock, fail_opens=2)
    cfg = UwbConfig(port="/dev/flaky", reconnect_initial_s=0.1, reconnect_max_s=1.0)
    driver = LinkTrackDriver(cfg, clock, opener=module, on_frame=lambda rx: None)
    task = asyncio.create_task(driver.run())
    await clock.run_until(600.0)  # ten minutes at 50 Hz, nobody asking for health()
    assert not task.done()
    assert driver._connects == 1 and driver._open_failures == 2
    frames = driver._frames_total
    assert frames >= 0.99 * 600 * 50
    # the frame-rate window holds rate_window_s of reads, not the whole flight
    assert len(driver._rate) <= cfg.rate_window_s / 0.02 + 2
    assert driver.health().frame_rate_hz == pytest.approx(50.0, rel=0.02)
    driver.stop()
    await clock.advance(0.1)
    await asyncio.wait_for(task, 1.0)
