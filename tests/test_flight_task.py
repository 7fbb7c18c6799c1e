"""The flight task against the simulator's PX4-like autopilot, in virtual time.

A real vehicle model flies; VIO is its truth; the controller task produces the setpoints.
Each failsafe path of the flight task is driven here: stale controller output, lost own VIO,
and the normal take-off / hold / land sequence with its refusals.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
from collections.abc import AsyncIterator
from dataclasses import dataclass, field

import numpy as np
import pytest

from swarmd.comms import Reason
from swarmd.config import SwarmConfig, load_config
from swarmd.control.formation import airborne_starts_ned
from swarmd.daemon.build import wire_ack
from swarmd.daemon.controller_task import ControllerTask
from swarmd.daemon.flight_task import FlightTask, InternalEvent
from swarmd.daemon.odometry_task import OdometryTask
from swarmd.daemon.ports import AutopilotError, AutopilotStatus
from swarmd.daemon.state import DroneState, FrameOffset, OperatorAck, OperatorRequest
from swarmd.flight.phases import Event, Phase
from swarmd.runtime.clock import VirtualClock, ticks
from swarmd.runtime.datums import RelativeEstimate, Setpoint, VioSample, VioStatus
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
    #: every setpoint sent to PX4: (time, flight phase, setpoint, vehicle velocity then)
    sent: list[tuple[float, Phase, Setpoint, np.ndarray]] = field(default_factory=list)
    calls: dict[str, list[float]] = field(default_factory=dict)  # autopilot requests, by name

    async def command(self, name: str, cid: int, **kw: object) -> OperatorAck:
        self.state.commands.put_nowait(
            OperatorRequest(self.clock.now(), "test", cid, name, **kw)  # type: ignore[arg-type]
        )
        await self.clock.advance(0.05)
        return self.state.acks.get_nowait()

    def phase(self) -> Phase:
        return self.flight.phase


@pytest.fixture
def cfg() -> SwarmConfig:
    return load_config(REPO / "configs" / "circle4.toml")


@pytest.fixture
async def rig(cfg: SwarmConfig) -> AsyncIterator[Rig]:
    r = _make_rig(cfg)
    yield r
    await _close(r)


async def _close(r: Rig) -> None:
    for t in r.tasks:
        t.cancel()
    await asyncio.gather(*r.tasks, return_exceptions=True)


def _spy(r: Rig) -> None:
    """Record every autopilot request (time) and every setpoint sent with the vehicle's velocity."""
    ap = r.autopilot
    for name in ("arm", "start_offboard", "land"):
        orig = getattr(ap, name)
        r.calls[name] = []

        async def call(orig: object = orig, name: str = name) -> None:
            r.calls[name].append(r.clock.now())
            await orig()  # type: ignore[operator]

        setattr(ap, name, call)
    send = ap.send_setpoint

    async def send_setpoint(sp: Setpoint) -> None:
        r.sent.append((r.clock.now(), r.flight.phase, sp, r.vehicle.state.vel_ned.copy()))
        await send(sp)

    ap.send_setpoint = send_setpoint  # type: ignore[method-assign]


def _make_rig(cfg: SwarmConfig) -> Rig:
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
    odometry = OdometryTask(cfg, state, autopilot)
    tasks = [
        asyncio.create_task(world()),
        asyncio.create_task(control()),
        asyncio.create_task(flight.run(ctx)),
        asyncio.create_task(odometry.run(TaskContext("odometry", clock, stop))),
    ]
    r = Rig(clock, state, flight, autopilot, vehicle, events, stop, tasks, vio_on, controller_on)
    _spy(r)
    return r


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


# -- review fixes: usable VIO, failsafe without OFFBOARD, landing, braking hold, formation args --


def _start_lost_vio(rig: Rig, nan: bool) -> asyncio.Task[None]:
    """The T265 keeps streaming after losing tracking: the monitor publishes every sample LOST
    (frozen at the last pose, or all NaN)."""
    rig.vio_on[0] = False
    frozen = rig.vehicle.state.pos_ned.copy()

    async def lost() -> None:
        async for now in ticks(rig.clock, 0.02):
            p = np.full(3, np.nan) if nan else frozen
            v = np.full(3, np.nan) if nan else np.zeros(3)
            rig.state.vio.publish(
                VioSample(now, "t265", p, v, confidence=0.0, status=VioStatus.LOST), now
            )

    task = asyncio.create_task(lost())
    rig.tasks.append(task)
    return task


async def test_lost_vio_that_keeps_streaming_is_a_failsafe(rig: Rig) -> None:
    await _airborne(rig)
    t_lost = rig.clock.now()
    _start_lost_vio(rig, nan=False)
    await rig.clock.advance(0.1)
    assert rig.phase() == Phase.FAILSAFE  # at once: the samples are fresh but not usable
    assert rig.flight.machine.failsafe_reason == "own VIO lost (tracking failed)"
    seq = rig.state.setpoint.seq
    await rig.clock.advance(2.0)
    assert rig.state.setpoint.seq == seq  # the controller never flies on the frozen pose
    assert rig.flight._hold_ned is None  # no hold point from a LOST pose
    fs = [(t, sp) for t, ph, sp, _ in rig.sent if ph == Phase.FAILSAFE and t > t_lost + 0.5]
    assert fs and all(np.linalg.norm(sp.vel_ned) < 1e-9 for _, sp in fs)  # zero-velocity hold
    assert np.linalg.norm(rig.vehicle.state.vel_ned) < 0.05


async def test_nan_vio_never_gives_a_nan_setpoint_or_hold_point(rig: Rig) -> None:
    await _airborne(rig)
    lost = _start_lost_vio(rig, nan=True)
    await rig.clock.advance(1.0)
    assert rig.phase() == Phase.FAILSAFE
    lost.cancel()
    rig.vio_on[0] = True  # tracking is back: the hold takes the position where it is now
    await rig.clock.advance(1.0)
    assert rig.phase() == Phase.FAILSAFE
    hold = rig.flight._hold_ned
    assert hold is not None and np.isfinite(hold).all()
    assert np.linalg.norm(hold - rig.vehicle.state.pos_ned) < 0.1
    for _, _, sp, _ in rig.sent:
        assert np.isfinite(sp.vel_ned).all() and np.isfinite(sp.acc_ned).all()
        assert math.isfinite(sp.yaw_rad)
    assert rig.autopilot.mode == "offboard"  # PX4 kept getting our (finite) setpoints


async def test_failsafe_on_the_ground_never_arms_or_requests_offboard(rig: Rig) -> None:
    await _airborne(rig)
    rig.controller_on[0] = False  # flight 1 ends in a failsafe hold at ~1 m, then lands
    await rig.clock.advance(12.0)
    assert rig.phase() == Phase.LANDED
    assert not rig.vehicle.state.armed
    n_offboard = len(rig.calls["start_offboard"])
    ack = await rig.command("takeoff", 2)  # flight 2: the controller still publishes nothing
    assert ack.accepted
    modes, z_min = set(), 0.0
    for _ in range(60):
        await rig.clock.advance(0.1)
        modes.add(rig.autopilot.mode)
        z_min = min(z_min, float(rig.vehicle.state.pos_ned[2]))
    reasons = [h.reason for h in rig.flight.machine.history]
    assert any("controller output stale" in why for why in reasons[-3:])
    assert "failsafe before OFFBOARD (PX4 in posctl): landing" in reasons
    assert rig.phase() == Phase.LANDED
    assert len(rig.calls["start_offboard"]) == n_offboard  # never asked for OFFBOARD
    assert "offboard" not in modes
    assert z_min > -0.02  # never climbed to the old hold point (z = -0.9)
    assert not rig.vehicle.state.armed


async def test_offboard_refusal_lands_once_without_retrying(rig: Rig) -> None:
    await rig.clock.advance(0.2)
    rig.events.put_nowait(InternalEvent(Event.INIT_DONE, "test"))
    await rig.clock.advance(0.1)
    tries: list[float] = []

    async def refuse() -> None:
        tries.append(rig.clock.now())
        raise AutopilotError("offboard denied: test")

    rig.autopilot.start_offboard = refuse  # type: ignore[method-assign]
    ack = await rig.command("takeoff", 1)
    assert ack.accepted
    await rig.clock.advance(4.0)
    assert len(tries) == 1
    reasons = [h.reason for h in rig.flight.machine.history]
    assert "failsafe: OFFBOARD refused" in reasons
    assert rig.phase() == Phase.LANDED
    assert len(rig.calls["arm"]) == 1 and len(rig.calls["land"]) == 1
    assert not rig.vehicle.state.armed
    assert float(rig.vehicle.state.pos_ned[2]) > -0.02


async def test_land_right_after_offboard_sends_land_before_landed(rig: Rig) -> None:
    """PX4's land detector still says ON_GROUND for 0.8 s after OFFBOARD starts."""
    status = rig.autopilot.status
    t_off: list[float] = []

    def lagging() -> AutopilotStatus:
        s = status()
        if s.offboard and not t_off:
            t_off.append(rig.clock.now())
        if t_off and rig.clock.now() - t_off[0] < 0.8:
            s = dataclasses.replace(s, landed=True, in_air=False)
        return s

    rig.autopilot.status = lagging  # type: ignore[method-assign]
    await rig.clock.advance(0.2)
    rig.events.put_nowait(InternalEvent(Event.INIT_DONE, "test"))
    await rig.clock.advance(0.1)
    assert (await rig.command("takeoff", 1)).accepted
    while rig.autopilot.mode != "offboard":
        await rig.clock.advance(0.02)
    await rig.clock.advance(0.2)
    ack = await rig.command("land", 2)
    assert ack.accepted
    z_min = 0.0
    for _ in range(50):
        await rig.clock.advance(0.1)
        z_min = min(z_min, float(rig.vehicle.state.pos_ned[2]))
    assert len(rig.calls["land"]) == 1
    landed_at = next(h.t for h in rig.flight.machine.history if h.new == Phase.LANDED)
    assert landed_at > rig.calls["land"][0]
    assert rig.autopilot.failsafes == []  # no offboard loss: PX4 was told to land
    assert z_min > -0.3  # it did not climb on the last setpoint (old code: -0.78 m)
    assert not rig.vehicle.state.armed and rig.vehicle.state.pos_ned[2] == pytest.approx(0.0)


async def test_failsafe_brakes_within_the_accel_limit_on_the_configured_yaw(
    cfg: SwarmConfig,
) -> None:
    cfg = cfg.model_copy(update={"control": cfg.control.model_copy(update={"yaw_deg": 90.0})})
    rig = _make_rig(cfg)
    try:
        await _airborne(rig)
        yaw = math.radians(90.0)
        assert rig.sent[-1][2].yaw_rad == pytest.approx(yaw)
        rig.controller_on[0] = False
        for _ in range(60):  # 1.2 s at 2 m/s north (the controller's output, as injected here)
            now = rig.clock.now()
            rig.state.setpoint.publish(
                Setpoint(now, "test", np.array([2.0, 0.0, 0.0]), np.zeros(3), yaw), now
            )
            await rig.clock.advance(0.02)
        assert rig.vehicle.state.vel_ned[0] == pytest.approx(2.0, abs=0.05)
        t_fault = rig.clock.now()
        rig.events.put_nowait(InternalEvent(Event.FAULT, "test fault"))
        await rig.clock.advance(2.5)
        assert rig.phase() == Phase.FAILSAFE
        s, c = cfg.safety, cfg.control
        fs = [(sp, v) for t, ph, sp, v in rig.sent if ph == Phase.FAILSAFE and t >= t_fault]
        assert len(fs) > 100
        demand = [
            float(np.linalg.norm(sp.acc_ned + (sp.vel_ned - v) / c.vehicle_tau_s)) for sp, v in fs
        ]
        assert max(demand) <= s.max_accel_mps2  # old code: ~13 m/s^2 on the first hold setpoint
        for sp, _ in fs:
            assert sp.yaw_rad == pytest.approx(yaw)  # old code: 0
            assert np.linalg.norm(sp.vel_ned) <= s.max_speed_mps + 1e-9
            assert np.linalg.norm(sp.acc_ned) <= s.max_accel_mps2 + 1e-9
        assert np.linalg.norm(rig.vehicle.state.vel_ned) < 0.05  # stopped
        stop = rig.vehicle.state.pos_ned.copy()
        await rig.clock.advance(2.0)  # and holds where it stopped, on the configured heading
        assert np.linalg.norm(rig.vehicle.state.pos_ned - stop) < 0.05
        assert rig.vehicle.state.yaw_rad == pytest.approx(yaw, abs=0.02)
    finally:
        await _close(rig)


async def _in_hold_with_an_estimate(rig: Rig, cfg: SwarmConfig) -> np.ndarray:
    """Airborne in hold with a (zero) estimate published: a formation start can be judged.
    Returns the swarm's airborne start positions."""
    await _airborne(rig)
    now = rig.clock.now()
    est = RelativeEstimate(now, "test", np.zeros((cfg.n_drones, 3)), (False,) * cfg.n_drones)
    rig.state.estimate.publish(est, now)
    return airborne_starts_ned(cfg)


async def test_formation_speed_beyond_the_formation_schema_is_refused(cfg: SwarmConfig) -> None:
    cfg = cfg.model_copy(
        update={
            "safety": cfg.safety.model_copy(update={"max_speed_mps": 6.0}),
            "formation": cfg.formation.model_copy(update={"size_m": 10.0, "accel_max_mps2": 4.0}),
        }
    )
    rig = _make_rig(cfg)
    try:
        starts = await _in_hold_with_an_estimate(rig, cfg)
        ack = await rig.command("formation_start", 5, speed_mps=5.5, start_positions_ned=starts)
        assert not ack.accepted
        assert ack.code == "bad_argument"
        assert "speed_mps" in ack.reason and "5.5" in ack.reason
        assert not rig.tasks[2].done()  # the flight task lives on
        assert rig.phase() == Phase.HOLD
        await rig.clock.advance(0.5)
        assert rig.phase() == Phase.HOLD and rig.autopilot.mode == "offboard"
    finally:
        await _close(rig)


async def test_formation_runs_from_the_operator_start_time(cfg: SwarmConfig) -> None:
    """The reference's time zero is the command's start time (on our clock), not the moment
    this drone heard the command; a start time far from now is refused."""
    rig = _make_rig(cfg)
    try:
        starts = await _in_hold_with_an_estimate(rig, cfg)
        now = rig.clock.now()
        far = await rig.command(
            "formation_start", 6, start_positions_ned=starts, start_t=now + 30.0
        )
        assert not far.accepted and far.code == "bad_argument"
        assert "formation start" in far.reason
        start = rig.clock.now() - 0.3  # the operator's start: before this drone heard it
        ack = await rig.command("formation_start", 7, start_positions_ned=starts, start_t=start)
        assert ack.accepted, ack.reason
        order = rig.state.phase.value().formation  # type: ignore[union-attr]
        assert order is not None and order.t0 == start
    finally:
        await _close(rig)


async def test_waiting_for_a_slow_px4_is_not_a_stall(cfg: SwarmConfig) -> None:
    """PX4 answering 6 s after start (within connect_timeout_s 10 s): the flight task beats
    meanwhile, so the supervisor sees no stall and the systemd watchdog keeps being pinged."""
    clock = VirtualClock()
    state = DroneState(0, cfg.n_drones)
    autopilot = SimAutopilot(VehicleModel(start_ned=(0.0, 0.0, 0.0)), clock)
    fast_connect = autopilot.connect

    async def slow_connect() -> None:
        await clock.sleep(6.0)
        await fast_connect()

    autopilot.connect = slow_connect  # type: ignore[method-assign]
    flight = FlightTask(cfg, state, autopilot, asyncio.Queue())
    faults = []
    sup = Supervisor(clock, on_fault=faults.append)
    sup.add(TaskSpec("flight", flight.run, stall_timeout_s=2.0, watchdog=True))
    runner = asyncio.create_task(sup.run())
    ok = []
    for _ in range(80):
        await clock.advance(0.1)
        ok.append(sup.watchdog_ok)
    assert faults == [] and all(ok)
    assert state.phase.value() is not None  # connected after 6 s and publishing its phase
    sup.request_stop()
    await clock.advance(1.0)
    assert await runner == 0


# -- a daemon stop while airborne lands first, with odometry still streaming to PX4 --


async def test_a_stop_while_airborne_lands_first_with_odometry_streaming(rig: Rig) -> None:
    await _airborne(rig)
    odometry: list[float] = []
    send, land = rig.autopilot.send_odometry, rig.autopilot.land

    async def send_odometry(vio: VioSample) -> None:
        odometry.append(rig.clock.now())
        await send(vio)

    async def land_with_a_lost_ack() -> None:  # MAVSDK retries the command after 0.5 s
        await rig.clock.sleep(0.7)
        await land()

    rig.autopilot.send_odometry = send_odometry  # type: ignore[method-assign]
    rig.autopilot.land = land_with_a_lost_ack  # type: ignore[method-assign]
    t0 = rig.clock.now()
    drain = asyncio.create_task(rig.flight.land_before_stop())
    await rig.clock.advance(0.05)
    assert rig.phase() == Phase.LANDING
    await rig.clock.advance(0.7)
    ack = await rig.command("takeoff", 9)  # nothing new is flown while the daemon stops
    assert (ack.accepted, ack.code) == (False, "stopping")
    assert wire_ack(ack, rig.flight).reason == Reason.STOPPING  # what the operator is told
    await rig.clock.advance(5.0)
    assert drain.done() and drain.exception() is None
    assert rig.phase() == Phase.LANDED
    assert not rig.vehicle.state.armed
    assert rig.vehicle.state.pos_ned[2] == pytest.approx(0.0, abs=0.02)
    landed_at = rig.flight.machine.history[-1].t
    streamed = [t for t in odometry if t0 <= t <= landed_at]
    # the external-vision odometry went on at its rate down to touch-down, through the 0.7 s
    # the flight task waited for land() (EKF2 drops vision after 0.4 s without)
    assert max(np.diff(streamed)) <= 1.0 / rig.flight.cfg.flight.odometry_rate_hz + 1e-6
    assert streamed[-1] >= landed_at - 0.05


async def test_a_stop_on_the_ground_returns_at_once_and_refuses_takeoff(rig: Rig) -> None:
    await rig.clock.advance(0.2)
    rig.events.put_nowait(InternalEvent(Event.INIT_DONE, "test"))
    await rig.clock.advance(0.1)
    assert rig.phase() == Phase.READY
    drain = asyncio.create_task(rig.flight.land_before_stop())
    await rig.clock.advance(0.0)
    assert drain.done()
    ack = await rig.command("takeoff", 3)
    assert (ack.accepted, ack.code) == (False, "stopping")
    assert not rig.vehicle.state.armed and "land" not in [c for c in rig.calls if rig.calls[c]]


async def test_a_stop_with_px4_unreachable_does_not_wait_for_a_landing_it_cannot_see(
    rig: Rig,
) -> None:
    await _airborne(rig)
    rig.autopilot.connected = False  # the MAVLink link is gone
    drain = asyncio.create_task(rig.flight.land_before_stop())
    await rig.clock.advance(0.1)
    assert drain.done() and drain.exception() is None
    assert rig.phase().airborne  # it never saw a touch-down: the forced stop's land() follows


async def test_a_take_off_that_never_reaches_its_height_fails_safe(rig: Rig) -> None:
    await rig.clock.advance(0.2)
    rig.events.put_nowait(InternalEvent(Event.INIT_DONE, "test"))
    await rig.clock.advance(0.1)
    step = rig.vehicle.step

    def weak_motors(dt: float) -> None:  # climbs to 0.4 m of the 1 m and no further
        step(dt)
        s = rig.vehicle.state
        if s.pos_ned[2] < -0.4:
            s.pos_ned[2], s.vel_ned[2] = -0.4, 0.0

    rig.vehicle.step = weak_motors  # type: ignore[method-assign]
    ack = await rig.command("takeoff", 1)
    assert ack.accepted
    t0 = rig.clock.now()
    timeout = rig.flight.cfg.flight.takeoff_timeout_s
    await rig.clock.advance(timeout - 0.5)
    assert rig.phase() == Phase.TAKING_OFF
    await rig.clock.advance(1.0)
    assert rig.phase() == Phase.FAILSAFE
    failsafe = rig.flight.machine.history[-1]
    assert failsafe.t - t0 == pytest.approx(timeout, abs=0.1)
    assert "take-off not at its height" in failsafe.reason


async def test_a_setpoint_past_the_safety_limits_is_clamped_before_px4(rig: Rig) -> None:
    await _airborne(rig)
    wild = Setpoint(
        rig.clock.now(), "buggy", np.array([30.0, 0.0, 0.0]), np.array([0, 40.0, 0]), 0.0
    )
    rig.sent.clear()
    await rig.flight._send(wild)
    (_, _, sent, _) = rig.sent[-1]
    safety = rig.flight.safety
    assert np.linalg.norm(sent.vel_ned) == pytest.approx(safety.max_speed_mps)
    assert np.linalg.norm(sent.acc_ned) == pytest.approx(safety.max_accel_mps2)
    assert sent.vel_ned[0] > 0 and sent.acc_ned[1] > 0  # directions kept
    assert rig.flight.setpoints_clamped == 1
