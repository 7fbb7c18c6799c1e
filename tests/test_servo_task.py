"""Servo task: fixed-rate pointing on a simulated servo, health detection, encoder publishing."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from swarmd.runtime.clock import Clock, MonotonicClock, VirtualClock
from swarmd.runtime.datums import ServoReading
from swarmd.runtime.state import Topic
from swarmd.servo.bus import DynamixelBus
from swarmd.servo.control_table import servo_model
from swarmd.servo.driver import DynamixelServo
from swarmd.servo.link import SerialLink, SimulatedLink, open_serial_link
from swarmd.servo.pointing import PointingController, PointingInput
from swarmd.servo.simulated import PtyServoPort, SimulatedServo, codec_for
from swarmd.servo.task import ServoHealth, ServoStatus, ServoTask

RAD = math.radians


def _rel(bearing_deg: float) -> np.ndarray:
    b = RAD(bearing_deg)
    return np.array([[0.0, 0.0, 0.0], [3 * math.cos(b), 3 * math.sin(b), 0.0]])


def _task(
    sim: SimulatedServo,
    clock: Clock,
    link: SerialLink,
    bearing: list[float],
    *,
    mode: str = "active",
    timeout_s: float = 0.05,
    unresponsive_s: float = 0.5,
) -> tuple[ServoTask, Topic[ServoReading], Topic[ServoStatus]]:
    bus = DynamixelBus(link, codec_for(sim.model), clock, timeout_s=timeout_s, retries=1)
    servo = DynamixelServo(bus, sim.id, sim.model, ticks_ccw_from_above=True)
    ctrl = PointingController(
        min_rad=RAD(-150),
        max_rad=RAD(150),
        max_rate_rad_s=RAD(120),
        dwell_s=0.5,
        mode=mode,  # type: ignore[arg-type]
    )
    readings: Topic[ServoReading] = Topic("servo")
    status: Topic[ServoStatus] = Topic("servo_status")
    task = ServoTask(
        servo,
        ctrl,
        lambda t: PointingInput(1, 0.0, _rel(bearing[0])),
        clock,
        readings=readings,
        status=status,
        rate_hz=50.0,
        unresponsive_s=unresponsive_s,
    )
    return task, readings, status


async def test_points_at_the_target_in_virtual_time() -> None:
    clock = VirtualClock()
    sim = SimulatedServo(servo_model("x", 2), max_speed_rad_s=RAD(300))
    bearing = [-90.0]  # West: -90 deg in the body of a North-facing drone
    task, readings, status = _task(sim, clock, SimulatedLink(sim, clock), bearing)
    runner = asyncio.create_task(task.run())
    try:
        await clock.run_until(0.4)
        assert task.health is ServoHealth.OK
        mid = readings.value()
        assert mid is not None and mid.moving
        assert -RAD(48) < mid.angle_rad < -RAD(40)  # ~0.36 s at the 120 deg/s limit
        await clock.run_until(2.0)
        last = readings.value()
        assert last is not None
        assert last.angle_rad == pytest.approx(RAD(-90), abs=RAD(0.2))
        assert not last.moving
        assert sim.angle_rad() == pytest.approx(RAD(90), abs=RAD(0.2))  # horn up: ticks rise CCW
        assert sim.camera_angle_rad() == pytest.approx(RAD(-90), abs=RAD(0.2))
        assert readings.seq == pytest.approx(100, abs=2)  # 50 Hz
        assert sim.rate_rad_s() == pytest.approx(RAD(120), rel=0.01)  # profile velocity set
        bearing[0] = 170.0  # in the dead zone (150..210 deg): the camera waits at +150
        await clock.run_until(6.0)
        assert readings.value().angle_rad == pytest.approx(RAD(150), abs=RAD(0.2))  # type: ignore[union-attr]
        assert status.value() is not None and status.value().health is ServoHealth.OK  # type: ignore[union-attr]
        assert task.failures == 0
    finally:
        runner.cancel()
        await asyncio.gather(runner, return_exceptions=True)


async def test_hardware_fault_stops_goals_until_recovered() -> None:
    clock = VirtualClock()
    sim = SimulatedServo(servo_model("x", 2), max_speed_rad_s=RAD(300))
    task, readings, status = _task(sim, clock, SimulatedLink(sim, clock), [60.0])
    runner = asyncio.create_task(task.run())
    try:
        await clock.run_until(0.2)
        sim.inject_hardware_error(0x20)  # overload
        await clock.run_until(0.3)
        assert task.health is ServoHealth.HARDWARE_FAULT
        assert task.hardware_error == 0x20
        snap = status.value()
        assert snap is not None and snap.health is ServoHealth.HARDWARE_FAULT
        assert readings.value().hardware_error == 0x20  # type: ignore[union-attr]
        frozen = sim.goal_tick
        await clock.run_until(1.0)
        assert sim.goal_tick == frozen  # no more goals while faulted
        assert not sim.torque_on
        assert await task.recover()
        await clock.run_until(3.0)
        assert task.health is ServoHealth.OK
        assert sim.torque_on
        assert readings.value().angle_rad == pytest.approx(RAD(60), abs=RAD(0.2))  # type: ignore[union-attr]
    finally:
        runner.cancel()
        await asyncio.gather(runner, return_exceptions=True)


async def test_fixed_mode_holds_the_mount_angle() -> None:
    clock = VirtualClock()
    sim = SimulatedServo(servo_model("ax", 1), start_tick=700, max_speed_rad_s=RAD(300))
    task, readings, _ = _task(sim, clock, SimulatedLink(sim, clock), [90.0], mode="fixed")
    runner = asyncio.create_task(task.run())
    try:
        await clock.run_until(3.0)
        assert readings.value().angle_rad == pytest.approx(0.0, abs=sim.model.rad_per_tick)  # type: ignore[union-attr]
        assert sim.goal_tick == 512
    finally:
        runner.cancel()
        await asyncio.gather(runner, return_exceptions=True)


async def test_unresponsive_servo_is_detected_and_reinitialised_over_a_pty() -> None:
    clock = MonotonicClock()
    sim = SimulatedServo(servo_model("x", 2), max_speed_rad_s=RAD(300))
    port = PtyServoPort(sim, clock.now)
    port.start()
    link = await open_serial_link(port.slave_path, 1_000_000)
    task, readings, status = _task(sim, clock, link, [30.0], timeout_s=0.01, unresponsive_s=0.1)
    runner = asyncio.create_task(task.run())
    try:
        await asyncio.sleep(0.3)
        assert task.health is ServoHealth.OK
        n_ok = readings.seq
        assert n_ok >= 5
        sim.muted = True
        sim.inject_hardware_error(0)  # no-op fault bits, but torque drops (a power blip)
        await asyncio.sleep(0.3)
        assert task.health is ServoHealth.UNRESPONSIVE
        assert task.failures >= 2
        snap = status.value()
        assert snap is not None and snap.health is ServoHealth.UNRESPONSIVE
        assert readings.seq <= n_ok + 6
        sim.muted = False
        await asyncio.sleep(0.3)
        assert task.health is ServoHealth.OK
        assert sim.torque_on  # re-initialised after it came back
        assert readings.seq > n_ok + 5
    finally:
        runner.cancel()
        await asyncio.gather(runner, return_exceptions=True)
        await asyncio.gather(runner, return_exceptions=True)
        await link.close()
        port.close()


async def test_servo_faulted_at_start_is_a_fault_not_unresponsive() -> None:
    clock = VirtualClock()
    sim = SimulatedServo(servo_model("x", 2))
    sim.inject_hardware_error(0x01)  # input voltage
    task, readings, status = _task(sim, clock, SimulatedLink(sim, clock), [60.0])
    runner = asyncio.create_task(task.run())
    try:
        await clock.run_until(2.0)
        assert task.health is ServoHealth.HARDWARE_FAULT
        assert task.hardware_error == 0x01
        assert readings.value().hardware_error == 0x01  # type: ignore[union-attr]
        assert not sim.torque_on
        snap = status.value()
        assert snap is not None and snap.health is ServoHealth.HARDWARE_FAULT
        assert snap.detail.endswith("(input voltage)")
    finally:
        runner.cancel()
        await asyncio.gather(runner, return_exceptions=True)


async def test_a_failing_source_holds_the_goal_and_is_counted() -> None:
    clock = VirtualClock()
    sim = SimulatedServo(servo_model("x", 2), max_speed_rad_s=RAD(300))
    task, readings, _ = _task(sim, clock, SimulatedLink(sim, clock), [45.0])

    def broken(t: float) -> PointingInput | None:
        if t > 1.0:
            raise ValueError("estimate row is forged")
        return PointingInput(1, 0.0, _rel(45.0))

    task.source = broken
    runner = asyncio.create_task(task.run())
    try:
        await clock.run_until(2.0)
        assert task.source_errors == pytest.approx(50, abs=2)
        assert task.health is ServoHealth.OK
        assert readings.value().angle_rad == pytest.approx(RAD(45), abs=RAD(0.2))  # type: ignore[union-attr]
    finally:
        runner.cancel()
        await asyncio.gather(runner, return_exceptions=True)


class _LossyLink(SimulatedLink):
    """Every other reply is lost on the wire: the bus retries after its timeout."""

    def __init__(self, servo: SimulatedServo, clock: Clock) -> None:
        super().__init__(servo, clock)
        self.sends = 0
        self.answered_at: list[float] = []  # when the servo sampled for an answer that arrived

    async def send(self, data: bytes) -> None:
        self.sends += 1
        if self.sends % 2:
            return  # lost
        self.answered_at.append(self._clock.now())
        await super().send(data)


async def test_a_reading_after_a_retry_is_stamped_when_the_servo_sampled_it() -> None:
    """Stamped around the whole call it would be half a timeout early: 6 deg at 240 deg/s."""
    clock = VirtualClock()
    sim = SimulatedServo(servo_model("x", 2), servo_id=1)
    link = _LossyLink(sim, clock)
    task, readings, _ = _task(sim, clock, link, [30.0])
    runner = asyncio.create_task(task.run())
    await clock.run_until(1.0)
    runner.cancel()
    await asyncio.gather(runner, return_exceptions=True)
    reading = readings.value()
    assert reading is not None
    assert min(abs(reading.t - t) for t in link.answered_at) < 1e-9
