"""Camera and servo wiring: who the camera looks at, and detections into the shared state.

Pointing (:func:`pointing_source`): in formation and hold, the camera follows the drone GAP
assigned (``plan.targets[self]``), aimed with the estimate where known and the desired geometry
elsewhere. On the ground, before and during initialization, it looks at the neighbour nearest the
middle of the others' nominal bearings: with a ~150 deg lens that frames all of a small swarm,
so both cameras of every pair scan each other, as the initialization needs.

Detections: the camera's frames go through :class:`swarmd.vision.task.CameraTask` (in flight its
capture and detection threads; in simulation :meth:`CameraTask.handle` on the loop), whose servo
and attitude histories are fed here from the ``servo`` and ``vio`` topics, and its search
windows from the ``estimate`` topic.
"""

from __future__ import annotations

import math
from collections.abc import Awaitable, Callable, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from swarmd.config import SwarmConfig
from swarmd.daemon.planner_task import nominal_positions_ned
from swarmd.daemon.ports import CameraPort
from swarmd.daemon.state import DetectionFrame, DroneState
from swarmd.runtime.clock import Clock, ticks
from swarmd.runtime.datums import Detection, RelativeEstimate
from swarmd.runtime.supervisor import TaskContext
from swarmd.servo.pointing import PointingController, PointingInput, pointing_input
from swarmd.servo.task import PointingSource, ServoTask
from swarmd.vision.task import CameraTask

_GROUND_PHASES = frozenset({"idle", "initializing", "ready", "landed"})


def scan_target(nominal_ned: NDArray[np.float64], i: int) -> int:
    """The neighbour whose nominal bearing is closest to the mean bearing of all neighbours."""
    rel = nominal_ned - nominal_ned[i]
    others = [j for j in range(len(nominal_ned)) if j != i]
    unit = np.array([rel[j, :2] / max(1e-9, float(np.linalg.norm(rel[j, :2]))) for j in others])
    mean = unit.mean(axis=0)
    if float(np.linalg.norm(mean)) < 1e-6:
        return others[0]
    return others[int(np.argmax(unit @ mean))]


def pointing_source(
    cfg: SwarmConfig, state: DroneState, controller: PointingController | None = None
) -> PointingSource:
    """The servo task's source: whom to look at and where everyone is, at time ``t``.

    In fixed-vision mode (the paper's baseline) the camera still scans on the ground -- the
    initialization needs every pair seen -- and is held at its mount angle once airborne.
    """
    i = state.self_index
    nominal = nominal_positions_ned(cfg)
    scan_peer = scan_target(nominal, i)

    def source(t: float) -> PointingInput | None:
        vio = state.vio.value()
        if vio is None:
            return None
        phase = state.phase.value()
        if controller is not None and cfg.vision.mode == "fixed":
            on_ground = phase is None or phase.phase in _GROUND_PHASES
            controller.mode = "active" if on_ground else "fixed"
        est = state.estimate.value()
        desired = nominal - nominal[i]
        if phase is not None and phase.formation is not None and phase.phase == "formation":
            ref = phase.formation.reference.at(t - phase.formation.t0)
            desired = ref.pos_ned - ref.pos_ned[i]
        plan = state.plan.value()
        if phase is None or phase.phase in _GROUND_PHASES or plan is None:
            peer = scan_peer
        else:
            peer = plan.targets[i]
        return pointing_input(peer, vio.yaw_rad, desired, None if est is None else est.rel_pos_ned)

    return source


def detection_publisher(state: DroneState, clock: Clock) -> Callable[[Sequence[Detection]], None]:
    """``on_detections`` for the camera task: one :class:`DetectionFrame` per frame."""

    def publish(detections: Sequence[Detection]) -> None:
        if not detections:
            return
        t = max(d.t for d in detections)
        frame = DetectionFrame(t, "camera", {d.peer: d for d in detections})
        state.detections.publish(frame, clock.now())

    return publish


def peer_yaws(
    state: DroneState, clock: Clock, max_age_s: float
) -> Callable[[], Mapping[int, float]]:
    """The neighbours' broadcast yaw, from reports at most ``max_age_s`` old (it sharpens the
    camera's drone-centre estimate; a stale yaw would bias it with a confident sigma)."""

    def yaws() -> Mapping[int, float]:
        now = clock.now()
        out = {}
        for j, topic in state.peers.items():
            rep = topic.value()
            if rep is not None and now - rep.t <= max_age_s:
                out[j] = rep.yaw_rad
        return out

    return yaws


def servo_loop(task: ServoTask) -> Callable[[TaskContext], Awaitable[None]]:
    """The servo task's fixed-rate loop under the supervisor (beats, stops on request)."""

    async def run(ctx: TaskContext) -> None:
        async for tick in ticks(ctx.clock, task.period_s):
            ctx.beat()
            if ctx.stopping.is_set():
                return
            await task.step(tick)

    return run


def camera_loop(port: CameraPort, camera: CameraTask) -> Callable[[TaskContext], Awaitable[None]]:
    """Frames delivered on the loop (SITL, simulation): markers -> detections at frame time.

    A frame with an image is searched by the camera task's own detector (inline); a frame of
    already-measured markers goes straight to the same measurement step.
    """

    async def run(ctx: TaskContext) -> None:
        while not ctx.stopping.is_set():
            frame = await port.next_frame()
            ctx.beat()
            if frame.image is not None:
                markers = list(camera.processor.process(frame.image, camera.roi_hints()))
            else:
                markers = list(frame.markers)
            detections = camera.handle(frame.t, markers)
            if detections:
                camera.on_detections(detections)

    return run


def threaded_camera(camera: CameraTask) -> Callable[[TaskContext], Awaitable[None]]:
    """A real camera: capture and detection threads (:meth:`CameraTask.run`)."""

    async def run(ctx: TaskContext) -> None:
        ctx.worker_cpu = lambda: camera.worker_cpu_s
        await camera.run()

    return run


def feed_roi_hints(state: DroneState, camera: CameraTask, period_s: float) -> None:
    """Aim the detector's search windows where the estimate puts the neighbours, at most once
    per ``period_s`` (a frame): a neighbour coming back into view, after a servo swing say, is
    searched for in a window instead of the whole frame (the full-frame pass still runs every
    ``vision.roi_full_frame_every`` frames)."""
    last = -math.inf

    def hint(est: RelativeEstimate) -> None:
        nonlocal last
        if est.t - last >= period_s:
            last = est.t
            camera.predict_from(est.rel_pos_ned, est.t)

    state.estimate.subscribe(hint)


def feed_histories(state: DroneState, camera: CameraTask) -> None:
    """Feed every servo reading and VIO sample into the camera's interpolation histories."""
    state.servo.subscribe(camera.push_servo)
    state.vio.subscribe(camera.push_vio)
