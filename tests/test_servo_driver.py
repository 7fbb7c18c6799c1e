"""Async Dynamixel driver against the simulated servo on a real pty (pyserial-asyncio)."""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import tty
from collections.abc import AsyncIterator
from pathlib import Path

import pytest

from swarmd.config import load_config
from swarmd.config.schema import ServoConfig, VisionConfig
from swarmd.daemon.drivers import LazyServo
from swarmd.runtime.clock import MonotonicClock, VirtualClock
from swarmd.servo import protocol2
from swarmd.servo.bus import DynamixelBus
from swarmd.servo.control_table import servo_model
from swarmd.servo.driver import DynamixelServo, open_servo
from swarmd.servo.errors import (
    ServoCrcError,
    ServoHardwareError,
    ServoLinkError,
    ServoProtocolError,
    ServoStatusError,
    ServoTimeoutError,
)
from swarmd.servo.link import SimulatedLink, open_serial_link
from swarmd.servo.packets import StatusPacket
from swarmd.servo.simulated import PtyServoPort, SimulatedServo, codec_for

from .conftest import REPO

RAD = math.radians


async def _servo_on_pty(
    family: str, protocol: int, *, timeout_s: float = 0.05, retries: int = 2
) -> tuple[DynamixelServo, SimulatedServo, PtyServoPort]:
    clock = MonotonicClock()
    model = servo_model(family, protocol)  # type: ignore[arg-type]
    sim = SimulatedServo(model, servo_id=3, max_speed_rad_s=20.0)
    port = PtyServoPort(sim, clock.now)
    port.start()
    link = await open_serial_link(port.slave_path, 1_000_000)
    bus = DynamixelBus(link, codec_for(model), clock, timeout_s=timeout_s, retries=retries)
    return DynamixelServo(bus, 3, model, ticks_ccw_from_above=True), sim, port


@pytest.fixture
async def x_servo() -> AsyncIterator[tuple[DynamixelServo, SimulatedServo]]:
    servo, sim, port = await _servo_on_pty("x", 2)
    yield servo, sim
    await servo.bus.close()
    port.close()


@pytest.mark.parametrize(("family", "protocol", "number"), [("x", 2, 1030), ("ax", 1, 12)])
async def test_move_and_read_back_over_a_pty(family: str, protocol: int, number: int) -> None:
    servo, sim, port = await _servo_on_pty(family, protocol)
    try:
        assert await servo.ping() == number
        await servo.set_rate_limit(RAD(240))
        assert sim.rate_rad_s() == pytest.approx(RAD(240), rel=0.01)
        await servo.set_torque(True)
        assert sim.torque_on
        await servo.set_goal_rad(RAD(30))
        # Horn up: +30 deg (clockwise from above) is a falling tick count.
        assert sim.goal_tick < model_center(sim)
        first = await servo.read_state()
        assert first.moving
        for _ in range(200):
            state = await servo.read_state()
            if not state.moving:
                break
            await asyncio.sleep(0.01)
        assert not state.moving
        assert state.hardware_error == 0
        assert state.angle_rad == pytest.approx(RAD(30), abs=sim.model.rad_per_tick)
        assert await servo.read_angle_rad() == pytest.approx(state.angle_rad)
        assert servo.bus.health.ok >= 6
        assert servo.bus.health.timeouts == 0
    finally:
        await servo.bus.close()
        port.close()


def model_center(sim: SimulatedServo) -> int:
    return sim.model.center_tick


async def test_timeout_then_retry_and_typed_timeout(
    x_servo: tuple[DynamixelServo, SimulatedServo],
) -> None:
    servo, sim = x_servo
    sim.muted = True
    with pytest.raises(ServoTimeoutError, match="no reply within 50 ms"):
        await servo.read_angle_rad()
    h = servo.bus.health
    assert (h.timeouts, h.tries, h.failed) == (3, 3, 1)
    sim.muted = False
    assert await servo.ping() == 1030


async def test_crc_errors_are_retried_then_typed(
    x_servo: tuple[DynamixelServo, SimulatedServo],
) -> None:
    servo, sim = x_servo
    sim.corrupt_replies = 1
    assert await servo.read_angle_rad() == pytest.approx(0.0)  # second try succeeds
    assert servo.bus.health.crc_errors == 1
    sim.corrupt_replies = 3
    with pytest.raises(ServoCrcError):
        await servo.read_angle_rad()
    assert servo.bus.health.crc_errors == 4


async def test_status_error_is_not_retried(x_servo: tuple[DynamixelServo, SimulatedServo]) -> None:
    servo, _ = x_servo
    with pytest.raises(ServoStatusError, match="access error") as info:
        await servo.bus.read(3, 250, 10)  # beyond the control table
    assert info.value.error == 7
    assert servo.bus.health.tries == 1
    with pytest.raises(ValueError, match="outside"):
        await servo.set_goal_rad(RAD(190))


async def test_hardware_error_is_reported_and_cleared_by_reboot(
    x_servo: tuple[DynamixelServo, SimulatedServo],
) -> None:
    servo, sim = x_servo
    await servo.set_torque(True)
    sim.inject_hardware_error(0x04)  # overheating
    state = await servo.read_state()
    assert state.hardware_error == 0x04
    with pytest.raises(ServoHardwareError, match="overheating") as info:
        await servo.set_goal_rad(RAD(10))
    assert info.value.hardware_error == 0x04
    assert await servo.read_hardware_error() == 0x04
    await servo.reboot()
    assert (await servo.read_state()).hardware_error == 0
    await servo.set_torque(True)
    assert sim.torque_on


class ScriptedLink:
    """A bus whose 'servo' always answers with the given wire bytes (malformed-servo cases)."""

    def __init__(self, reply: bytes) -> None:
        self.reply = reply
        self._rx = asyncio.Queue[bytes]()

    async def send(self, data: bytes) -> None:
        if self.reply:
            self._rx.put_nowait(self.reply)

    async def receive(self) -> bytes:
        return await self._rx.get()

    async def close(self) -> None:
        pass


@pytest.mark.parametrize(
    ("reply", "counter"),
    [
        (StatusPacket(3, 0, b"\x01"), "protocol_errors"),  # 1 byte for a 4-byte read
        (StatusPacket(4, 0, b"\x00\x00\x00\x00"), "timeouts"),  # another servo's id
    ],
)
async def test_malformed_replies_are_retried_and_typed(reply: StatusPacket, counter: str) -> None:
    clock = MonotonicClock()
    link = ScriptedLink(protocol2.encode_status(reply))
    bus = DynamixelBus(link, protocol2.Protocol2(), clock, timeout_s=0.01, retries=2)
    servo = DynamixelServo(bus, 3, servo_model("x", 2), ticks_ccw_from_above=True)
    with pytest.raises(ServoProtocolError if counter == "protocol_errors" else ServoTimeoutError):
        await servo.read_angle_rad()
    assert getattr(bus.health, counter) == 3
    assert bus.health.protocol_errors == 3  # wrong length or wrong id: each counted
    assert bus.health.failed == 1


async def test_reboot_needs_protocol_2() -> None:
    ax, _, port = await _servo_on_pty("ax", 1)
    try:
        with pytest.raises(ServoProtocolError, match=r"REBOOT needs protocol 2\.0"):
            await ax.reboot()
    finally:
        await ax.bus.close()
        port.close()


async def test_lost_port_is_a_link_error() -> None:
    servo, _, port = await _servo_on_pty("x", 2)
    try:
        assert await servo.ping() == 1030
        port.close()  # the adapter disappears
        with pytest.raises(ServoLinkError, match="Input/output error"):
            await servo.ping()
    finally:
        await servo.bus.close()


async def test_open_servo_checks_the_range_against_the_model() -> None:
    clock = MonotonicClock()
    cfg = VisionConfig(servo_protocol=1, servo_port="/dev/null")
    sim = SimulatedServo(servo_model("ax", 1))
    servo = await open_servo(ServoConfig(model="ax"), cfg, clock, link=SimulatedLink(sim, clock))
    assert servo.model.name == "ax/1.0"
    with pytest.raises(ServoProtocolError, match="exceeds"):
        await open_servo(
            ServoConfig(model="ax", min_deg=-170, max_deg=130),
            cfg,
            clock,
            link=SimulatedLink(sim, clock),
        )
    with pytest.raises(ValueError, match=r"protocol 1\.0 only"):
        await open_servo(
            ServoConfig(model="ax"), VisionConfig(), clock, link=SimulatedLink(sim, clock)
        )


class _CounterServoPty:
    """A protocol-2.0 'servo' on the master side of a pty: the n-th instruction is answered with
    the 4-byte value ``1000 * n``; the replies to the instructions in ``late`` come ``delay_s``
    after the instruction (past the bus timeout), the others at once."""

    def __init__(self, late: set[int], delay_s: float) -> None:
        self.master_fd, self._slave_fd = os.openpty()
        tty.setraw(self._slave_fd)
        self.slave_path = os.ttyname(self._slave_fd)
        self.late, self.delay_s, self.n = late, delay_s, 0
        self._timers: list[asyncio.TimerHandle] = []
        self._framer = protocol2.Protocol2().framer()
        self._loop = asyncio.get_running_loop()
        os.set_blocking(self.master_fd, False)
        self._loop.add_reader(self.master_fd, self._on_readable)

    def _on_readable(self) -> None:
        with contextlib.suppress(OSError):
            self._framer.feed(os.read(self.master_fd, 4096))
        while self._framer.next_instruction() is not None:
            self.n += 1
            reply = protocol2.encode_status(
                StatusPacket(3, 0, (1000 * self.n).to_bytes(4, "little"))
            )
            if self.n in self.late:
                self._timers.append(
                    self._loop.call_later(self.delay_s, os.write, self.master_fd, reply)
                )
            else:
                os.write(self.master_fd, reply)

    def close(self) -> None:
        for timer in self._timers:
            timer.cancel()
        self._loop.remove_reader(self.master_fd)
        for fd in (self.master_fd, self._slave_fd):
            with contextlib.suppress(OSError):
                os.close(fd)


async def test_a_late_reply_is_dropped_not_taken_by_the_next_read_over_a_pty() -> None:
    """One reply 200 ms late (timeout 50 ms): every read returns the reply to its own instruction
    (before the fix the bus stayed one reply behind for good: read k returned reply k-1)."""
    clock = MonotonicClock()
    servo = _CounterServoPty(late={1}, delay_s=0.2)
    link = await open_serial_link(servo.slave_path, 1_000_000)
    bus = DynamixelBus(link, protocol2.Protocol2(), clock, timeout_s=0.05, retries=2)
    try:
        for _ in range(4):
            value = int.from_bytes((await bus.read(3, 132, 4)).params, "little")
            # the latest: the old bus returned reply k-1 from the reader before the servo saw k
            assert value == 1000 * servo.n
            await clock.sleep(0.25)  # the late reply lands between the first two reads
        assert servo.n == 5  # the first read was retried once
        h = bus.health
        assert (h.timeouts, h.ok, h.failed) == (1, 4, 0)
        assert h.stale_bytes == len(protocol2.encode_status(StatusPacket(3, 0, bytes(4))))
    finally:
        await bus.close()
        servo.close()


async def test_input_pending_before_a_send_is_dropped_over_a_pty() -> None:
    """Bytes that sit in the port before a transaction (an unsolicited, well-formed status of the
    addressed servo) are dropped, not taken as the reply."""
    clock = MonotonicClock()
    servo = _CounterServoPty(late=set(), delay_s=0.0)
    link = await open_serial_link(servo.slave_path, 1_000_000)
    bus = DynamixelBus(link, protocol2.Protocol2(), clock, timeout_s=0.05, retries=0)
    try:
        assert (await bus.read(3, 132, 4)).params == (1000).to_bytes(4, "little")
        stray = protocol2.encode_status(StatusPacket(3, 0, (7).to_bytes(4, "little")))
        os.write(servo.master_fd, stray)
        await clock.sleep(0.01)  # into the OS buffer or the stream reader
        assert (await bus.read(3, 132, 4)).params == (2000).to_bytes(4, "little")
        assert bus.health.stale_bytes == len(stray)
    finally:
        await bus.close()
        servo.close()


class _LateSimulatedLink(SimulatedLink):
    """:class:`SimulatedLink` whose replies to the sends in ``late`` arrive ``delay_s`` later."""

    def __init__(self, servo: SimulatedServo, clock: VirtualClock, late: set[int]) -> None:
        super().__init__(servo, clock)
        self._vclock, self.late, self.sends = clock, late, 0
        self._pending: set[asyncio.Task[None]] = set()

    async def send(self, data: bytes) -> None:
        self.sends += 1
        if self.sends not in self.late:
            await super().send(data)
            return
        reply = self.servo.handle(data, self._vclock.now())

        async def deliver() -> None:
            await self._vclock.sleep(0.07)
            self._rx += reply
            self._ready.set()

        task = asyncio.create_task(deliver())
        self._pending.add(task)
        task.add_done_callback(self._pending.discard)


async def test_a_late_reply_on_the_simulated_link_does_not_shift_later_reads() -> None:
    clock = VirtualClock()
    sim = SimulatedServo(servo_model("x", 2), servo_id=3, max_speed_rad_s=20.0)
    link = _LateSimulatedLink(sim, clock, late={3})  # the first read_state
    bus = DynamixelBus(link, protocol2.Protocol2(), clock, timeout_s=0.05, retries=2)
    servo = DynamixelServo(bus, 3, sim.model, ticks_ccw_from_above=True)
    runner = asyncio.create_task(clock.run_until(10.0))
    try:
        await servo.set_torque(True)
        for k in range(6):
            goal = RAD(10.0 * k - 20.0)
            await servo.set_goal_rad(goal)
            await clock.sleep(0.5)  # the shaft settles; a late reply lands meanwhile
            assert (await servo.read_state()).angle_rad == pytest.approx(goal, abs=0.01)
        assert bus.health.timeouts == 1 and bus.health.stale_bytes > 0
    finally:
        runner.cancel()


async def test_an_adapter_unplugged_while_idle_reconnects_with_typed_errors(
    tmp_path: Path,
) -> None:
    """pyserial-asyncio closes the port when its reader sees the hang-up: the next transaction
    is a ServoLinkError (not a TypeError from the closed port), and the re-plugged adapter is
    opened again."""
    clock = MonotonicClock()
    cfg = load_config(REPO / "configs" / "circle4.toml")
    dev = tmp_path / "ttyServo"
    cfg = cfg.model_copy(update={"vision": cfg.vision.model_copy(update={"servo_port": str(dev)})})
    model = servo_model(cfg.drone(0).servo.model, cfg.vision.servo_protocol)

    def plug() -> PtyServoPort:
        port = PtyServoPort(SimulatedServo(model, servo_id=cfg.drone(0).servo.id), clock.now)
        dev.unlink(missing_ok=True)
        dev.symlink_to(port.slave_path)
        port.start()
        return port

    port = plug()
    lazy = LazyServo(cfg, 0, clock, retry_s=0.1)
    try:
        assert isinstance(await lazy.ping(), int)
        port.close()  # unplugged while idle
        await asyncio.sleep(0.05)
        port = plug()
        errors: list[BaseException] = []
        state = None
        for _ in range(20):
            try:
                state = await lazy.read_state()
                break
            except Exception as exc:
                errors.append(exc)
                await asyncio.sleep(0.05)
        assert errors, "the unplug went unnoticed"
        assert all(isinstance(e, ServoLinkError) for e in errors), errors
        assert state is not None and math.isfinite(state.angle_rad)
    finally:
        await lazy.close()
        port.close()


async def test_an_absent_servo_port_is_named_in_every_retry(tmp_path: Path) -> None:
    cfg = load_config(REPO / "configs" / "circle4.toml")
    dev = tmp_path / "ttyNoServo"
    cfg = cfg.model_copy(update={"vision": cfg.vision.model_copy(update={"servo_port": str(dev)})})
    lazy = LazyServo(cfg, 0, MonotonicClock(), retry_s=10.0)
    for _ in range(2):  # the open, then a call inside the retry interval
        with pytest.raises(ServoLinkError, match=f"cannot open servo port {dev}"):
            await lazy.ping()
