"""``MavsdkAutopilot`` (the daemon's AutopilotPort on PX4) against a PX4-behaving vehicle process."""

from __future__ import annotations

import asyncio
import socket
import time
from collections.abc import Awaitable, Callable
from typing import TypeVar

import numpy as np
import pytest

from swarmd.control.config import SafetyConfig
from swarmd.daemon.ports import AutopilotError
from swarmd.flight.autopilot import MavsdkAutopilot
from swarmd.flight.config import FlightConfig
from swarmd.flight.errors import CommandDeniedError, LinkLostError
from swarmd.flight.link import LandedState, Px4Link
from swarmd.runtime.clock import MonotonicClock, wait_for
from swarmd.runtime.datums import Setpoint
from swarmd.sitl.px4 import port_in_use
from tests.sitl_fixtures import rig

CLOCK = MonotonicClock()
T = TypeVar("T")


async def test_autopilot_port_flies_a_short_offboard_hop() -> None:
    flight = FlightConfig(set_params=True, offboard_loss_timeout_s=0.5)
    params = {"COM_DISARM_LAND": 0.3, "COM_DISARM_PRFLT": 0.0, "MPC_LAND_SPEED": 1.5}
    async with rig(CLOCK, params) as r:
        ap = MavsdkAutopilot(flight, SafetyConfig(), r.vehicle.mavlink_url, CLOCK)
        await ap.connect()
        try:
            assert r.truth.latest is not None
            await CLOCK.sleep(0.3)
            problems = await ap.preflight_problems()
            assert any("local position" in p for p in problems)  # no VIO sent yet
            assert not any("COM_OBL_RC_ACT" in p for p in problems)  # connect() wrote it
            with pytest.raises(AutopilotError, match="arm"):
                await ap.arm()

            calls, late = 0, 0

            async def sent(call: Awaitable[None]) -> None:
                # As the daemon's streaming does, a call that MAVSDK answers after its deadline
                # (its core thread starved on a loaded machine) is counted and the next tick
                # goes on; latency is a benchmark's business (`swarmd bench px4`), not this test's.
                nonlocal calls, late
                calls += 1
                try:
                    await call
                except AutopilotError as exc:
                    if "no answer within" not in str(exc):
                        raise
                    late += 1

            async def tick(vel: tuple[float, float, float], seconds: float) -> None:
                for _ in range(round(seconds / 0.02)):
                    vio = r.vio.value()
                    if vio is not None:
                        await sent(ap.send_odometry(vio))
                    now = CLOCK.now()
                    await sent(
                        ap.send_setpoint(Setpoint(now, "test", np.array(vel), np.zeros(3), 0.0))
                    )
                    await CLOCK.sleep(0.02)

            await tick((0.0, 0.0, 0.0), 1.0)
            assert await ap.preflight_problems() == []
            await ap.arm()
            await tick((0.0, 0.0, 0.0), 0.3)
            await ap.start_offboard()
            await tick((0.0, 0.0, -1.0), 1.5)  # climb in OFFBOARD
            st = ap.status()
            assert st.offboard and st.armed and st.in_air and not st.landed
            assert r.truth.latest is not None and r.truth.latest["pos_ned"][2] < -1.0
            assert 20 <= ap.odometry_sent <= 0.02 * ap.setpoints_sent * 1.7 * 50
            assert late <= 0.05 * calls, f"{late} of {calls} calls answered late"
            await ap.land()
            await r.truth.wait_for(lambda s: not s["armed"], 8.0)
            # HEARTBEAT (armed) and EXTENDED_SYS_STATE (landed state; MAVSDK asks for 1 Hz) lag
            await ap.link.wait_for(
                lambda t: not t.armed and t.landed_state is LandedState.ON_GROUND, 2.5, "landed"
            )
            st = ap.status()
            assert st.landed and not st.armed and st.mode == "land"
            with pytest.raises(AutopilotError, match="not finite"):
                await ap.send_setpoint(
                    Setpoint(CLOCK.now(), "x", np.full(3, np.nan), np.zeros(3), 0.0)
                )
        finally:
            await ap.close()


async def test_connect_retries_never_stack_connections_on_one_port() -> None:
    """PX4 not booted yet: the flight task's deadline cuts connect() (a cancellation), or the
    wait for an autopilot times out (a failure). Each retry starts with the port free, so MAVSDK
    never holds two readers of it."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    link = Px4Link(FlightConfig(connect_timeout_s=0.5), f"udpin://127.0.0.1:{port}", CLOCK)
    try:
        for _ in range(2):
            with pytest.raises(TimeoutError):
                await wait_for(CLOCK, link.connect(), 0.3)  # cut: MAVSDK's add_any_connection
            # would bind the port a second time here if the cut attempt's connection were kept
            with pytest.raises(LinkLostError, match="no autopilot"):
                await link.connect()  # removed the cut one first, and its own on failing
            assert not port_in_use(port), "a failed connect left its connection behind"
    finally:
        await link.close()


class _SlowAckPx4:
    """The parts of ``Px4Link`` that ``MavsdkAutopilot`` commands use, shaped like MAVSDK's
    offboard plugin: ``start()`` waits ``ack_s`` for PX4's ACK (a lost first ACK: MAVSDK retries
    after 0.5 s) and is refused NO_SETPOINT_SET when a non-OFFBOARD heartbeat has reset the
    plugin since the last ``set_*()`` call (``offboard_impl.cpp``)."""

    def __init__(self, ack_s: float, heartbeat_resets: int = 0) -> None:
        self.ack_s, self.heartbeat_resets = ack_s, heartbeat_resets
        self.offboard = self
        self.setpoint_set = False
        self.released = 0
        self.starts = 0

    async def connect(self) -> None: ...

    async def close(self) -> None: ...

    async def get_param(self, name: str, is_int: bool) -> float:
        return 0.0

    async def call(self, make: Callable[[], Awaitable[T]], operation: str, **_: object) -> T:
        try:
            return await make()
        except CommandDeniedError:
            raise
        except Exception as exc:  # as Px4Link.call maps MAVSDK's errors
            raise CommandDeniedError(str(exc), operation=operation) from exc

    async def set_position_velocity_acceleration_ned(self, *_: object) -> None:
        self.setpoint_set = True

    async def start(self) -> None:
        self.starts += 1
        if self.heartbeat_resets:
            self.heartbeat_resets -= 1
            self.setpoint_set = False
        if not self.setpoint_set:
            raise CommandDeniedError("offboard start: NO_SETPOINT_SET", result="NO_SETPOINT_SET")
        await asyncio.sleep(self.ack_s)

    def release_offboard(self) -> None:
        self.released += 1


def _with_link(link: _SlowAckPx4, deadman_s: float = 0.3) -> MavsdkAutopilot:
    ap = MavsdkAutopilot(FlightConfig(deadman_s=deadman_s), SafetyConfig(), "fake://", CLOCK)
    ap.link = link  # type: ignore[assignment]
    return ap


HOVER = Setpoint(0.0, "test", np.zeros(3), np.zeros(3), 0.0)


async def test_the_deadman_waits_out_a_slow_offboard_ack_but_trips_on_a_stalled_loop() -> None:
    link = _SlowAckPx4(ack_s=1.0)
    ap = _with_link(link)
    await ap.connect()
    try:
        await ap.send_setpoint(HOVER)  # streaming: the deadman is armed
        await ap.start_offboard()  # 1 s waiting for the ACK, over three deadman timeouts
        assert link.released == 0, "the deadman released the plugin under start()"
        await ap.send_setpoint(HOVER)
        time.sleep(0.6)  # noqa: ASYNC251  (a stalled event loop: nothing on it runs)
        await asyncio.sleep(0.1)
        assert link.released == 1
    finally:
        await ap.close()


async def test_a_reconnect_gets_a_working_deadman() -> None:
    link = _SlowAckPx4(ack_s=0.0)
    ap = _with_link(link)
    await ap.connect()
    await ap.close()
    await ap.connect()  # a thread runs once: the old one cannot be started again
    try:
        await ap.send_setpoint(HOVER)
        time.sleep(0.6)  # noqa: ASYNC251  (the stall the deadman is for)
        await asyncio.sleep(0.1)
        assert link.released == 1
    finally:
        await ap.close()


async def test_offboard_start_refused_no_setpoint_set_resends_the_setpoint_and_succeeds() -> None:
    link = _SlowAckPx4(ack_s=0.0, heartbeat_resets=1)
    ap = _with_link(link, deadman_s=5.0)
    await ap.connect()
    try:
        await ap.send_setpoint(HOVER)
        sent = ap.setpoints_sent
        await ap.start_offboard()
        assert link.starts == 2 and ap.setpoints_sent == sent + 1
    finally:
        await ap.close()
