"""Assembles one drone's daemon tasks from the config and a set of driver ports.

The same function builds the flight daemon (hardware drivers), the SITL daemon (loopback
drivers) and each simulated drone (the simulator's models): only :class:`DronePorts` differs.

Tasks and their data (see :mod:`swarmd.daemon.state` for the topics)::

    vio        VioPort          -> vio
    ranging    RangingPort      -> ranges[j]      (Savitzky-Golay filtered for health)
    link.rx    radio Transport  -> peers[j], commands
    command.rx UDP Transport    -> commands       (operator channel, flight and SITL)
    link.tx    vio, detections, phase, plan, acks -> radio (state at comms.rate_hz, acks)
    camera     CameraPort + servo/attitude history -> detections
    servo      plan, estimate, vio -> ServoDevice -> servo
    estimator  vio, peers, detections, ranges -> estimate, frame
    planner    phase/reference or estimate -> plan
    controller phase, vio, estimate, plan -> setpoint
    flight     commands, events, every age -> AutopilotPort, phase, acks
"""

from __future__ import annotations

import asyncio
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import TypeVar

import numpy as np
import structlog

from swarmd import estimation, planning
from swarmd.comms.codec import SwarmCodec
from swarmd.comms.link import SwarmLink
from swarmd.comms.messages import Ack, Command, CommandKind, Reason, StateMessage
from swarmd.comms.transport import Transport
from swarmd.config import SwarmConfig
from swarmd.daemon.controller_task import ControllerTask
from swarmd.daemon.estimator_task import EstimatorTask
from swarmd.daemon.flight_task import FlightTask, InternalEvent
from swarmd.daemon.odometry_task import OdometryTask
from swarmd.daemon.planner_task import Planner, PlannerTask
from swarmd.daemon.ports import AutopilotPort, CameraPort, RangingPort, VioPort
from swarmd.daemon.ranging_health import RangingHealth
from swarmd.daemon.state import DroneState, OperatorAck, OperatorRequest
from swarmd.daemon.vision_tasks import (
    camera_loop,
    detection_publisher,
    feed_histories,
    feed_roi_hints,
    peer_yaws,
    pointing_source,
    servo_loop,
    threaded_camera,
)
from swarmd.estimation.range_filter import RangeFilter
from swarmd.planning import plan_attention
from swarmd.runtime.clock import Clock
from swarmd.runtime.datums import Detection, PeerReport, RangeSample, VioSample
from swarmd.runtime.supervisor import TaskContext, TaskSpec
from swarmd.servo.pointing import PointingController
from swarmd.servo.task import ServoDevice, ServoTask
from swarmd.vision import detect
from swarmd.vision.task import CameraTask, FrameSource, PushFrameSource, camera_task_from_config

log = structlog.get_logger(__name__)
_T = TypeVar("_T")

_KIND_TO_COMMAND = {
    CommandKind.TAKEOFF: "takeoff",
    CommandKind.FORMATION_START: "formation_start",
    CommandKind.FORMATION_STOP: "formation_stop",
    CommandKind.LAND: "land",
    CommandKind.HOLD: "hold",
    CommandKind.STATUS_REQUEST: "status",
}
_COMMAND_TO_KIND = {v: k for k, v in _KIND_TO_COMMAND.items()}
_ANSWERS_KEPT = 256


@dataclass
class DronePorts:
    """The drivers one drone's daemon runs on.

    The camera is either ``camera`` (frames delivered on the loop: SITL, simulation) or
    ``frame_source`` (a real camera: capture and detection in worker threads); with neither,
    the drone flies without vision.
    """

    vio: VioPort
    ranging: RangingPort
    radio: Transport
    autopilot: AutopilotPort
    servo: ServoDevice | None = None
    camera: CameraPort | None = None
    frame_source: FrameSource | None = None
    command: Transport | None = None  # the operator's IP channel when the radio is UWB


@dataclass
class DroneRuntime:
    """Everything built for one drone (the simulator and tests reach into it)."""

    state: DroneState
    events: asyncio.Queue[InternalEvent]
    codec: SwarmCodec
    link: SwarmLink
    command_link: SwarmLink | None
    flight: FlightTask
    estimator: EstimatorTask
    controller: ControllerTask
    planner: PlannerTask
    servo: ServoTask | None = None
    camera: CameraTask | None = None
    uwb_health: RangingHealth | None = None
    specs: list[TaskSpec] = field(default_factory=list)


class CommandInbox:
    """Turns verified operator commands into flight requests, once per command id.

    A command the operator re-sends (same id) is answered again with the cached ack, never
    executed twice; the cache is bounded.
    """

    def __init__(self, state: DroneState, clock: Clock) -> None:
        self.state = state
        self.clock = clock
        self.answered: OrderedDict[int, OperatorAck] = OrderedDict()
        self.pending: set[int] = set()

    def on_command(self, cmd: Command) -> None:
        ack = self.answered.get(cmd.command_id)
        if ack is not None:
            _put(self.state.acks, ack)
            return
        if cmd.command_id in self.pending:
            return
        self.pending.add(cmd.command_id)
        starts = cmd.start_positions_ned
        speed = (
            cmd.speed_mps if cmd.kind == CommandKind.FORMATION_START and cmd.speed_mps > 0 else None
        )
        req = OperatorRequest(
            self.clock.now(),
            "link",
            cmd.command_id,
            _KIND_TO_COMMAND[cmd.kind],
            speed_mps=speed,
            start_positions_ned=None if starts is None else np.asarray(starts, dtype=np.float64),
            start_t=cmd.start_t,
        )
        _put(self.state.commands, req)

    def answered_with(self, ack: OperatorAck) -> None:
        self.pending.discard(ack.command_id)
        self.answered[ack.command_id] = ack
        while len(self.answered) > _ANSWERS_KEPT:
            self.answered.popitem(last=False)


def stall_limit_s(period_s: float, floor_s: float) -> float:
    """A periodic task's stall limit: three of its periods, and never under ``floor_s``."""
    return max(floor_s, 3.0 * period_s)


def prepare_kernels(n_drones: int) -> None:
    """Compile (or load from the disk cache) the numeric kernels a drone of a swarm of
    ``n_drones`` will run: seconds when cold, so never on the event loop in flight."""
    estimation.prepare()
    planning.prepare(n_drones)
    detect.prepare()


def build_drone(
    cfg: SwarmConfig,
    index: int,
    ports: DronePorts,
    clock: Clock,
    *,
    key: bytes,
    planner: Planner = plan_attention,
) -> DroneRuntime:
    """Build drone ``index``'s state, links and supervised task specs (``planner``: see
    :class:`~swarmd.daemon.planner_task.PlannerTask`)."""
    state = DroneState(index, cfg.n_drones)
    events: asyncio.Queue[InternalEvent] = asyncio.Queue(32)
    codec = SwarmCodec(
        key=key,
        swarm_id=cfg.swarm.id,
        self_index=index,
        n_drones=cfg.n_drones,
        max_payload=cfg.comms.max_payload_bytes,
        replay_window_s=cfg.comms.replay_window_s,
        resync_after_s=cfg.comms.resync_after_s,
    )
    flight = FlightTask(cfg, state, ports.autopilot, events, clock)
    inbox = CommandInbox(state, clock)

    def on_peer(report: PeerReport) -> None:
        topic = state.peers.get(report.peer)
        if topic is not None:
            topic.publish(report, clock.now())

    link = SwarmLink(
        codec, ports.radio, clock, source="radio", min_latency_s=cfg.comms.min_latency_s,
        peer_timeout_s=cfg.safety.peer_timeout_s, on_peer=on_peer, on_command=inbox.on_command,
    )  # fmt: skip
    command_link = None
    if ports.command is not None:
        command_link = SwarmLink(
            codec, ports.command, clock, source="command", on_command=inbox.on_command
        )
    rt = DroneRuntime(
        state, events, codec, link, command_link, flight,
        EstimatorTask(cfg, state, events), ControllerTask(cfg, state, events), PlannerTask(cfg, state, planner),
    )  # fmt: skip

    async def vio_task(ctx: TaskContext) -> None:
        async for sample in ports.vio.samples():
            ctx.beat()
            state.vio.publish(sample, ctx.clock.now())
            if ctx.stopping.is_set():
                return

    async def ranging_task(ctx: TaskContext) -> None:
        filters = {
            j: RangeFilter(cfg.estimator.range_filter, max_range_m=cfg.estimator.max_range_m)
            for j in state.neighbours
        }
        async for r in ports.ranging.ranges():
            flt = filters.get(r.peer)
            if flt is None:
                log.warning("ranging.unknown_peer", peer=r.peer)
                continue
            out = flt.push(r.t, r.dist_m)
            sample = RangeSample(
                r.t, "uwb", r.peer, r.dist_m, out.filtered_m, r.rx_rssi_dbm, r.fp_rssi_dbm
            )
            state.ranges[r.peer].publish(sample, ctx.clock.now())
            if ctx.stopping.is_set():
                return

    async def link_rx(ctx: TaskContext) -> None:
        await link.run()

    async def command_rx(ctx: TaskContext) -> None:
        assert command_link is not None
        await command_link.run()

    # The detections broadcast are the latest camera frame's, never older than two frame periods
    # (+ capture latency): a camera that sees nothing, or is blind, publishes no new frame, and
    # its last detections must not be relayed as current.
    cam = cfg.drone(index).camera
    detection_max_age_s = 2.0 / cam.fps + cam.capture_latency_s

    def at_message_time(d: Detection, vio: VioSample, now: float) -> Detection:
        """``p_ij`` carried from its capture time to the message's (``vio.t``) with the relative
        velocity: receivers take a neighbour's detection as measured at the message time."""
        peer = state.peers[d.peer].value() if d.peer in state.peers else None
        if peer is None or now - peer.t > cfg.safety.peer_timeout_s:
            return d
        return d.at(vio.t, np.asarray(peer.vel_ned) - vio.vel_ned)

    def own_state(tick: float) -> StateMessage | None:
        vio = state.vio.value()
        if vio is None:
            return None
        now = clock.now()
        frame = state.detections.value()
        detections = []
        if frame is not None and now - frame.t <= detection_max_age_s:
            detections = [at_message_time(d, vio, now) for d in frame.detections.values()]
        phase = state.phase.value()
        plan = state.plan.value()
        offset = state.frame.value()
        return link.state_from(
            vio,
            detections,
            phase=phase.phase if phase is not None else "idle",
            plan_version=plan.version if plan is not None else 0,
            frame_offset_ned=None
            if offset is None or offset.source == "config"
            else offset.offset_ned,
        )

    async def link_tx(ctx: TaskContext) -> None:
        def build(tick: float) -> StateMessage | None:
            ctx.beat()
            return own_state(tick)

        async def acks() -> None:
            while True:
                ack = await state.acks.get()
                inbox.answered_with(ack)
                wire = wire_ack(ack, flight)
                await link.send(wire)
                if command_link is not None:
                    await command_link.send(wire)

        ack_task = asyncio.create_task(acks())
        try:
            await link.broadcast(1.0 / cfg.comms.rate_hz, build)
        finally:
            ack_task.cancel()

    rt.uwb_health = RangingHealth(cfg, state)
    vision_specs: list[TaskSpec] = []
    d = cfg.drone(index)
    if ports.servo is not None:
        pointing = PointingController.from_config(d.servo, d.camera, cfg.vision)
        rt.servo = ServoTask(
            ports.servo,
            pointing,
            pointing_source(cfg, state, pointing),
            clock,
            readings=state.servo,
            rate_hz=cfg.vision.servo_rate_hz,
            unresponsive_s=cfg.vision.servo_unresponsive_s,
        )
        vision_specs.append(
            TaskSpec(
                "servo",
                servo_loop(rt.servo),
                stall_timeout_s=stall_limit_s(1.0 / cfg.vision.servo_rate_hz, 1.0),
            )
        )
    if ports.camera is not None or ports.frame_source is not None:
        source = ports.frame_source if ports.frame_source is not None else PushFrameSource()
        rt.camera = camera_task_from_config(
            cfg,
            index,
            source,
            clock,
            detection_publisher(state, clock),
            peer_yaw=peer_yaws(state, clock, cfg.safety.peer_timeout_s),
        )
        feed_histories(state, rt.camera)
        feed_roi_hints(state, rt.camera, 1.0 / d.camera.fps)
        if ports.camera is not None:
            vision_specs.append(TaskSpec("camera", camera_loop(ports.camera, rt.camera)))
        else:
            vision_specs.append(
                TaskSpec("camera", threaded_camera(rt.camera), stall_timeout_s=None)
            )
    rt.specs = [
        # vio, ranging, camera and the links wait on their sensors: a silent sensor is stale data
        # (the flight task's business), not a stuck task; clock-driven tasks have stall limits
        TaskSpec("vio", vio_task, cancel_on_stop=True),
        *(
            []
            if cfg.vio.backend == "px4"  # PX4 has its own odometry
            else [
                TaskSpec(
                    "odometry",
                    OdometryTask(cfg, state, ports.autopilot).run,
                    after=("vio",),
                    stall_timeout_s=stall_limit_s(1.0 / cfg.flight.odometry_rate_hz, 1.0),
                    cancel_on_stop=True,
                )
            ]
        ),
        TaskSpec("ranging", ranging_task, cancel_on_stop=True),
        TaskSpec(
            "ranging.health",
            rt.uwb_health.run,
            after=("ranging",),
            stall_timeout_s=2.0,
            cancel_on_stop=True,
        ),
        TaskSpec("link.rx", link_rx, cancel_on_stop=True),
        *(
            [TaskSpec("command.rx", command_rx, cancel_on_stop=True)]
            if command_link is not None
            else []
        ),
        TaskSpec(
            "link.tx",
            link_tx,
            after=("vio",),
            stall_timeout_s=stall_limit_s(1.0 / cfg.comms.rate_hz, 1.0),
            cancel_on_stop=True,
        ),
        TaskSpec(
            "estimator",
            rt.estimator.run,
            after=("vio", "ranging", "link.rx"),
            stall_timeout_s=stall_limit_s(1.0 / cfg.estimator.rate_hz, 1.0),
        ),
        TaskSpec(
            "planner",
            rt.planner.run,
            after=("estimator",),
            stall_timeout_s=stall_limit_s(cfg.gap.replan_period_s, 2.0),
            cancel_on_stop=True,
        ),
        TaskSpec(
            "controller",
            rt.controller.run,
            after=("estimator", "planner"),
            stall_timeout_s=stall_limit_s(1.0 / cfg.control.rate_hz, 1.0),
        ),
        TaskSpec(
            "flight",
            flight.run,
            after=("controller",),
            # one tick may wait for PX4 up to command_timeout_s (arm, offboard, land)
            stall_timeout_s=stall_limit_s(1.0 / cfg.flight.setpoint_rate_hz, 2.0)
            + cfg.flight.command_timeout_s,
            watchdog=True,
            drain=flight.land_before_stop,
            drain_timeout_s=cfg.flight.stop_land_timeout_s,
        ),
        *vision_specs,
    ]
    return rt


def _put(queue: asyncio.Queue[_T], item: _T) -> None:
    try:
        queue.put_nowait(item)
    except asyncio.QueueFull:
        log.error("daemon.queue_full", item=type(item).__name__)


def wire_ack(ack: OperatorAck, flight: FlightTask) -> Ack:
    """The radio form of a flight-task answer, with this drone's status figures."""
    status = flight.autopilot.status()
    pos = flight.common_position()
    return Ack(
        t=ack.t,
        command_id=ack.command_id,
        kind=_COMMAND_TO_KIND.get(ack.command, CommandKind.STATUS_REQUEST),
        accepted=ack.accepted,
        reason=Reason[ack.code.upper()],
        phase=ack.phase,
        battery_v=status.battery_v,
        estimate_quality=flight.estimate_quality(ack.t),
        link_quality=flight.link_quality(ack.t),
        pos_ned=None if pos is None else (float(pos[0]), float(pos[1]), float(pos[2])),
    )
