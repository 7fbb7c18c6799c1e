"""The flight task: owns the phase machine, PX4 (through the autopilot port) and the watchdog.

Every ``1 / setpoint_rate_hz`` seconds it

1. applies operator commands and internal events to the :class:`PhaseMachine` and acks them;
2. checks the data the flight depends on -- own VIO, the controller's setpoint, the estimate
   (in formation) and the PX4 link -- against the ``SafetyConfig`` timeouts; a stale input is
   a fault and sends the machine into its failsafe;
3. acts on the phase: arm and stream setpoints before requesting OFFBOARD (PX4 >= 1.16 wants
   > 1 s of stream), hand landing to PX4's AUTO.LAND (``land()`` is sent once on entering
   ``landing``, and touch-down only counts after it), detect lift-off and touch-down;
4. sends PX4 the setpoint: the controller's in normal flight, its own position hold in
   failsafe -- so a stalled controller or estimator can never freeze a stale command in PX4
   (MAVSDK re-sends the last setpoint by itself, which would otherwise hide the stall).

The failsafe never arms and never requests OFFBOARD: with PX4 in OFFBOARD it brakes at
``brake_fraction * max_accel_mps2`` (commanded velocity ramped, feed-forward of the ramp, the
vehicle's demand ``a_ff + (v_sp - v) / tau`` kept within ``max_accel_mps2``) on the last
commanded yaw, then holds the position where it stopped (zero velocity without usable VIO);
with PX4 not in OFFBOARD (a failsafe before or while it was being entered) it lands, or is
landed at once when disarmed on the ground. The hold state is reset on every phase change.

A daemon stop while airborne lands first (:meth:`FlightTask.land_before_stop`, the task's drain):
every task keeps running, so PX4's AUTO.LAND still gets the external-vision odometry, and new
flight commands are refused (``stopping``) until the daemon exits.

"Own VIO" is always :func:`swarmd.runtime.state.usable_vio`: fresh, not ``LOST``, finite.
The odometry PX4 fuses goes on its own task (:mod:`swarmd.daemon.odometry_task`), so no wait
here for a PX4 command holds it up.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Awaitable
from dataclasses import dataclass

import numpy as np
import structlog
from numpy.typing import NDArray
from pydantic import ValidationError

from swarmd.config import SwarmConfig
from swarmd.control.config import FormationConfig, SafetyConfig
from swarmd.control.formation import FormationError, FormationReference
from swarmd.daemon.ports import AutopilotError, AutopilotPort, AutopilotStatus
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
from swarmd.runtime.state import usable_vio, vio_problem
from swarmd.runtime.supervisor import TaskContext

log = structlog.get_logger(__name__)

_COMMANDS = {c.value: c for c in Command}
#: A refused or unanswered ``land()`` is retried this often (not every tick: each try may wait
#: ``command_timeout_s``).
LAND_RETRY_S = 1.0
#: A formation whose start time (the operator's, on our clock) is further than this from now is
#: refused: a clock offset gone wrong, not a command to act on.
FORMATION_START_MAX_S = 10.0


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
    v = kp * (np.asarray(hold_ned, dtype=np.float64) - pos_ned)
    return _clip_norm(v, 0.5 * safety.max_speed_mps)


def _clip_norm(v: NDArray[np.float64], limit: float) -> NDArray[np.float64]:
    """``v`` shortened to norm ``limit`` if longer."""
    n = float(np.linalg.norm(v))
    return v * (limit / n) if n > limit else v


def hold_ramp_step(
    v_cmd: NDArray[np.float64],
    target: NDArray[np.float64],
    dt: float,
    a_ramp: float,
    safety: SafetyConfig,
    tau: float,
    vel_meas: NDArray[np.float64] | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """One tick of the failsafe hold's velocity ramp: ``(v_sp, a_ff)`` (NED).

    The commanded velocity moves from ``v_cmd`` towards ``target`` by at most ``a_ramp dt``,
    with the ramp's acceleration as feed-forward; the speed is clamped to ``max_speed_mps`` and
    the feed-forward to ``max_accel_mps2``. With a measured velocity ``vel_meas``, the correction
    ``v_sp - vel_meas`` is shortened until what the vehicle flies, ``a_ff + (v_sp - v) / tau``,
    is within ``max_accel_mps2`` (as in :mod:`swarmd.control.law`, step 3).
    """
    dv = _clip_norm(np.asarray(target, dtype=np.float64) - v_cmd, a_ramp * dt)
    v_sp = _clip_norm(v_cmd + dv, safety.max_speed_mps)
    a_ff = _clip_norm((v_sp - v_cmd) / dt, safety.max_accel_mps2)
    if vel_meas is not None:
        a_max = safety.max_accel_mps2
        g = (v_sp - vel_meas) / tau
        if float(np.linalg.norm(a_ff + g)) > a_max:
            # largest scale in [0, 1] with |a_ff + scale g| <= a_max
            aa, ad, dd = float(a_ff @ a_ff), float(a_ff @ g), float(g @ g)
            disc = math.sqrt(max(ad * ad - dd * (aa - a_max * a_max), 0.0))
            scale = min(max((-ad + disc) / max(dd, 1e-300), 0.0), 1.0)
            v_sp = vel_meas + scale * (v_sp - vel_meas)
    return v_sp, a_ff


async def _beating(ctx: TaskContext, aw: Awaitable[None], period_s: float = 0.5) -> None:
    """Await ``aw`` (itself bounded by a timeout) while beating ``ctx``'s heartbeat."""
    work = asyncio.ensure_future(aw)
    tick: asyncio.Future[None] | None = None
    try:
        while not work.done():
            ctx.beat()
            tick = asyncio.ensure_future(ctx.clock.sleep(period_s))
            await asyncio.wait({work, tick}, return_when=asyncio.FIRST_COMPLETED)
            tick.cancel()
        work.result()
    finally:
        work.cancel()
        if tick is not None:
            tick.cancel()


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
        self._hold_ned: NDArray[np.float64] | None = None  # failsafe hold point, common NED
        self._hold_vel: NDArray[np.float64] | None = None  # hold ramp: last commanded velocity
        self._last_vel: NDArray[np.float64] | None = None  # velocity of the last setpoint sent
        self._yaw_rad = math.radians(cfg.control.yaw_deg)  # last commanded yaw
        self._acted_phase: Phase | None = None
        self._land_sent_at: float | None = None
        self._land_retry_at = -math.inf
        self._takeoff_target_z: float | None = None
        self.formation: FormationOrder | None = None
        self._last_reason = "start"
        self._stopping = False  # the daemon is stopping: land, take no new flight command
        self.setpoints_clamped = 0  # setpoints past the safety limits, clamped before PX4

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
            connect = wait_for(ctx.clock, self.autopilot.connect(), fcfg.connect_timeout_s)
            await _beating(ctx, connect)  # a bounded wait for PX4 is no stall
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
        vio = usable_vio(self.state.vio, now, self.safety.vio_timeout_s)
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
        if self._stopping and cmd != Command.LAND:
            await self._ack(req, now, False, "the daemon is stopping", "stopping")
            return
        refused = self.machine.refusal(cmd)
        if refused is not None:
            await self._ack(req, now, False, refused.reason, "bad_phase")
            return
        if cmd == Command.TAKEOFF:
            problem = vio_problem(self.state.vio.value(), now, self.safety.vio_timeout_s)
            problems = [] if vio is not None else [f"own VIO is {problem or 'not usable'}"]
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
            except (FormationError, ValidationError) as exc:
                await self._ack(req, now, False, str(exc), "bad_argument")
                return
        verdict = self.machine.command(cmd, now)
        if verdict.accepted and order is not None:
            self.formation = order
        await self._ack(req, now, verdict.accepted, verdict.reason)

    def _formation_order(self, req: OperatorRequest, now: float) -> FormationOrder:
        """The reference for a formation start, from the swarm start positions in ``req``; its
        time zero is the operator's start time on our clock (``req.start_t``), so every drone runs
        the same reference clock whichever re-send reached it (``now`` without one)."""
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
        try:
            formation = FormationConfig.model_validate({**f.model_dump(), "speed_mps": speed})
        except ValidationError as exc:
            bad = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
            raise FormationError(f"formation at {speed} m/s is not valid: {bad}") from exc
        reference = FormationReference(formation, starts)
        t0 = now if req.start_t is None else req.start_t
        if not math.isfinite(t0) or abs(t0 - now) > FORMATION_START_MAX_S:
            raise FormationError(f"formation start {t0 - now:+.2f} s from now")
        return FormationOrder(t0, reference, speed)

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
            problem = vio_problem(self.state.vio.value(), now, self.safety.vio_timeout_s)
            self._fault(now, f"own VIO {problem or 'not usable'}")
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
        elif (
            self.phase == Phase.TAKING_OFF
            and now - self.machine.since > self.cfg.flight.takeoff_timeout_s
        ):  # a drone that cannot climb (a weak battery, a snagged frame) must not wait forever
            self._fault(
                now, f"take-off not at its height after {self.cfg.flight.takeoff_timeout_s:g} s"
            )

    async def _act(self, now: float, vio: VioSample | None) -> None:
        status = self.autopilot.status()
        if self.phase != self._acted_phase:  # a new phase starts with no hold and no land sent
            self._acted_phase = self.phase
            self._hold_ned = None
            self._hold_vel = None
            self._land_sent_at = None
            self._land_retry_at = -math.inf
        if self.phase == Phase.LANDING:
            self._stream_since = None
            self._offboard_requested = False
            await self._land(now, status)
            return
        if self.phase not in OFFBOARD:
            self._stream_since = None
            self._offboard_requested = False
            self._offboard_seen = False
            self._last_vel = None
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
        if self.phase == Phase.FAILSAFE:
            await self._failsafe(now, vio, status)
            return
        if self._stream_since is None:
            if not status.armed and not await self._safe(self.autopilot.arm()):
                self.machine.event(Event.LANDED, now, "arming refused by PX4")
                return
            self._stream_since = now
        await self._send(self._setpoint(now, vio))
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

    async def _failsafe(self, now: float, vio: VioSample | None, status: AutopilotStatus) -> None:
        """Failsafe: hold if PX4 flies our setpoints, else land; never arm, never ask OFFBOARD."""
        if status.offboard or self._offboard_requested:  # requested: accepted, report may lag
            await self._send(self._setpoint(now, vio))
            return
        if not status.armed and status.landed:
            reason = "failsafe before OFFBOARD: disarmed on the ground"
            self.machine.event(Event.LANDED, now, reason)
        else:
            reason = f"failsafe before OFFBOARD (PX4 in {status.mode}): landing"
            self.machine.event(Event.FAILSAFE_LAND, now, reason)
        log.warning("flight.failsafe_without_offboard", reason=reason, armed=status.armed)

    async def _land(self, now: float, status: AutopilotStatus) -> None:
        """Landing: ``land()`` once on entering (retried if refused), touch-down only after it."""
        if self._land_sent_at is None:
            if now >= self._land_retry_at:
                if await self._safe(self.autopilot.land()):
                    self._land_sent_at = now
                    return  # touch-down is judged on a status read after the command
                self._land_retry_at = now + LAND_RETRY_S
            if status.landed and not status.armed:  # land refused, but nothing is spinning
                self.machine.event(Event.LANDED, now, "PX4 reports landed and disarmed")
            return
        if now > self._land_sent_at and status.landed and (not status.armed or not status.in_air):
            self.machine.event(Event.LANDED, now, "PX4 reports landed")

    async def _send(self, sp: Setpoint) -> None:
        """Send a setpoint to PX4 (never a non-finite one, never one past ``max_speed_mps`` or
        ``max_accel_mps2``: the last clamp before PX4, whatever produced it) and remember its
        velocity and yaw."""
        if not (
            np.isfinite(sp.vel_ned).all()
            and np.isfinite(sp.acc_ned).all()
            and math.isfinite(sp.yaw_rad)
        ):
            log.error("flight.setpoint_not_finite", source=sp.source, phase=self.phase.value)
            sp = Setpoint(sp.t, "flight.hold", np.zeros(3), np.zeros(3), self._yaw_rad)
        vel = np.asarray(sp.vel_ned, dtype=np.float64)
        acc = np.asarray(sp.acc_ned, dtype=np.float64)
        v_max, a_max = self.safety.max_speed_mps, self.safety.max_accel_mps2
        if float(vel @ vel) > v_max * v_max * (1 + 1e-9) or float(acc @ acc) > a_max * a_max * (
            1 + 1e-9
        ):
            self.setpoints_clamped += 1
            if (
                self.setpoints_clamped % 250 == 1
            ):  # a bug upstream: on record, not 50 lines a second
                log.error(
                    "flight.setpoint_clamped", source=sp.source, count=self.setpoints_clamped,
                    speed_mps=round(float(np.linalg.norm(vel)), 3),
                    accel_mps2=round(float(np.linalg.norm(acc)), 3),
                )  # fmt: skip
            sp = Setpoint(
                sp.t, sp.source, _clip_norm(vel, v_max), _clip_norm(acc, a_max), sp.yaw_rad
            )
        self._last_vel = np.array(sp.vel_ned, dtype=np.float64)
        self._yaw_rad = float(sp.yaw_rad)
        await self._safe(self.autopilot.send_setpoint(sp))

    def _setpoint(self, now: float, vio: VioSample | None) -> Setpoint:
        """The controller's setpoint, or in failsafe (or without one) a braking position hold.

        The hold ramps the commanded velocity from the last one sent towards zero at
        ``brake_fraction * max_accel_mps2``; once stopped (and with usable VIO) it holds the
        position where it stopped; without usable VIO it holds zero velocity. The hold point
        is finite by construction and is only ever set from usable VIO.
        """
        if self.phase != Phase.FAILSAFE:
            sp = self.state.setpoint.fresh(now, self.safety.setpoint_timeout_s)
            if sp is not None:
                self._hold_ned = None
                self._hold_vel = None
                return sp
        dt = 1.0 / self.cfg.flight.setpoint_rate_hz
        a_ramp = self.cfg.control.brake_fraction * self.safety.max_accel_mps2
        if self._hold_vel is None:
            last = self._last_vel
            self._hold_vel = last.copy() if last is not None else np.zeros(3)
        v_cmd = self._hold_vel
        target = np.zeros(3)
        vel_meas: NDArray[np.float64] | None = None
        if vio is not None:
            pos = self._to_common(vio.pos_ned)
            vel_meas = np.asarray(vio.vel_ned, dtype=np.float64)
            if (
                self._hold_ned is None
                and float(np.linalg.norm(v_cmd)) <= a_ramp * dt
                and np.isfinite(pos).all()
            ):
                self._hold_ned = np.array(pos, dtype=np.float64)  # stopped: hold here
            if self._hold_ned is not None and np.isfinite(pos).all():
                target = hold_velocity_ned(pos, self._hold_ned, self.safety)
        v_sp, a_ff = hold_ramp_step(
            v_cmd, target, dt, a_ramp, self.safety, self.cfg.control.vehicle_tau_s, vel_meas
        )
        if not (np.isfinite(v_sp).all() and np.isfinite(a_ff).all()):
            v_sp, a_ff = np.zeros(3), np.zeros(3)
        self._hold_vel = v_sp
        return Setpoint(now, "flight.hold", v_sp, a_ff, self._yaw_rad)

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

    async def land_before_stop(self) -> None:
        """The drain of a daemon stop: an airborne drone lands, and this returns once it is down
        or PX4 is unreachable (the supervisor bounds the wait by ``flight.stop_land_timeout_s``)."""
        self._stopping = True
        if self.phase.airborne:
            log.warning("flight.landing_before_stop", phase=self.phase.value)
            try:
                self.events.put_nowait(InternalEvent(Event.DAEMON_STOP, "daemon stopping"))
            except asyncio.QueueFull:  # a full queue is fault events; land from here directly
                self.machine.event(Event.DAEMON_STOP, self.clock.now(), "daemon stopping")
        period = 1.0 / self.cfg.flight.setpoint_rate_hz
        while self.phase.airborne:
            if not self.autopilot.status().connected:  # nothing to wait for, nobody to feed
                log.error("flight.stop_without_px4", phase=self.phase.value)
                return
            await self.clock.sleep(period)
        log.info("flight.landed_before_stop", phase=self.phase.value)

    async def _on_stop(self, now: float) -> None:
        """Shutdown of a drone still airborne (a forced stop, or a landing past its drain
        timeout): PX4 is told to land and keeps flying the landing on its own."""
        if self.phase.airborne and not (
            self.phase == Phase.LANDING and self._land_sent_at is not None
        ):
            log.warning("flight.stop_while_airborne", phase=self.phase.value)
            await self._safe(self.autopilot.land())
