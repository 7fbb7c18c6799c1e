"""The flight task: owns the phase machine, PX4 (through the autopilot port) and the watchdog.

Every ``1 / setpoint_rate_hz`` seconds it

1. applies operator commands and internal events to the :class:`PhaseMachine` and acks them;
2. checks the data the flight depends on -- own VIO, the controller's setpoint, the estimate
   (in formation) and the PX4 link -- against the ``SafetyConfig`` timeouts; a stale input is
   a fault and sends the machine into its failsafe;
3. acts on the phase: arm and stream setpoints before requesting OFFBOARD (PX4 >= 1.16 wants
   > 1 s of stream), hand landing to PX4's AUTO.LAND, detect lift-off and touch-down;
4. sends PX4 the setpoint: the controller's in normal flight, its own position hold in
   failsafe -- so a stalled controller or estimator can never freeze a stale command in PX4
   (MAVSDK re-sends the last setpoint by itself, which would otherwise hide the stall).

Own VIO goes to PX4 as external-vision odometry on the same tick.
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable
from dataclasses import dataclass

import numpy as np
import structlog
from numpy.typing import NDArray

from swarmd.config import SwarmConfig
from swarmd.control.config import FormationConfig, SafetyConfig
from swarmd.control.formation import FormationError, FormationReference
from swarmd.daemon.ports import AutopilotError, AutopilotPort
from swarmd.daemon.state import (
    DroneState,
    FormationOrder,
    OperatorAck,
    OperatorRequest,
    PhaseDatum,
)
from swarmd.flight.phases import OFFBOARD, Command, Event, Phase, PhaseMachine
from swarmd.runtime.clock import Clock, MonotonicClock, ticks, wait_for
from swarmd.runtime.datums import Setpoint, VioSample
from swarmd.runtime.supervisor import TaskContext

log = structlog.get_logger(__name__)

_COMMANDS = {c.value: c for c in Command}


@dataclass
class InternalEvent:
    """An event for the phase machine from another task (estimator, supervisor)."""

    event: Event
    reason: str


def hold_velocity_ned(
    pos_ned: NDArray[np.float64],
    hold_ned: NDArray[np.float64],
    safety: SafetyConfig,
    kp: float = 1.0,
) -> NDArray[np.float64]:
    """Position-hold velocity ``v = kp (hold - pos)``, clamped to half the speed limit (NED)."""
    v: NDArray[np.float64] = kp * (np.asarray(hold_ned, dtype=np.float64) - pos_ned)
    vmax = 0.5 * safety.max_speed_mps
    n = float(np.linalg.norm(v))
    return v * (vmax / n) if n > vmax else v


class FlightTask:
    """See the module docstring; :meth:`run` is the supervised task."""

    def __init__(
        self,
        cfg: SwarmConfig,
        state: DroneState,
        autopilot: AutopilotPort,
        events: asyncio.Queue[InternalEvent],
        clock: Clock | None = None,
    ) -> None:
        self.clock: Clock = clock or MonotonicClock()
        self.cfg = cfg
        self.state = state
        self.autopilot = autopilot
        self.events = events
        self.safety = cfg.safety
        self.machine = PhaseMachine(
            failsafe_action=cfg.safety.failsafe_action,
            hold_before_land_s=cfg.safety.hold_before_land_s,
        )
        self._stream_since: float | None = None
        self._offboard_requested = False
        self._offboard_seen = False
        self._hold_ned: np.ndarray | None = None
        self._takeoff_target_z: float | None = None
        self.formation: FormationOrder | None = None
        self._last_reason = "start"

    # -- helpers -------------------------------------------------------------------------------
    @property
    def phase(self) -> Phase:
        return self.machine.phase

    def _publish_phase(self, now: float) -> None:
        h = self.machine.history[-1] if self.machine.history else None
        reason = h.reason if h else "start"
        self.state.phase.publish(
            PhaseDatum(now, "flight", self.phase.value, reason, self.formation), now
        )

    def _fault(self, now: float, reason: str) -> None:
        if self.machine.event(Event.FAULT, now, reason):
            log.error("flight.failsafe", reason=reason, phase=self.phase.value)

    async def _ack(
        self, req: OperatorRequest, now: float, accepted: bool, reason: str, code: str = "ok"
    ) -> None:
        """Answer an operator request (and log it: every command and its answer is on record)."""
        code = "ok" if accepted else ("bad_phase" if code == "ok" else code)
        ack = OperatorAck(
            now, "flight", req.command_id, req.command, accepted, reason, code, self.phase.value
        )
        if req.command != "status":
            (log.info if accepted else log.warning)(
                "flight.command", command=req.command, command_id=req.command_id,
                accepted=accepted, code=code, reason=reason, phase=self.phase.value,
            )  # fmt: skip
        try:
            self.state.acks.put_nowait(ack)
        except asyncio.QueueFull:
            log.warning("flight.ack_dropped", command_id=req.command_id)

    def estimate_quality(self, now: float) -> float:
        """Share of neighbours with a fresh, non-stale relative position (0..1)."""
        est = self.state.estimate.fresh(now, self.safety.estimate_timeout_s)
        others = self.cfg.n_drones - 1
        if est is None or others == 0:
            return 0.0
        good = sum(
            1
            for j in self.state.neighbours
            if not est.stale[j] and bool(np.isfinite(est.rel_pos_ned[j]).all())
        )
        return good / others

    def link_quality(self, now: float) -> float:
        """Share of neighbours heard within ``peer_timeout_s`` (0..1)."""
        others = self.cfg.n_drones - 1
        heard = sum(
            1 for t in self.state.peers.values() if t.age(now) <= self.safety.peer_timeout_s
        )
        return heard / others if others else 1.0

    def common_position(self) -> NDArray[np.float64] | None:
        """Own position in the common NED frame (``None`` without VIO)."""
        vio = self.state.vio.value()
        return None if vio is None else self._to_common(vio.pos_ned)

    def _to_common(self, pos_vio_ned: NDArray[np.float64]) -> NDArray[np.float64]:
        frame = self.state.frame.value()
        return pos_vio_ned if frame is None else frame.to_common(pos_vio_ned)

    # -- the loop ------------------------------------------------------------------------------
    async def run(self, ctx: TaskContext) -> None:
        self.clock = ctx.clock
        fcfg = self.cfg.flight
        ctx.cancel_on_stop = True  # nothing to hand back before PX4 answers: a stop cancels this
        try:
            await wait_for(ctx.clock, self.autopilot.connect(), fcfg.connect_timeout_s)
        except (TimeoutError, AutopilotError) as exc:
            log.error("flight.connect_failed", error=str(exc) or "timeout")
            raise
        finally:
            ctx.cancel_on_stop = False
        log.info("flight.connected")
        self._publish_phase(ctx.clock.now())
        period = 1.0 / fcfg.setpoint_rate_hz
        async for now in ticks(ctx.clock, period):
            ctx.beat()
            if ctx.stopping.is_set():
                await self._on_stop(now)
                return
            before = (self.phase, len(self.machine.history))
            await self._step(now)
            if (self.phase, len(self.machine.history)) != before:
                self._publish_phase(now)

    async def _step(self, now: float) -> None:
        vio = self.state.vio.fresh(now, self.safety.vio_timeout_s)
        if self.phase == Phase.IDLE and vio is not None and self.autopilot.status().connected:
            self.machine.event(Event.START_INIT, now, "VIO and PX4 up")
        while not self.events.empty():
            ev = self.events.get_nowait()
            self.machine.event(ev.event, now, ev.reason)
        while not self.state.commands.empty():
            await self._command(self.state.commands.get_nowait(), now, vio)
        self._watchdog(now, vio)
        self._neighbours_check(now)
        self.machine.tick(now)
        await self._act(now, vio)

    async def _command(self, req: OperatorRequest, now: float, vio: VioSample | None) -> None:
        if req.command == "status":
            await self._ack(req, now, True, "status")
            return
        cmd = _COMMANDS.get(req.command)
        if cmd is None:
            await self._ack(req, now, False, f"unknown command {req.command!r}", "bad_argument")
            return
        refused = self.machine.refusal(cmd)
        if refused is not None:
            await self._ack(req, now, False, refused.reason, "bad_phase")
            return
        if cmd == Command.TAKEOFF:
            problems = [] if vio is not None else ["own VIO is stale"]
            try:
                problems += await self.autopilot.preflight_problems()
            except AutopilotError as exc:
                problems.append(str(exc))
            if problems:
                code = "vio_unhealthy" if vio is None else "safety"
                await self._ack(req, now, False, "; ".join(problems), code)
                return
        order: FormationOrder | None = None
        if cmd == Command.FORMATION_START:
            if self.state.estimate.fresh(now, self.safety.estimate_timeout_s) is None:
                await self._ack(
                    req, now, False, "no fresh relative-position estimate", "estimate_not_ready"
                )
                return
            try:
                order = self._formation_order(req, now)
            except FormationError as exc:
                await self._ack(req, now, False, str(exc), "bad_argument")
                return
        verdict = self.machine.command(cmd, now)
        if verdict.accepted and order is not None:
            self.formation = order
        await self._ack(req, now, verdict.accepted, verdict.reason)

    def _formation_order(self, req: OperatorRequest, now: float) -> FormationOrder:
        """The reference for a formation start, from the swarm start positions in ``req``."""
        if req.start_positions_ned is None:
            raise FormationError("formation start needs the swarm's start positions")
        starts = np.asarray(req.start_positions_ned, dtype=np.float64)
        if starts.shape != (self.cfg.n_drones, 3):
            raise FormationError(
                f"formation start carries {starts.shape[0]} start positions for {self.cfg.n_drones} drones"
            )
        f = self.cfg.formation
        speed = f.speed_mps if req.speed_mps is None else float(req.speed_mps)
        if not 0.0 <= speed <= self.safety.max_speed_mps:
            raise FormationError(
                f"speed {speed} m/s outside 0..{self.safety.max_speed_mps} m/s (safety.max_speed_mps)"
            )
        if f.shape == "circle" and speed**2 / f.size_m > f.accel_max_mps2 + 1e-9:
            raise FormationError(
                f"{speed} m/s on a {f.size_m} m circle needs {speed**2 / f.size_m:.2f} m/s^2, "
                f"above formation.accel_max_mps2 {f.accel_max_mps2}"
            )
        formation = FormationConfig.model_validate({**f.model_dump(), "speed_mps": speed})
        reference = FormationReference(formation, starts)
        return FormationOrder(now, reference, speed)

    def _neighbours_check(self, now: float) -> None:
        """In formation, a neighbour in failsafe, landing, or silent stops the formation: every
        drone holds where it is, so nobody flies into the slot of a drone that stopped or is
        coming down there."""
        if self.phase != Phase.FORMATION:
            return
        for j, topic in self.state.peers.items():
            rep = topic.value()
            if rep is None or now - rep.t > self.safety.peer_timeout_s:
                reason = f"drone {j} silent for {topic.age(now):.1f} s"
            elif rep.phase in ("failsafe", "landing", "landed"):
                reason = f"drone {j} is {rep.phase}"
            else:
                continue
            if self.machine.event(Event.NEIGHBOUR_FAULT, now, reason):
                log.warning("flight.formation_stopped", reason=reason)
            return

    def _watchdog(self, now: float, vio: VioSample | None) -> None:
        if self.phase not in OFFBOARD or self.phase == Phase.FAILSAFE:
            return
        status = self.autopilot.status()
        if vio is None:
            self._fault(now, f"own VIO stale ({self.state.vio.age(now):.2f} s)")
        elif not status.connected:
            self._fault(now, "PX4 link lost")
        elif (
            self._stream_since is not None
            and now - self._stream_since > self.safety.setpoint_timeout_s  # controller's first
            and self.state.setpoint.fresh(now, self.safety.setpoint_timeout_s) is None
        ):
            self._fault(now, f"controller output stale ({self.state.setpoint.age(now):.2f} s)")
        elif (
            self.phase == Phase.FORMATION
            and self.state.estimate.fresh(now, self.safety.estimate_timeout_s) is None
        ):
            self._fault(now, f"estimate stale ({self.state.estimate.age(now):.2f} s)")

    async def _act(self, now: float, vio: VioSample | None) -> None:
        status = self.autopilot.status()
        if vio is not None and status.connected and self.cfg.vio.backend != "px4":
            await self._safe(self.autopilot.send_odometry(vio))  # px4 backend: PX4's own odometry
        if self.phase == Phase.LANDING:
            if (status.landed and not status.armed) or (status.landed and not status.in_air):
                self.machine.event(Event.LANDED, now, "PX4 reports landed")
            elif self._offboard_requested:
                self._offboard_requested = False
                self._stream_since = None
                await self._safe(self.autopilot.land())
            return
        if self.phase not in OFFBOARD:
            self._stream_since = None
            self._offboard_requested = False
            self._offboard_seen = False
            return
        if status.offboard:
            self._offboard_seen = True
        elif self._offboard_seen:  # PX4 switched away from OFFBOARD by itself: its failsafe
            self._offboard_seen = False
            self.machine.event(
                Event.AUTOPILOT_TOOK_OVER,
                now,
                f"PX4 left OFFBOARD for {status.mode} (its failsafe)",
            )
            log.error("flight.px4_took_over", mode=status.mode)
            return
        if self._stream_since is None:
            if not status.armed and not await self._safe(self.autopilot.arm()):
                self.machine.event(Event.LANDED, now, "arming refused by PX4")
                return
            self._stream_since = now
        sp = self._setpoint(now, vio)
        await self._safe(self.autopilot.send_setpoint(sp))
        if (
            not self._offboard_requested
            and now - self._stream_since >= self.cfg.flight.offboard_stream_before_s
        ):
            if await self._safe(self.autopilot.start_offboard()):
                self._offboard_requested = True
            else:
                self._fault(now, "OFFBOARD refused")
        if self.phase == Phase.TAKING_OFF and vio is not None and self._offboard_requested:
            z_target = -self.cfg.flight.takeoff_altitude_m
            if abs(float(self._to_common(vio.pos_ned)[2]) - z_target) < 0.1:
                self.machine.event(Event.AIRBORNE, now, "reached take-off altitude")

    def _setpoint(self, now: float, vio: VioSample | None) -> Setpoint:
        """The controller's setpoint, or in failsafe (or without one) a position hold."""
        if self.phase != Phase.FAILSAFE:
            sp = self.state.setpoint.fresh(now, self.safety.setpoint_timeout_s)
            if sp is not None:
                self._hold_ned = None
                return sp
        yaw = 0.0
        if vio is None:
            return Setpoint(now, "flight.hold", np.zeros(3), np.zeros(3), yaw)
        pos = self._to_common(vio.pos_ned)
        if self._hold_ned is None:
            self._hold_ned = pos.copy()
        return Setpoint(
            now,
            "flight.hold",
            hold_velocity_ned(pos, self._hold_ned, self.safety),
            np.zeros(3),
            yaw,
        )

    async def _safe(self, request: Awaitable[None]) -> bool:
        """Await an autopilot request under the command deadline; refusals are logged, not raised."""
        try:
            await wait_for(self.clock, request, self.cfg.flight.command_timeout_s)
        except (AutopilotError, TimeoutError) as exc:
            log.warning(
                "flight.autopilot_error", error=str(exc) or "timeout", phase=self.phase.value
            )
            return False
        return True

    async def _on_stop(self, now: float) -> None:
        """Daemon shutdown: airborne drones are told to land (PX4 keeps flying the landing)."""
        if self.phase.airborne and self.phase != Phase.LANDING:
            log.warning("flight.stop_while_airborne", phase=self.phase.value)
            await self._safe(self.autopilot.land())
