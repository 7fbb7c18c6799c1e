"""Offboard setpoint streaming with swarmd's own watchdog.

**The setter.** The controller outputs velocity + acceleration feed-forward with a fixed yaw
(:class:`~swarmd.runtime.datums.Setpoint`). MAVSDK has no velocity+acceleration setter, so this
module sends ``set_position_velocity_acceleration_ned`` with a **NaN position**. MAVSDK packs that
as SET_POSITION_TARGET_LOCAL_NED, MAV_FRAME_LOCAL_NED, type_mask 0x0800 (only yaw rate ignored)
(MAVSDK ``src/mavsdk/plugins/offboard/offboard_impl.cpp``,
``send_position_velocity_acceleration_ned``). PX4's
``src/modules/mavlink/mavlink_receiver.cpp`` (``handle_message_set_position_target_local_ned``)
copies non-ignored fields verbatim, so the trajectory setpoint gets position = NaN, velocity and
acceleration set; ``offboard_control_mode`` then has position=false, velocity=true,
acceleration=true. In ``src/modules/mc_pos_control/PositionControl/PositionControl.cpp`` a NaN
position setpoint adds nothing to the velocity setpoint (``addIfNotNanVector3f``) and the
acceleration setpoint is the feed-forward plus the velocity-loop output -- exactly "track this
velocity, with this acceleration feed-forward". The alternatives are worse: ``set_velocity_ned``
(mask 0x09C7) drops the feed-forward, and alternating it with ``set_acceleration_ned`` (0x0C3F)
would make PX4 switch between velocity-only and acceleration-only control every message, since
MAVSDK keeps and re-sends only the *last* setter's message.

**The watchdog.** MAVSDK re-sends the last setpoint by itself every 50 ms (``SEND_INTERVAL_S`` in
``offboard_impl.h``; the timer is reset by each new setpoint), so a stalled controller would look
healthy to PX4. :class:`OffboardSupervisor` (pure) watches the ages of the controller output and
of the estimates it depends on; when one is stale it commands hold (zero velocity, zero
acceleration, the last yaw), and after ``hold_before_land_s`` it lands. Streaming is stopped by
releasing MAVSDK's offboard plugin -- never by a mode change -- so that if the land command does not
get through, PX4's own offboard-loss failsafe (COM_OF_LOSS_T, COM_OBL_RC_ACT) takes over. A
wall-clock deadman thread does the same if the event loop itself stalls.

**Entering OFFBOARD.** PX4 >= 1.16 switches to OFFBOARD only after the offboard signal has been
present for more than 1 s, so :meth:`SetpointStreamer.start_offboard` waits until
``offboard_stream_before_s`` of setpoints have been sent.
"""

from __future__ import annotations

import asyncio
import enum
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import structlog
from mavsdk.asyncio.plugins.offboard import AccelerationNed, PositionNedYaw, VelocityNedYaw

from swarmd.control.config import SafetyConfig
from swarmd.flight.config import FlightConfig
from swarmd.flight.errors import CommandDeniedError, FlightError, LinkTimeoutError
from swarmd.flight.link import Px4Link
from swarmd.runtime.clock import Clock, ticks
from swarmd.runtime.datums import Setpoint, Vec3
from swarmd.runtime.state import Topic

log = structlog.get_logger(__name__)


class StreamState(enum.Enum):
    """Where the streamer is: following the controller, holding, landing, or done."""

    NOMINAL = "nominal"
    HOLD = "hold"
    LANDING = "landing"
    STOPPED = "stopped"


@dataclass(frozen=True, slots=True)
class WatchedInput:
    """A topic whose latest datum must be younger than ``timeout_s`` (its own time stamp)."""

    name: str
    topic: Topic[Any]
    timeout_s: float


@dataclass(frozen=True, slots=True)
class OffboardCommand:
    """One setpoint to send: NED velocity, NED acceleration feed-forward, yaw."""

    vel_ned: Vec3
    acc_ned: Vec3
    yaw_rad: float
    hold: bool = False


@dataclass(frozen=True, slots=True)
class Decision:
    """What the streamer does this tick."""

    state: StreamState
    command: OffboardCommand | None  # None: send nothing
    land_now: bool = False
    reason: str = ""


class OffboardSupervisor:
    """Pure watchdog state machine: setpoint + input staleness in, the command to send out.

    ``NOMINAL`` sends the controller's setpoint, clamped to ``max_speed_mps``/``max_accel_mps2``.
    Any stale input (or a non-finite setpoint) moves to ``HOLD``: zero velocity and acceleration
    at the last yaw. Fresh inputs return to ``NOMINAL``. After ``hold_before_land_s`` in ``HOLD``
    (policy ``hold_then_land``) or at once (policy ``land``) it asks to land once and moves to
    ``LANDING``, where nothing more is sent; ``hold`` policy holds forever.
    """

    def __init__(self, safety: SafetyConfig, initial_yaw_rad: float = 0.0) -> None:
        self.safety = safety
        self.state = StreamState.NOMINAL
        self.hold_since: float | None = None
        self.reason = ""
        self.rejected = 0
        self._yaw = initial_yaw_rad
        self._forced: str | None = None

    def force_hold(self, reason: str) -> None:
        """Hold (zero velocity at the last yaw) whatever the controller says, until released.

        An operator hold: no landing timer runs while it is in force.
        """
        self._forced = reason
        log.warning("offboard: hold requested", reason=reason)

    def release_hold(self) -> None:
        self._forced = None

    def decide(self, now: float, setpoint: Setpoint | None, stale: Sequence[str]) -> Decision:
        if self.state in (StreamState.LANDING, StreamState.STOPPED):
            return Decision(self.state, None, reason=self.reason)
        if self._forced is not None:
            self.state, self.hold_since, self.reason = StreamState.HOLD, None, self._forced
            hold = OffboardCommand(np.zeros(3), np.zeros(3), self._yaw, hold=True)
            return Decision(self.state, hold, reason=self._forced)
        problems = list(stale)
        cmd: OffboardCommand | None = None
        if setpoint is not None and not problems:
            cmd = self._clamped(setpoint)
            if cmd is None:
                self.rejected += 1
                problems.append("controller setpoint not finite")
        if not problems and cmd is not None:
            if self.state is StreamState.HOLD:
                log.warning(
                    "offboard: inputs fresh again, leaving hold", held_for_s=self._held(now)
                )
            self.state, self.hold_since, self.reason = StreamState.NOMINAL, None, ""
            self._yaw = cmd.yaw_rad
            return Decision(self.state, cmd)
        reason = "; ".join(problems) or "no controller setpoint"
        if self.state is StreamState.NOMINAL:
            self.state, self.hold_since, self.reason = StreamState.HOLD, now, reason
            log.error("offboard: stale input, holding", reason=reason)
        policy = self.safety.failsafe_action
        if policy == "land" or (
            policy == "hold_then_land" and self._held(now) >= self.safety.hold_before_land_s
        ):
            self.state = StreamState.LANDING
            self.reason = f"{self.reason}; landing after {self._held(now):.1f} s hold"
            log.error("offboard: landing", reason=self.reason)
            return Decision(self.state, None, land_now=True, reason=self.reason)
        hold = OffboardCommand(np.zeros(3), np.zeros(3), self._yaw, hold=True)
        return Decision(self.state, hold, reason=self.reason)

    def stop(self, reason: str) -> None:
        self.state, self.reason = StreamState.STOPPED, reason

    def _held(self, now: float) -> float:
        return 0.0 if self.hold_since is None else now - self.hold_since

    def _clamped(self, sp: Setpoint) -> OffboardCommand | None:
        vel = np.asarray(sp.vel_ned, dtype=np.float64)
        acc = np.asarray(sp.acc_ned, dtype=np.float64)
        if not (np.isfinite(vel).all() and np.isfinite(acc).all() and math.isfinite(sp.yaw_rad)):
            return None
        return OffboardCommand(
            _clamp_norm(vel, self.safety.max_speed_mps),
            _clamp_norm(acc, self.safety.max_accel_mps2),
            sp.yaw_rad,
        )


def _clamp_norm(v: Vec3, limit: float) -> Vec3:
    n = float(np.linalg.norm(v))
    return v * (limit / n) if n > limit else v.copy()


def stale_inputs(now: float, watched: Sequence[WatchedInput]) -> list[str]:
    """Names (with ages) of watched topics with no datum or one older than its timeout."""
    out: list[str] = []
    for w in watched:
        snap = w.topic.latest
        if snap is None:
            out.append(f"{w.name}: nothing yet")
        elif (age := snap.age(now)) > w.timeout_s:
            out.append(f"{w.name}: {age:.2f} s old > {w.timeout_s:.2f} s")
    return out


def mavsdk_setpoint(cmd: OffboardCommand) -> tuple[PositionNedYaw, VelocityNedYaw, AccelerationNed]:
    """The three MAVSDK structs: NaN position (=> PX4 velocity + acceleration control), yaw in deg."""
    yaw_deg = math.degrees(cmd.yaw_rad)
    v, a = cmd.vel_ned, cmd.acc_ned
    return (
        PositionNedYaw(math.nan, math.nan, math.nan, yaw_deg),
        VelocityNedYaw(float(v[0]), float(v[1]), float(v[2]), yaw_deg),
        AccelerationNed(float(a[0]), float(a[1]), float(a[2])),
    )


class Deadman(threading.Thread):
    """Wall-clock guard for a stalled event loop (injected clocks cannot run then).

    :meth:`beat` is called from each streamer tick; if no beat arrives for ``timeout_s`` of
    ``time.monotonic`` while armed, ``trip`` runs on this thread (once per arming).
    """

    def __init__(self, timeout_s: float, trip: Any) -> None:
        super().__init__(name="offboard-deadman", daemon=True)
        self.timeout_s = timeout_s
        self._trip = trip
        self._last = time.monotonic()
        self._armed = False
        self._stop_evt = threading.Event()
        self.tripped = False

    def beat(self) -> None:
        self._last = time.monotonic()
        self._armed = True

    def keep_alive(self) -> None:
        """The loop is alive but has nothing to send (awaiting a command): no trip, no arming."""
        self._last = time.monotonic()

    def disarm(self) -> None:
        self._armed = False

    def stop(self) -> None:
        self._stop_evt.set()

    def run(self) -> None:
        while not self._stop_evt.wait(self.timeout_s / 4):
            if self._armed and time.monotonic() - self._last > self.timeout_s:
                self._armed = False
                self.tripped = True
                self._trip()


class SetpointStreamer:
    """The fixed-rate offboard task: controller setpoints (or hold) to PX4, under the watchdog."""

    def __init__(
        self,
        link: Px4Link,
        flight: FlightConfig,
        safety: SafetyConfig,
        clock: Clock,
        setpoints: Topic[Setpoint],
        watched: Sequence[WatchedInput] = (),
    ) -> None:
        self.link = link
        self.cfg = flight
        self.clock = clock
        self.setpoints = setpoints
        self.watched = [WatchedInput("controller", setpoints, safety.setpoint_timeout_s), *watched]
        self.supervisor = OffboardSupervisor(safety)
        self.sent = 0
        self.send_errors = 0
        self._stream_start: float | None = None
        self._last_sent: float | None = None
        self._stopped = asyncio.Event()
        self._land_task: asyncio.Task[None] | None = None
        self._deadman: Deadman | None = None
        if flight.deadman_s is not None:
            self._deadman = Deadman(flight.deadman_s, self._deadman_trip)

    @property
    def state(self) -> StreamState:
        return self.supervisor.state

    @property
    def streamed_for_s(self) -> float:
        """Seconds of uninterrupted streaming so far (0 when not streaming)."""
        if self._stream_start is None or self._last_sent is None:
            return 0.0
        return self._last_sent - self._stream_start

    async def run(self, beat: Callable[[], None] | None = None) -> None:
        """Stream until :meth:`stop` or the watchdog has landed the vehicle.

        ``beat`` (e.g. the supervisor's ``TaskContext.beat``) is called every tick.
        """
        period = 1.0 / self.cfg.setpoint_rate_hz
        if self._deadman is not None and not self._deadman.is_alive():
            self._deadman = Deadman(self._deadman.timeout_s, self._deadman_trip)  # runs once
            self._deadman.start()
        try:
            async for now in ticks(self.clock, period):
                if self._stopped.is_set():
                    return
                await self._tick(now, period)
                if beat is not None:
                    beat()
        finally:
            if self._deadman is not None:
                self._deadman.stop()

    async def _tick(self, now: float, period: float) -> None:
        if self._deadman is not None and self._deadman.tripped:
            self.stop("deadman tripped: the setpoint task stalled")
            return
        snap = self.setpoints.latest
        decision = self.supervisor.decide(
            now, None if snap is None else snap.value, stale_inputs(now, self.watched)
        )
        if decision.land_now:
            self._land_task = asyncio.create_task(self._land(decision.reason))
        if decision.command is None:
            self._stream_start = None
            return
        try:
            pos, vel, acc = mavsdk_setpoint(decision.command)
            await self.link.call(
                lambda: self.link.offboard.set_position_velocity_acceleration_ned(pos, vel, acc),
                "offboard setpoint",
                timeout_s=max(4 * period, 0.2),
            )
        except FlightError as exc:
            self.send_errors += 1
            self._stream_start = None
            if self.send_errors % 50 == 1:
                log.warning("offboard setpoint not sent", error=str(exc), errors=self.send_errors)
            return
        self.sent += 1
        if self._stream_start is None:
            self._stream_start = now
        self._last_sent = now
        if self._deadman is not None:
            self._deadman.beat()

    async def _land(self, reason: str) -> None:
        """Watchdog landing: command LAND, then stop streaming either way."""
        try:
            await self.link.land()
            log.error("offboard watchdog: land commanded", reason=reason)
        except FlightError as exc:
            log.error(
                "offboard watchdog: land not accepted, leaving it to PX4's offboard-loss failsafe",
                error=str(exc),
            )
        finally:
            self.stop(f"watchdog landing: {reason}")

    async def start_offboard(self) -> None:
        """Request OFFBOARD once setpoints have streamed ``offboard_stream_before_s``."""
        wait_s = self.cfg.offboard_stream_before_s
        deadline = self.clock.now() + wait_s + self.cfg.command_timeout_s
        while self.streamed_for_s < wait_s:
            if self.clock.now() > deadline:
                raise LinkTimeoutError(
                    f"offboard start: setpoints streamed only {self.streamed_for_s:.2f} s",
                    operation="offboard start",
                )
            await self.clock.sleep(0.05)
        for attempt in range(3):
            try:
                await self.link.call(lambda: self.link.offboard.start(), "offboard start")
                log.info("offboard started", streamed_s=round(self.streamed_for_s, 2))
                return
            except CommandDeniedError as exc:
                # MAVSDK drops its setpoint between our ticks when a non-OFFBOARD heartbeat
                # arrives (offboard_impl.cpp process_heartbeat): retry that case only.
                if exc.result != "NO_SETPOINT_SET" or attempt == 2:
                    raise
                await self.clock.sleep(1.0 / self.cfg.setpoint_rate_hz)

    def hold(self, reason: str) -> None:
        """Operator hold: stream zero velocity until :meth:`resume` (no automatic landing)."""
        self.supervisor.force_hold(reason)

    def resume(self) -> None:
        """End an operator hold: the controller's setpoints are streamed again."""
        self.supervisor.release_hold()

    def stop(self, reason: str = "stopped") -> None:
        """Stop streaming now; PX4 sees the setpoints end (no mode change is sent)."""
        self.supervisor.stop(reason)
        self._stopped.set()
        self._stream_start = None
        if self._deadman is not None:
            self._deadman.disarm()
        self.link.release_offboard()
        log.info("offboard streaming stopped", reason=reason)

    def _deadman_trip(self) -> None:
        # runs on the deadman thread: the loop is stalled, so only thread-safe calls here
        self.link.release_offboard()
        log.critical("offboard deadman: setpoint task stalled, MAVSDK re-sending stopped")

    async def wait_stopped(self) -> None:
        await self._stopped.wait()
        if self._land_task is not None:
            await self._land_task
