"""The odometry task: own VIO to PX4 as external-vision odometry, on its own tick.

PX4's EKF2 stops fusing external vision once no sample arrived for ``2 * EV_MAX_INTERVAL``
(0.4 s). The flight task may wait seconds for a PX4 command (arm, OFFBOARD, land: one lost
COMMAND_ACK costs MAVSDK's 0.5 s retry), so the odometry cannot ride on its tick: this task sends
every ``1 / odometry_rate_hz`` whatever else waits, and keeps running through a stop's landing
(the supervisor's drain). Only usable VIO (:func:`~swarmd.runtime.state.usable_vio`: fresh, not
``LOST``, finite) is sent; with ``vio.backend = "px4"`` PX4 has its own odometry and the daemon
does not declare this task.
"""

from __future__ import annotations

import structlog

from swarmd.config import SwarmConfig
from swarmd.daemon.ports import AutopilotError, AutopilotPort
from swarmd.daemon.state import DroneState
from swarmd.runtime.clock import ticks
from swarmd.runtime.state import usable_vio
from swarmd.runtime.supervisor import TaskContext

log = structlog.get_logger(__name__)


class OdometryTask:
    """See the module docstring; :meth:`run` is the supervised task."""

    def __init__(self, cfg: SwarmConfig, state: DroneState, autopilot: AutopilotPort) -> None:
        self.cfg, self.state, self.autopilot = cfg, state, autopilot
        self.failing = False  # the last send failed (logged once per outage, not per sample)

    async def step(self, now: float) -> None:
        vio = usable_vio(self.state.vio, now, self.cfg.safety.vio_timeout_s)
        if vio is None or not self.autopilot.status().connected:
            return
        try:
            await self.autopilot.send_odometry(vio)
        except AutopilotError as exc:
            if not self.failing:
                log.warning("odometry.send_failed", error=str(exc))
            self.failing = True
            return
        if self.failing:
            log.info("odometry.send_recovered")
        self.failing = False

    async def run(self, ctx: TaskContext) -> None:
        async for now in ticks(ctx.clock, 1.0 / self.cfg.flight.odometry_rate_hz):
            ctx.beat()
            if ctx.stopping.is_set():
                return
            await self.step(now)
