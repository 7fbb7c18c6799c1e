"""The planner task: GAP observation targets, re-planned as the formation moves.

In formation every drone plans from the *reference*, which is identical on all drones, so all
drones agree on the plan without talking. They also agree on *when* it changes: the formation's
time zero ``t0`` is common (the operator's start time, see :mod:`swarmd.comms.operator`), and
the planner runs on the grid ``t0 + k T`` (``T = gap.replan_period_s``), planning from the
reference at the slot's start, ``r*(k T)``, ``v*(k T)`` -- not at its own tick time, which differs
from drone to drone. A phase change (a formation starting or stopping) re-plans at once. Outside
formation a drone plans every ``T`` from its own estimate of where everyone is (zero
velocities); only its own target matters then (camera pointing), the formation term being
inactive.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable

import numpy as np
import structlog
from numpy.typing import NDArray

from swarmd.config import SwarmConfig
from swarmd.config.schema import nominal_starts_ned
from swarmd.daemon.state import DroneState, FormationOrder, PhaseDatum, PlanDatum
from swarmd.planning import AttentionPlan, plan_attention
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
        self._changed = asyncio.Event()  # the phase or the formation order changed
        self._phase_key: tuple[str, float | None] = ("", None)
        state.phase.subscribe(self._on_phase)

    def _on_phase(self, p: PhaseDatum) -> None:
        key = (p.phase, None if p.formation is None else p.formation.t0)
        if key != self._phase_key:
            self._phase_key = key
            self._changed.set()

    def _formation(self) -> FormationOrder | None:
        phase = self.state.phase.value()
        if phase is not None and phase.phase == "formation" and phase.formation is not None:
            return phase.formation
        return None

    def slot_time(self, order: FormationOrder, now: float) -> float:
        """The reference time of the planning slot ``now`` falls in: ``k T``, ``k >= 0``."""
        period = self.cfg.gap.replan_period_s
        k = math.floor((now - order.t0) / period + 1e-9)  # a tick on the grid is its own slot
        return max(k, 0) * period

    def next_tick(self, now: float) -> float:
        """When to plan next: the next slot of the formation grid, else one period on."""
        period = self.cfg.gap.replan_period_s
        order = self._formation()
        if order is None:
            return now + period
        return order.t0 + self.slot_time(order, now) + period if now >= order.t0 else order.t0

    def positions_velocities(self, now: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Positions and velocities (common NED) to plan from at ``now``."""
        n = self.cfg.n_drones
        order = self._formation()
        if order is not None:
            ref = order.reference.at(self.slot_time(order, now))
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
        while True:
            now = ctx.clock.now()
            ctx.beat()
            if ctx.stopping.is_set():
                return
            self._changed.clear()
            self.state.plan.publish(self.plan(now), now)
            tick = asyncio.ensure_future(ctx.clock.sleep_until(self.next_tick(now)))
            wake = asyncio.ensure_future(self._changed.wait())  # a formation starts or stops
            try:
                await asyncio.wait({tick, wake}, return_when=asyncio.FIRST_COMPLETED)
            finally:
                tick.cancel()
                wake.cancel()
