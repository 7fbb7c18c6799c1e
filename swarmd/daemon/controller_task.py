"""The controller task: the formation law (or a hold) at ``control.rate_hz``.

* ``formation``: the consensus law of :mod:`swarmd.control.law` on the accepted order's
  reference, with GAP (or all-neighbour) weights and the estimator's ``x_ij``; measurements are
  carried to now along the plan from their own time stamps.
* ``taking_off``: climb to ``flight.takeoff_altitude_m`` above the take-off point.
* ``hold``: hold the position where the hold began.

Hold and take-off use the same law with the formation term off (zero weights), so speed,
acceleration, geofence and separation shaping apply in every phase. Nothing is published in
other phases or without usable own VIO (:func:`swarmd.runtime.state.usable_vio`: fresh, not
``LOST``, finite): the flight task then holds on its own.
"""

from __future__ import annotations

import asyncio

import numpy as np
import structlog
from numpy.typing import NDArray

from swarmd.config import SwarmConfig
from swarmd.control.formation import Phase as RefPhase
from swarmd.control.formation import ReferenceSample
from swarmd.control.law import FormationController, observation_weights
from swarmd.daemon.flight_task import InternalEvent
from swarmd.daemon.state import DroneState, FormationOrder
from swarmd.flight.phases import Event
from swarmd.runtime.clock import ticks
from swarmd.runtime.state import usable_vio
from swarmd.runtime.supervisor import TaskContext

log = structlog.get_logger(__name__)


class ControllerTask:
    """Publishes :class:`swarmd.runtime.datums.Setpoint` in the offboard phases."""

    def __init__(
        self, cfg: SwarmConfig, state: DroneState, events: asyncio.Queue[InternalEvent]
    ) -> None:
        self.cfg = cfg
        self.state = state
        self.events = events
        self.i = state.self_index
        self.n = cfg.n_drones
        self.law = FormationController(cfg.control, cfg.safety)
        self._hold_ned: NDArray[np.float64] | None = None
        self._hold_phase: str | None = None
        self._done_sent: FormationOrder | None = None
        self._no_weights = np.zeros((self.n, self.n))
        # observation_weights of the last plan's targets (None: no plan), read-only
        self._weights: tuple[tuple[int, ...] | None, NDArray[np.float64]] | None = None

    def _plan_weights(self, targets: tuple[int, ...] | None) -> NDArray[np.float64]:
        """:func:`observation_weights` for ``targets``, computed once per distinct plan."""
        if self._weights is None or self._weights[0] != targets:
            weights = observation_weights(self.n, targets, self.cfg.control.neighbours)
            weights.setflags(write=False)
            self._weights = (targets, weights)
        return self._weights[1]

    def _static_reference(
        self,
        now: float,
        target_ned: NDArray[np.float64],
        own_ned: NDArray[np.float64],
        rel: NDArray[np.float64],
    ) -> ReferenceSample:
        """A stationary reference: own row at ``target_ned``, others where they are estimated."""
        pos = np.where(np.isfinite(rel), own_ned + rel, target_ned)
        pos[self.i] = target_ned
        zeros = np.zeros((self.n, 3))
        return ReferenceSample(now, RefPhase.HOLD, pos, zeros, zeros.copy())

    def step(self, now: float) -> None:
        phase = self.state.phase.value()
        # usable, not merely fresh: a tracker that lost tracking keeps streaming LOST samples
        vio = usable_vio(self.state.vio, now, self.cfg.safety.vio_timeout_s)
        frame = self.state.frame.value()
        if phase is None or vio is None or frame is None:
            return
        if phase.phase not in ("taking_off", "hold", "formation"):
            self._hold_phase = None
            return
        own = frame.to_common(vio.pos_ned)
        est = self.state.estimate.value()
        rel = est.rel_pos_ned if est is not None else np.full((self.n, 3), np.nan)
        stale = est.stale if est is not None else None
        if phase.phase == "formation" and phase.formation is not None:
            order = phase.formation
            ref = order.reference.at(now - order.t0)
            if ref.phase == RefPhase.STOPPED and self._done_sent is not order:
                self._done_sent = order
                self.events.put_nowait(
                    InternalEvent(Event.FORMATION_DONE, "formation reference finished")
                )
            plan = self.state.plan.value()
            targets = plan.targets if plan is not None else None
            if self.cfg.control.neighbours == "gap" and targets is None:
                weights = self._no_weights
            else:
                weights = self._plan_weights(targets)
            # the reference is a pure function of time: an estimate stamped now (the estimator
            # propagates to the tick) takes the sample just computed
            if est is None:
                ref_rel = None
            elif est.t == now:
                ref_rel = ref
            else:
                ref_rel = order.reference.at(est.t - order.t0)
            ref_own = order.reference.at(vio.t - order.t0)
            self._hold_phase = None
        else:
            if self._hold_phase != phase.phase or self._hold_ned is None:
                self._hold_phase = phase.phase
                self._hold_ned = own.copy()
                if phase.phase == "taking_off":
                    self._hold_ned[2] = -self.cfg.flight.takeoff_altitude_m
            ref = self._static_reference(now, self._hold_ned, own, rel)
            weights = self._no_weights
            ref_rel = ref_own = None
        out = self.law.command(
            self.i,
            own,
            vio.vel_ned,
            ref,
            rel,
            weights,
            stale=stale,
            ref_rel=ref_rel,
            ref_own=ref_own,
        )
        self.state.setpoint.publish(out.setpoint(now, "controller"), now)

    async def run(self, ctx: TaskContext) -> None:
        async for now in ticks(ctx.clock, 1.0 / self.cfg.control.rate_hz):
            ctx.beat()
            if ctx.stopping.is_set():
                return
            self.step(now)
