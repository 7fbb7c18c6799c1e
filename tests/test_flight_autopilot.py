"""``MavsdkAutopilot`` (the daemon's AutopilotPort on PX4) against a PX4-behaving vehicle process."""

from __future__ import annotations

from collections.abc import Awaitable

import numpy as np
import pytest

from swarmd.control.config import SafetyConfig
from swarmd.daemon.ports import AutopilotError
from swarmd.flight.autopilot import MavsdkAutopilot
from swarmd.flight.config import FlightConfig
from swarmd.flight.link import LandedState
from swarmd.runtime.clock import MonotonicClock
from swarmd.runtime.datums import Setpoint
from tests.sitl_fixtures import rig

CLOCK = MonotonicClock()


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
