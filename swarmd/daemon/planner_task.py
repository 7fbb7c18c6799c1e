"""The planner task: GAP observation targets, re-planned as the formation moves.

In formation every drone plans from the *reference* (``r*``, ``v*`` at the current reference
time), which is identical on all drones, so all drones agree on the plan without talking. Outside
formation a drone plans from its own estimate of where everyone is (zero velocities); only its own
target matters then (camera pointing), the formation term being inactive.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import structlog
from numpy.typing import NDArray

from swarmd.config import SwarmConfig
from swarmd.config.schema import nominal_starts_ned
from swarmd.daemon.state import DroneState, PlanDatum
from swarmd.planning import AttentionPlan, plan_attention
from swarmd.runtime.clock import ticks
from swarmd.runtime.supervisor import TaskContext

log = structlog.get_logger(__name__)

#: ``plan_attention(positions, velocities, gamma1, gamma2)`` or a stand-in with its result
#: (:class:`~swarmd.planning.PlanCache`).
Planner = Callable[[NDArray[np.float64], NDArray[np.float64], float, float], AttentionPlan]


def nominal_positions_ned(cfg: SwarmConfig) -> NDArray[np.float64]:
    """The configured start positions raised to take-off altitude (common NED)."""
    pos = nominal_starts_ned(cfg)
    pos[:, 2] = -cfg.flight.takeoff_altitude_m
    return pos


class PlannerTask:
    """Publishes :class:`PlanDatum` every ``gap.replan_period_s`` (a new version on change)."""

    def __init__(
        self, cfg: SwarmConfig, state: DroneState, planner: Planner = plan_attention
    ) -> None:
        self.cfg = cfg
        self.state = state
        self.planner = planner
        self.version = 0
        self._targets: tuple[int, ...] | None = None
        self._nominal = nominal_positions_ned(cfg)

    def positions_velocities(self, now: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Positions and velocities (common NED) to plan from at ``now``."""
        n = self.cfg.n_drones
        phase = self.state.phase.value()
        if phase is not None and phase.phase == "formation" and phase.formation is not None:
            ref = phase.formation.reference.at(now - phase.formation.t0)
            return ref.pos_ned, ref.vel_ned
        pos = self._nominal.copy()
        est = self.state.estimate.value()
        vio = self.state.vio.value()
        frame = self.state.frame.value()
        if est is not None and vio is not None and frame is not None:
            own = frame.to_common(vio.pos_ned)
            rows = own + est.rel_pos_ned
            known = np.isfinite(rows).all(axis=1)
            pos[known] = rows[known]
        return pos, np.zeros((n, 3))

    def plan(self, now: float) -> PlanDatum:
        pos, vel = self.positions_velocities(now)
        plan = self.planner(pos, vel, self.cfg.gap.gamma1, self.cfg.gap.gamma2)
        if plan.targets != self._targets:
            self.version += 1
            self._targets = plan.targets
            log.info(
                "planner.new_plan",
                version=self.version,
                targets=plan.targets,
                cost=round(plan.cost, 4),
            )
        return PlanDatum(now, "planner", plan.targets, self.version, plan.cost)

    async def run(self, ctx: TaskContext) -> None:
        async for now in ticks(ctx.clock, self.cfg.gap.replan_period_s):
            ctx.beat()
            if ctx.stopping.is_set():
                return
            self.state.plan.publish(self.plan(now), now)
