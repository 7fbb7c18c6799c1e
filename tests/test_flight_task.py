"""The flight task against the simulator's PX4-like autopilot, in virtual time.

A real vehicle model flies; VIO is its truth; the controller task produces the setpoints.
Each failsafe path of the flight task is driven here: stale controller output, lost own VIO,
and the normal take-off / hold / land sequence with its refusals.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from dataclasses import dataclass

import numpy as np
import pytest

from swarmd.config import SwarmConfig, load_config
from swarmd.daemon.controller_task import ControllerTask
from swarmd.daemon.flight_task import FlightTask, InternalEvent
from swarmd.daemon.state import DroneState, FrameOffset, OperatorAck, OperatorRequest
from swarmd.flight.phases import Event, Phase
from swarmd.runtime.clock import VirtualClock, ticks
from swarmd.runtime.datums import VioSample
from swarmd.runtime.supervisor import Supervisor, TaskContext, TaskSpec
from swarmd.sim.autopilot import SimAutopilot
from swarmd.sim.vehicle import VehicleModel

from .conftest import REPO


@dataclass
class Rig:
    clock: VirtualClock
    state: DroneState
    flight: FlightTask
    autopilot: SimAutopilot
    vehicle: VehicleModel
    events: asyncio.Queue[InternalEvent]
    stop: asyncio.Event
    tasks: list[asyncio.Task[None]]
    vio_on: list[bool]
    controller_on: list[bool]

    async def command(self, name: str, cid: int) -> OperatorAck:
        self.state.commands.put_nowait(OperatorRequest(self.clock.now(), "test", cid, name))
        await self.clock.advance(0.05)
        return self.state.acks.get_nowait()

    def phase(self) -> Phase:
        return self.flight.phase


@pytest.fixture
def cfg() -> SwarmConfig:
    return load_config(REPO / "configs" / "circle4.toml")


@pytest.fixture
async def rig(cfg: SwarmConfig) -> AsyncIterator[Rig]:
    clock = VirtualClock()
    state = DroneState(0, cfg.n_drones)
    vehicle = VehicleModel(start_ned=(0.0, 0.0, 0.0))
    autopilot = SimAutopilot(vehicle, clock)
    events: asyncio.Queue[InternalEvent] = asyncio.Queue()
    flight = FlightTask(cfg, state, autopilot, events)
    controller = ControllerTask(cfg, state, events)
    stop = asyncio.Event()
    state.frame.publish(FrameOffset(0.0, "test", np.zeros(3)), 0.0)
    vio_on = [True]
    controller_on = [True]

    async def world() -> None:
        async for now in ticks(clock, 0.01):
            autopilot.tick()
            vehicle.step(0.01)
            s = vehicle.state
            if vio_on[0] and round(now * 100) % 2 == 0:
                state.vio.publish(
                    VioSample(now, "truth", s.pos_ned.copy(), s.vel_ned.copy(), yaw_rad=s.yaw_rad),
                    now,
                )

    async def control() -> None:
        async for now in ticks(clock, 0.02):
            if controller_on[0]:
                controller.step(now)

    ctx = TaskContext("flight", clock, stop)
    tasks = [
        asyncio.create_task(world()),
        asyncio.create_task(control()),
        asyncio.create_task(flight.run(ctx)),
    ]
    r = Rig(clock, state, flight, autopilot, vehicle, events, stop, tasks, vio_on, controller_on)
    yield r
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)


async def _airborne(rig: Rig) -> None:
    await rig.clock.advance(0.2)
    assert rig.phase() == Phase.INITIALIZING  # VIO and PX4 up: initialization starts by itself
    rig.events.put_nowait(InternalEvent(Event.INIT_DONE, "test"))
    await rig.clock.advance(0.1)
    assert rig.phase() == Phase.READY
    ack = await rig.command("takeoff", 1)
    assert ack.accepted, ack.reason
    await rig.clock.advance(8.0)
    assert rig.phase() == Phase.HOLD
    assert rig.autopilot.mode == "offboard"
    assert rig.vehicle.state.pos_ned[2] == pytest.approx(-1.0, abs=0.12)


async def test_takeoff_refused_before_initialization(rig: Rig) -> None:
    await rig.clock.advance(0.2)
    ack = await rig.command("takeoff", 7)
    assert not ack.accepted
    assert ack.code == "bad_phase"
    assert "not allowed in initializing" in ack.reason
    assert not rig.vehicle.state.armed


async def test_takeoff_hold_land(rig: Rig) -> None:
    await _airborne(rig)
    # offboard was requested only after > 1 s of streaming (the autopilot enforces it)
    assert not rig.autopilot.failsafes
    ack = await rig.command("land", 2)
    assert ack.accepted
    await rig.clock.advance(4.0)
    assert rig.phase() == Phase.LANDED
    assert not rig.vehicle.state.armed


async def test_stale_controller_holds_then_lands(rig: Rig) -> None:
    await _airborne(rig)
    before = rig.vehicle.state.pos_ned.copy()
    rig.controller_on[0] = False
    await rig.clock.advance(0.5)
    assert rig.phase() == Phase.FAILSAFE
    assert "controller output stale" in rig.flight.machine.failsafe_reason
    await rig.clock.advance(3.0)  # holding: the flight task streams its own hold setpoints
    assert np.linalg.norm(rig.vehicle.state.pos_ned - before) < 0.15
    assert rig.autopilot.mode == "offboard"  # no offboard loss: swarmd kept streaming
    await rig.clock.advance(2.5)  # hold_before_land_s = 5 s
    assert rig.phase() == Phase.LANDING
    await rig.clock.advance(4.0)
    assert rig.phase() == Phase.LANDED


async def test_own_vio_loss_is_a_failsafe(rig: Rig) -> None:
    await _airborne(rig)
    rig.vio_on[0] = False
    await rig.clock.advance(0.5)
    assert rig.phase() == Phase.FAILSAFE
    assert "own VIO stale" in rig.flight.machine.failsafe_reason
    v = rig.vehicle.state.vel_ned
    assert np.linalg.norm(v) < 0.3  # zero-velocity hold without a position


async def test_failsafe_refuses_all_but_land(rig: Rig) -> None:
    await _airborne(rig)
    rig.controller_on[0] = False
    await rig.clock.advance(0.5)
    ack = await rig.command("formation_start", 3)
    assert not ack.accepted
    assert "only land is accepted" in ack.reason
    ack = await rig.command("land", 4)
    assert ack.accepted


class _SilentPx4(SimAutopilot):
    """PX4 that never answers the connection."""

    async def connect(self) -> None:
        await asyncio.get_running_loop().create_future()


async def test_a_stop_while_connecting_to_px4_does_not_wait_for_the_grace(
    cfg: SwarmConfig,
) -> None:
    clock = VirtualClock()
    state = DroneState(0, cfg.n_drones)
    autopilot = _SilentPx4(VehicleModel(start_ned=(0.0, 0.0, 0.0)), clock)
    flight = FlightTask(cfg, state, autopilot, asyncio.Queue())
    sup = Supervisor(clock, graceful_s=1.0, shutdown_s=2.0)
    sup.add(TaskSpec("flight", flight.run))
    runner = asyncio.create_task(sup.run())
    await clock.run_until(1.0)  # connect_timeout_s is longer: still connecting
    sup.request_stop()
    await clock.run_until(1.1)
    assert runner.done() and runner.result() == 0  # stopped within one supervisor check
    assert sup.faults == []
