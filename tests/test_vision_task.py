"""Camera task: worker threads, frame dropping, synchronisation at image time, OpenCV capture."""

from __future__ import annotations

import asyncio
import math
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import pytest

from swarmd.config import load_config
from swarmd.daemon.state import DroneState
from swarmd.daemon.vision_tasks import feed_roi_hints
from swarmd.runtime.clock import MonotonicClock, VirtualClock
from swarmd.runtime.datums import Detection, RelativeEstimate, ServoReading, VioSample, VioStatus
from swarmd.runtime.state import Topic
from swarmd.vision import (
    Attitude,
    AttitudeHistory,
    CameraError,
    CameraModel,
    CameraMount,
    CameraTask,
    DetectionBuilder,
    DetectionPipeline,
    DronePose,
    Frame,
    FrameSource,
    GeometricCamera,
    MarkerDetection,
    OpenCvFrameSource,
    PushFrameSource,
    RenderedCamera,
    ServoHistory,
    camera_task_from_config,
    topic_publisher,
)
from swarmd.vision.config import CameraConfig

CAMERA = CameraModel(305.6, 305.6, 400.0, 300.0, distortion=(0.0,) * 4, model="fisheye")
MOUNT = CameraMount((0.0, 0.0, -0.08), 0.03)
R = 0.12
OBSERVER = DronePose(1, np.zeros(3))
TARGET = DronePose(2, np.array([1.6, 0.3, -0.08]), Attitude(yaw_rad=math.pi))
ZERO = np.zeros(3)


class ListSource:
    """Frames from a list, optionally paced (real time), then end of stream."""

    def __init__(self, frames: Sequence[Frame], period_s: float = 0.0) -> None:
        self.frames = list(frames)
        self.period_s = period_s
        self.closed = threading.Event()

    def read(self) -> Frame | None:
        if self.period_s:
            self.closed.wait(self.period_s)
        if not self.frames or self.closed.is_set():
            return None
        return self.frames.pop(0)

    def close(self) -> None:
        self.closed.set()


class FailingSource(ListSource):
    def read(self) -> Frame | None:
        raise CameraError("cable unplugged")


class SlowPipeline(DetectionPipeline):
    def process(
        self, gray: np.ndarray, hints: Sequence[tuple[float, float, float]] = ()
    ) -> list[MarkerDetection]:
        time.sleep(0.02)
        return super().process(gray, hints)


def _frames(n: int, t0: float = 10.0, dt: float = 1 / 30) -> list[Frame]:
    rc = RenderedCamera(CAMERA, MOUNT, marker_size_m=0.1, body_radius_m=R, seed=2)
    img = rc.render(OBSERVER, 0.0, [OBSERVER, TARGET])
    return [Frame(t0 + k * dt, k + 1, img) for k in range(n)]


def _builder() -> DetectionBuilder:
    return DetectionBuilder(
        self_index=0, marker_to_index={1: 0, 2: 1}, mount=MOUNT, body_radius_m=R, max_range_m=6.0
    )


def _task(
    source: FrameSource, out: list[Detection], *, sync_wait_s: float = 0.05, slow: bool = False
) -> CameraTask:
    cls = SlowPipeline if slow else DetectionPipeline
    return CameraTask(
        source,
        cls(CAMERA, 0.1),
        _builder(),
        MonotonicClock(),
        out.extend,
        servo_history=ServoHistory(),
        attitude_history=AttitudeHistory(),
        sync_wait_s=sync_wait_s,
    )


def _feed(task: CameraTask, t0: float, t1: float, dt: float = 0.005) -> None:
    for k in range(int((t1 - t0) / dt) + 1):
        t = t0 + k * dt
        task.push_servo(ServoReading(t, "servo", 0.0))
        task.push_vio(VioSample(t, "vio", ZERO, ZERO))


async def test_publishes_detections_stamped_with_the_frame_time() -> None:
    out: list[Detection] = []
    frames = _frames(5)
    task = _task(ListSource(frames, period_s=0.05), out)
    _feed(task, 9.9, 10.5)
    await asyncio.wait_for(task.run(), 10.0)
    assert len(out) == task.counters["frames"] == 5 - task.frames_dropped >= 3
    assert {d.t for d in out} <= {f.t for f in frames}
    assert {d.peer for d in out} == {1}
    for d in out:
        assert float(np.linalg.norm(d.rel_pos_ned - TARGET.pos_ned)) < 0.03 * 1.6
    assert task.counters["detections"] == len(out)


async def test_the_worker_threads_cpu_is_counted() -> None:
    out: list[Detection] = []
    task = _task(ListSource(_frames(5), period_s=0.05), out)
    _feed(task, 9.9, 10.5)
    cpu0 = time.process_time()
    await asyncio.wait_for(task.run(), 10.0)
    assert task.counters["frames"] >= 3
    # each searched 800x600 frame costs the detection thread milliseconds (>= 0.5 ms even on ROIs)
    assert 0.5e-3 * task.counters["frames"] < task.worker_cpu_s <= time.process_time() - cpu0


async def test_drops_frames_instead_of_queueing_when_detection_is_slow() -> None:
    out: list[Detection] = []
    task = _task(ListSource(_frames(30), period_s=0.002), out, slow=True)
    _feed(task, 9.9, 11.0)
    await asyncio.wait_for(task.run(), 10.0)
    processed = task.counters["frames"]
    assert task.frames_dropped > 0
    assert processed + task.frames_dropped == 30
    assert processed < 30 and len(out) == processed


async def test_frames_outside_the_histories_are_dropped_and_counted() -> None:
    out: list[Detection] = []
    task = _task(ListSource(_frames(3), period_s=0.02), out, sync_wait_s=0.01)
    _feed(task, 11.0, 11.2)  # samples only after the frames
    await asyncio.wait_for(task.run(), 10.0)
    assert out == []
    assert task.counters["unsynced"] == task.counters["frames"] >= 1


async def test_waits_for_samples_newer_than_the_frame() -> None:
    out: list[Detection] = []
    task = _task(ListSource(_frames(1, t0=10.0)), out, sync_wait_s=2.0)
    _feed(task, 9.9, 9.9)  # one old sample: the frame at 10.0 is not covered yet

    async def late_samples() -> None:
        await asyncio.sleep(0.05)
        _feed(task, 9.95, 10.05)

    feeder = asyncio.create_task(late_samples())
    await asyncio.wait_for(task.run(), 10.0)
    await feeder
    assert len(out) == 1 and task.counters["unsynced"] == 0


async def test_camera_failure_raises() -> None:
    task = _task(FailingSource([]), [])
    with pytest.raises(CameraError, match="cable unplugged"):
        await asyncio.wait_for(task.run(), 10.0)


class GlitchOnceSource(ListSource):
    """A USB camera that fails once, then (reopened, as LazyFrameSource does) delivers again."""

    def __init__(self, frames: Sequence[Frame], period_s: float) -> None:
        super().__init__(frames, period_s)
        self.failed = False

    def read(self) -> Frame | None:
        if not self.failed:
            self.failed = True
            raise CameraError("USB glitch")
        return super().read()

    def close(self) -> None:  # closed by the failed run; the next read opens the device again
        pass


async def test_a_restarted_camera_task_delivers_again_after_a_fault() -> None:
    """The supervisor restarts the same CameraTask after a camera fault: its second run must
    process frames, not return at once on the first run's closed mailbox or stale end."""
    out: list[Detection] = []
    task = _task(GlitchOnceSource(_frames(5), period_s=0.05), out)
    _feed(task, 9.9, 10.5)
    with pytest.raises(CameraError, match="USB glitch"):
        await asyncio.wait_for(task.run(), 10.0)
    await asyncio.wait_for(task.run(), 10.0)  # the stream ends after its 5 frames
    assert task.counters["frames"] >= 3 and len(out) == task.counters["frames"]


def test_lost_vio_never_enters_the_attitude_history() -> None:
    task = _task(ListSource([]), [])
    task.push_vio(VioSample(1.0, "vio", ZERO, ZERO, yaw_rad=0.3))
    task.push_vio(VioSample(1.01, "vio", ZERO, ZERO, yaw_rad=2.5, status=VioStatus.LOST))
    assert task.counters["attitude_rejected"] == 1
    assert task.attitude_history.attitude_at(1.0).yaw_rad == pytest.approx(0.3)
    # the newest attitude is still the last good one: nothing towards the LOST yaw 2.5
    assert task.attitude_history.attitude_at(1.01).yaw_rad == pytest.approx(0.3)


def test_servo_angle_and_attitude_interpolated_at_the_image_time() -> None:
    """The servo sweeps at 2 rad/s, the body yaws at 1 rad/s; encoder at 50 Hz and attitude at
    200 Hz never coincide with the frame: p_ij is right only with the values at t_img."""
    t_img = 20.013
    servo_rate, yaw_rate = 2.0, 1.0
    servo_at = lambda t: 0.3 + servo_rate * (t - 20.0)  # noqa: E731
    yaw_at = lambda t: 1.0 + yaw_rate * (t - 20.0)  # noqa: E731
    att = Attitude(0.02, -0.03, yaw_at(t_img))
    observer = DronePose(1, np.zeros(3), att)
    bearing = att.yaw_rad + servo_at(t_img)
    rel = 2.0 * np.array([math.cos(bearing), math.sin(bearing), 0.0])
    target = DronePose(2, rel, Attitude(yaw_rad=bearing + math.pi))
    geo = GeometricCamera(
        CAMERA, MOUNT, marker_size_m=0.1, body_radius_m=R, pixel_sigma_px=0.0, min_marker_px=-1e9
    )
    markers = geo.observe(observer, servo_at(t_img), [observer, target])
    task = CameraTask(
        ListSource([]),
        DetectionPipeline(CAMERA, 0.1),
        _builder(),
        VirtualClock(),
        lambda _: None,
        servo_history=ServoHistory(),
        attitude_history=AttitudeHistory(),
    )
    for k in range(10):
        t = 19.93 + 0.02 * k
        task.push_servo(ServoReading(t, "servo", servo_at(t)))
    for k in range(40):
        t = 19.9011 + 0.005 * k
        task.push_vio(VioSample(t, "vio", ZERO, ZERO, 0.02, -0.03, yaw_at(t)))
    (d,) = task.handle(t_img, markers)
    np.testing.assert_allclose(d.rel_pos_ned, rel, atol=3e-3)
    # with the last encoder sample before the frame (3 ms .. 20 ms old) it would be off
    stale = _builder().build(t_img, markers, servo_at(19.99), att)[0]
    assert float(np.linalg.norm(stale.rel_pos_ned - rel)) > 0.04


def test_opencv_source_reads_a_video_file(tmp_path: Path) -> None:
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (800, 600))
    assert writer.isOpened()
    frames = _frames(4)
    for f in frames:
        writer.write(cv2.cvtColor(f.image, cv2.COLOR_GRAY2BGR))
    writer.release()
    clock = VirtualClock(start=50.0)
    src = OpenCvFrameSource(CameraConfig(device=str(path), capture_latency_s=0.01), clock)
    got = []
    while (f := src.read()) is not None:
        got.append(f)
    src.close()
    assert len(got) == 4
    assert [f.seq for f in got] == [1, 2, 3, 4]
    assert all(f.t == pytest.approx(49.99) for f in got)
    assert got[0].image.shape == (600, 800) and got[0].image.dtype == np.uint8
    assert float(np.abs(got[0].image.astype(float) - frames[0].image).mean()) < 6.0
    small = OpenCvFrameSource(CameraConfig(device=str(path), width_px=640, height_px=480), clock)
    with pytest.raises(CameraError, match="delivers 800x600"):
        small.read()
    small.close()
    with pytest.raises(CameraError, match="cannot open"):
        OpenCvFrameSource(CameraConfig(device=str(tmp_path / "missing.avi")), clock)


def test_task_from_config(circle4_path: Path) -> None:
    cfg = load_config(circle4_path)
    task = camera_task_from_config(cfg, 2, ListSource([]), MonotonicClock(), lambda _: None)
    assert task.servo_history is not None
    assert task.builder.self_index == 2 and task.builder.own_marker_ids == {3}
    # fixed vision still reads the encoder: the camera scans on the ground for the initialization
    fixed = cfg.model_copy(update={"vision": cfg.vision.model_copy(update={"mode": "fixed"})})
    task = camera_task_from_config(fixed, 0, ListSource([]), MonotonicClock(), print)
    assert isinstance(task.servo_history, ServoHistory)


class VerySlowPipeline(DetectionPipeline):
    def process(
        self, gray: np.ndarray, hints: Sequence[tuple[float, float, float]] = ()
    ) -> list[MarkerDetection]:
        time.sleep(0.3)
        return super().process(gray, hints)


async def test_detection_never_blocks_the_event_loop() -> None:
    out: list[Detection] = []
    task = CameraTask(
        ListSource(_frames(3), period_s=0.01),
        VerySlowPipeline(CAMERA, 0.1),
        _builder(),
        MonotonicClock(),
        out.extend,
        servo_history=None,  # fixed camera
        attitude_history=AttitudeHistory(),
    )
    _feed(task, 9.9, 10.2)
    gaps: list[float] = []

    async def ticker() -> None:
        last = time.perf_counter()
        while True:
            await asyncio.sleep(0.005)
            now = time.perf_counter()
            gaps.append(now - last)
            last = now

    tick = asyncio.create_task(ticker())
    await asyncio.wait_for(task.run(), 10.0)
    tick.cancel()
    assert out and len(gaps) > 20
    assert max(gaps) < 0.2  # one detection takes 0.3 s


async def test_cancel_stops_the_workers_and_closes_the_source() -> None:
    frames = _frames(1)
    source = ListSource(frames * 1000, period_s=0.01)
    task = _task(source, [])
    runner = asyncio.create_task(task.run())
    await asyncio.sleep(0.1)
    runner.cancel()
    with pytest.raises(asyncio.CancelledError):
        await runner
    assert source.closed.is_set()
    assert task.counters["frames"] >= 1


async def test_push_source_feeds_the_task_from_a_producer_thread() -> None:
    """The simulator's path: rendered frames pushed from its own thread."""
    out: list[Detection] = []
    source = PushFrameSource()
    task = _task(source, out)
    _feed(task, 9.9, 10.5)
    frames = _frames(4, dt=0.05)

    def produce() -> None:
        for f in frames:
            source.push(f)
            time.sleep(0.05)
        source.close()

    producer = threading.Thread(target=produce)
    producer.start()
    await asyncio.wait_for(task.run(), 10.0)
    producer.join()
    assert [d.t for d in out] == pytest.approx([f.t for f in frames][: len(out)])
    assert len(out) + source.replaced + task.frames_dropped >= 3


def _predicting_task() -> CameraTask:
    """A camera task that can predict windows (camera model, servo and attitude histories)."""
    return CameraTask(
        ListSource([]),
        DetectionPipeline(CAMERA, 0.1),
        _builder(),
        VirtualClock(),
        lambda _: None,
        servo_history=ServoHistory(),
        attitude_history=AttitudeHistory(),
        camera=CAMERA,
    )


def test_roi_hints_from_the_estimate() -> None:
    task = _predicting_task()
    rel = np.array([[0.0, 0.0, 0.0], TARGET.pos_ned, [np.nan] * 3, [-2.0, 0.0, 0.0]])
    assert task.predict_from(rel, 10.0) == 0  # no servo/attitude yet
    _feed(task, 9.9, 10.1)
    assert task.predict_from(rel, 10.0) == 1  # own row, NaN row and the drone behind skipped
    (u, v, size), *_ = task._hints
    px, _ = CAMERA.project(MOUNT.frd_to_cam(TARGET.pos_ned, 0.0).reshape(1, 3))
    assert math.dist((u, v), px[0]) < 1e-6
    assert size == pytest.approx(
        2 * R * CAMERA.fx / float(np.linalg.norm(MOUNT.frd_to_cam(TARGET.pos_ned, 0.0)))
    )


def test_the_daemon_aims_the_windows_from_each_estimate_at_most_once_a_frame() -> None:
    task = _predicting_task()
    _feed(task, 9.9, 10.3)
    state = DroneState(0, 4)
    feed_roi_hints(state, task, 1.0 / 30.0)
    ahead = np.array([[0.0, 0.0, 0.0], TARGET.pos_ned, [np.nan] * 3, [np.nan] * 3])

    def estimate(t: float, rel: np.ndarray) -> None:
        state.estimate.publish(RelativeEstimate(t, "test", rel, (False,) * 4), t)

    estimate(10.0, ahead)
    assert len(task.roi_hints()) == 1
    estimate(10.02, np.full((4, 3), np.nan))  # within the frame period: not re-aimed
    assert len(task.roi_hints()) == 1
    estimate(10.04, np.full((4, 3), np.nan))  # a frame later: nobody expected in view
    assert task.roi_hints() == []


async def test_topic_publisher_routes_detections_by_peer() -> None:
    clock = VirtualClock(start=3.0)
    topics = {1: Topic[Detection]("det1"), 2: Topic[Detection]("det2")}
    out: list[Detection] = []
    task = _task(ListSource(_frames(1)), out)
    task.on_detections = topic_publisher(topics, clock)
    _feed(task, 9.9, 10.2)
    await asyncio.wait_for(task.run(), 10.0)
    snap = topics[1].latest
    assert snap is not None and snap.value.peer == 1 and snap.received_at == 3.0
    assert snap.value.t == pytest.approx(10.0)
    assert topics[2].latest is None


async def test_rejections_merge_frame_marker_and_detector_counts(circle4_path: Path) -> None:
    cfg = load_config(circle4_path)  # marker ids 1..4; TARGET carries id 2 = drone 1
    frames = _frames(3)
    task = camera_task_from_config(
        cfg, 0, ListSource(frames, period_s=0.02), MonotonicClock(), print
    )
    task.processor.detector.unwanted[17] += 2  # type: ignore[attr-defined]
    _feed(task, 9.9, 10.3)
    await asyncio.wait_for(task.run(), 10.0)
    r = task.rejections()
    assert r["unknown_id"] >= 2 and r["dropped"] == task.frames_dropped
    assert r["unsynced"] == 0


def test_peer_yaws_leave_out_reports_older_than_the_limit() -> None:
    from swarmd.daemon.vision_tasks import peer_yaws
    from swarmd.runtime.datums import PeerReport

    clock = VirtualClock(10.0)
    state = DroneState(0, 3)
    for j, t in ((1, 9.5), (2, 7.0)):  # drone 2 last heard 3 s ago
        rep = PeerReport(t, "link", j, 1, ZERO, ZERO, yaw_rad=0.1 * j)
        state.peers[j].publish(rep, t)
    assert peer_yaws(state, clock, 2.0)() == {1: pytest.approx(0.1)}


class SlowCloseSource(ListSource):
    """A camera whose release waits 0.3 s (a capture thread hung in grab() holds the device)."""

    def close(self) -> None:
        time.sleep(0.3)
        super().close()


async def test_closing_a_slow_camera_does_not_block_the_event_loop() -> None:
    task = _task(SlowCloseSource([]), [])
    ticks = 0

    async def loop_ticks() -> None:
        nonlocal ticks
        while True:
            await asyncio.sleep(0.01)
            ticks += 1

    ticker = asyncio.create_task(loop_ticks())
    await asyncio.wait_for(task.run(), 5.0)  # end of stream at once, then the 0.3 s close
    ticker.cancel()
    assert ticks >= 10  # the loop kept running while the camera closed
