"""The camera task: capture and detection off the event loop, measurements on it.

Threads and hand-over::

    capture thread   source.read() -> Frame (stamped at capture) -> single-slot mailbox
                     (a newer frame replaces an unprocessed one: frames are dropped, never queued)
    detect thread    mailbox -> DetectionPipeline.process -> loop.call_soon_threadsafe(result)
    event loop       result -> servo angle and attitude interpolated AT the frame time stamp
                     -> DetectionBuilder -> on_detections(list[Detection])

The loop side waits up to ``sync_wait_s`` for servo/attitude samples newer than the frame before
interpolating (extrapolating a little at most). Frames that cannot be synchronised are dropped
and counted. Everything the task counts is in :attr:`CameraTask.counters`.

:class:`FrameSource` is the seam: :class:`OpenCvFrameSource` reads a V4L2 device, a GStreamer
pipeline (a device string containing ``!``) or a video file; the simulator supplies rendered
frames through the same protocol.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import cv2
import numpy as np
import structlog
from numpy.typing import NDArray

from swarmd.runtime.clock import Clock
from swarmd.runtime.datums import Detection, ServoReading, VioSample, VioStatus
from swarmd.runtime.state import Topic
from swarmd.vision.camera import CameraModel
from swarmd.vision.chain import Attitude
from swarmd.vision.detect import MarkerDetection
from swarmd.vision.history import AttitudeHistory, HistoryError, ServoHistory
from swarmd.vision.measure import DetectionBuilder
from swarmd.vision.pipeline import DetectionPipeline, predicted_windows

if TYPE_CHECKING:
    from swarmd.config.schema import SwarmConfig
    from swarmd.vision.config import CameraConfig

log = structlog.get_logger(__name__)


class CameraError(RuntimeError):
    """The camera could not be opened or stopped delivering frames."""


@dataclass(frozen=True, slots=True)
class Frame:
    """One grayscale image and the daemon-clock time it was exposed at."""

    t: float
    seq: int
    image: NDArray[np.uint8]  # (H, W)


class FrameSource(Protocol):
    """Where frames come from. ``read`` is called from a worker thread and may block."""

    def read(self) -> Frame | None:
        """The next frame; ``None`` at the end of the stream; raises :class:`CameraError`."""
        ...

    def close(self) -> None:
        """Release the device (called from a worker thread, never the loop's: it may block
        while a ``read`` holds the device; it makes a blocked ``read`` return)."""
        ...


class OpenCvFrameSource:
    """``cv2.VideoCapture`` on a V4L2 device, a GStreamer pipeline or a file."""

    def __init__(self, cfg: CameraConfig, clock: Clock, *, max_failures: int = 10) -> None:
        self._cfg = cfg
        self._clock = clock
        self._max_failures = max_failures
        self._seq = 0
        self._lock = threading.Lock()
        dev = cfg.device
        if "!" in dev:
            self._cap = cv2.VideoCapture(dev, cv2.CAP_GSTREAMER)
        elif dev.startswith("/dev/video"):
            self._cap = cv2.VideoCapture(dev, cv2.CAP_V4L2)
        elif dev.isdigit():
            self._cap = cv2.VideoCapture(int(dev), cv2.CAP_V4L2)
        else:
            self._cap = cv2.VideoCapture(dev)
        if not self._cap.isOpened():
            raise CameraError(f"cannot open camera {dev!r}")
        props: list[tuple[str, int, float]] = [
            ("width", cv2.CAP_PROP_FRAME_WIDTH, cfg.width_px),
            ("height", cv2.CAP_PROP_FRAME_HEIGHT, cfg.height_px),
            ("fps", cv2.CAP_PROP_FPS, cfg.fps),
            ("buffer_size", cv2.CAP_PROP_BUFFERSIZE, 1),  # keep only the newest frame
        ]
        if cfg.exposure is not None:  # V4L2 exposure_auto menu: 1 = manual
            props += [("auto_exposure", cv2.CAP_PROP_AUTO_EXPOSURE, 1)]
            props += [("exposure", cv2.CAP_PROP_EXPOSURE, cfg.exposure)]
        if cfg.gain is not None:
            props += [("gain", cv2.CAP_PROP_GAIN, cfg.gain)]
        for name, prop, value in props:
            if not self._cap.set(prop, value):  # backends refuse what the device lacks
                log.warning("camera_property_rejected", device=dev, prop=name, value=value)

    def read(self) -> Frame | None:
        failures = 0
        while True:
            with self._lock:
                if not self._cap.isOpened():
                    return None
                ok = self._cap.grab()
                t = self._clock.now() - self._cfg.capture_latency_s
                img = self._cap.retrieve()[1] if ok else None
            if ok and img is not None:
                break
            if self._cap.get(cv2.CAP_PROP_FRAME_COUNT) > 0:  # a file: end of stream
                return None
            failures += 1
            if failures >= self._max_failures:
                raise CameraError(f"camera {self._cfg.device!r}: {failures} failed grabs")
        gray = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        h, w = gray.shape
        if (w, h) != (self._cfg.width_px, self._cfg.height_px):
            raise CameraError(
                f"camera delivers {w}x{h}, configured {self._cfg.width_px}x{self._cfg.height_px}"
            )
        self._seq += 1
        return Frame(t, self._seq, np.ascontiguousarray(gray, dtype=np.uint8))

    def close(self) -> None:
        with self._lock:
            self._cap.release()


class PushFrameSource:
    """A :class:`FrameSource` fed by a producer (the simulator's rendered camera): ``push``
    from any thread; a frame not yet read when the next arrives is replaced (and counted)."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._frame: Frame | None = None
        self._closed = False
        self.replaced = 0

    def push(self, frame: Frame) -> None:
        with self._cond:
            if self._frame is not None:
                self.replaced += 1
            self._frame = frame
            self._cond.notify()

    def read(self) -> Frame | None:
        with self._cond:
            while self._frame is None and not self._closed:
                self._cond.wait()
            frame, self._frame = self._frame, None
            return None if self._closed else frame

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()


class FrameProcessor(Protocol):
    """Marker search on one image (e.g. :class:`~swarmd.vision.pipeline.DetectionPipeline`)."""

    def process(
        self, gray: NDArray[np.uint8], hints: Sequence[tuple[float, float, float]] = ()
    ) -> list[MarkerDetection]: ...


class _Mailbox:
    """Single-slot hand-over between the capture and detection threads."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._frame: Frame | None = None
        self._closed = False
        self.dropped = 0

    def put(self, frame: Frame) -> None:
        with self._cond:
            if self._frame is not None:
                self.dropped += 1
            self._frame = frame
            self._cond.notify()

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def take(self) -> Frame | None:
        with self._cond:
            while self._frame is None and not self._closed:
                self._cond.wait()
            frame, self._frame = self._frame, None
            return frame


class CameraTask:
    """Runs capture and detection in worker threads; publishes ``Detection`` lists on the loop.

    Feed the servo encoder and the attitude with :meth:`push_servo` / :meth:`push_vio` (on the
    loop thread). ``servo_history=None`` means a fixed camera (servo angle 0, the mount angle).
    ``peer_yaw`` (optional) returns the neighbours' latest broadcast yaw by swarm index.
    :meth:`predict_from` turns the estimator's relative positions into ROI hints.
    """

    def __init__(
        self,
        source: FrameSource,
        processor: FrameProcessor,
        builder: DetectionBuilder,
        clock: Clock,
        on_detections: Callable[[Sequence[Detection]], None],
        *,
        servo_history: ServoHistory | None,
        attitude_history: AttitudeHistory,
        sync_wait_s: float = 0.03,
        peer_yaw: Callable[[], Mapping[int, float]] | None = None,
        camera: CameraModel | None = None,
    ) -> None:
        self.camera = camera
        self.source = source
        self.processor = processor
        self.builder = builder
        self.clock = clock
        self.on_detections = on_detections
        self.servo_history = servo_history
        self.attitude_history = attitude_history
        self.sync_wait_s = sync_wait_s
        self.peer_yaw = peer_yaw
        self.counters: Counter[str] = Counter()
        # CPU seconds of the capture / detection threads so far (each written by its thread only)
        self._thread_cpu_s = [0.0, 0.0]
        self._mailbox = _Mailbox()
        self._dropped_before = 0  # frames dropped in earlier runs
        self._hints: list[tuple[float, float, float]] = []
        self._hints_lock = threading.Lock()
        self._sample_event = asyncio.Event()
        self._results: asyncio.Queue[tuple[Frame, list[MarkerDetection]] | BaseException] = (
            asyncio.Queue()
        )

    @property
    def frames_dropped(self) -> int:
        return self._dropped_before + self._mailbox.dropped

    def push_servo(self, reading: ServoReading) -> None:
        if self.servo_history is not None and not self.servo_history.push(
            reading.t, (reading.angle_rad,)
        ):
            self.counters["servo_rejected"] += 1
        self._sample_event.set()

    def push_vio(self, sample: VioSample) -> None:
        if sample.status is VioStatus.LOST:  # finite but meaningless: never an attitude
            self.counters["attitude_rejected"] += 1
            return
        att = Attitude(sample.roll_rad, sample.pitch_rad, sample.yaw_rad)
        if not self.attitude_history.push_attitude(sample.t, att):
            self.counters["attitude_rejected"] += 1
        self._sample_event.set()

    def rejections(self) -> dict[str, int]:
        """Every drop counted so far: frames (``dropped``, ``unsynced``), markers (the builder's
        ``own_id``, ``unknown_id``, ``beyond_range``, ``reprojection``, ``invalid``) and markers
        of ids outside the swarm that the detector skipped (added to ``unknown_id``)."""
        out = dict(self.builder.counters)
        detector = getattr(self.processor, "detector", None)
        unwanted = getattr(detector, "unwanted", None)
        if isinstance(unwanted, Counter):
            out["unknown_id"] = out.get("unknown_id", 0) + sum(unwanted.values())
        out["dropped"] = self.frames_dropped
        out["unsynced"] = self.counters["unsynced"]
        return out

    def set_roi_hints(self, hints: Sequence[tuple[float, float, float]]) -> None:
        """Predicted drone windows ``(u, v, size_px)`` for the next frames (any thread)."""
        with self._hints_lock:
            self._hints = list(hints)

    def roi_hints(self) -> list[tuple[float, float, float]]:
        """The current hints (any thread), for :meth:`FrameProcessor.process`."""
        with self._hints_lock:
            return list(self._hints)

    def predict_from(self, rel_pos_ned: NDArray[np.float64], t: float) -> int:
        """Set the ROI hints from the estimator's ``x_ij`` rows ``(N, 3)`` (NaN rows and the own
        row are skipped), with the servo angle and attitude at ``t``; returns the hint count.
        Needs ``camera`` at construction; does nothing when the histories do not cover ``t``."""
        if self.camera is None:
            raise ValueError("predict_from needs the CameraTask's camera model")
        try:
            servo = 0.0 if self.servo_history is None else self.servo_history.angle_at(t)
            attitude = self.attitude_history.attitude_at(t)
        except HistoryError:
            return 0
        rows = np.asarray(rel_pos_ned, dtype=np.float64).reshape(-1, 3)
        wanted = np.isfinite(rows).sum(axis=1) == 3
        if 0 <= self.builder.self_index < len(rows):
            wanted[self.builder.self_index] = False
        windows = predicted_windows(
            rows[wanted],
            self.camera,
            self.builder.mount,
            servo,
            attitude,
            self.builder.body_radius_m,
        )
        hints = [w for w in windows if w is not None]
        self.set_roi_hints(hints)
        return len(hints)

    # -- worker threads -----------------------------------------------------------------------

    @property
    def worker_cpu_s(self) -> float:
        """CPU seconds the capture and detection threads have used (all runs)."""
        return sum(self._thread_cpu_s)

    def _capture_loop(self, loop: asyncio.AbstractEventLoop, stop: threading.Event) -> None:
        base, t0 = self._thread_cpu_s[0], time.thread_time()
        try:
            while not stop.is_set():
                frame = self.source.read()
                self._thread_cpu_s[0] = base + time.thread_time() - t0
                if frame is None:
                    break
                self._mailbox.put(frame)
        except BaseException as exc:  # handed to the loop, which raises it
            loop.call_soon_threadsafe(self._results.put_nowait, exc)
        finally:
            self._mailbox.close()

    def _detect_loop(self, loop: asyncio.AbstractEventLoop, stop: threading.Event) -> None:
        base, t0 = self._thread_cpu_s[1], time.thread_time()
        try:
            while not stop.is_set():
                frame = self._mailbox.take()
                if frame is None:
                    break
                markers = self.processor.process(frame.image, self.roi_hints())
                self._thread_cpu_s[1] = base + time.thread_time() - t0
                loop.call_soon_threadsafe(self._results.put_nowait, (frame, markers))
        except BaseException as exc:
            loop.call_soon_threadsafe(self._results.put_nowait, exc)
        finally:
            loop.call_soon_threadsafe(self._results.put_nowait, EOFError("camera stream ended"))

    # -- loop side ----------------------------------------------------------------------------

    async def _wait_for_samples(self, t: float) -> None:
        deadline = self.clock.now() + self.sync_wait_s
        while not self._covered(t) and self.clock.now() < deadline:
            self._sample_event.clear()
            waiter = asyncio.ensure_future(self._sample_event.wait())
            sleeper = asyncio.ensure_future(self.clock.sleep_until(deadline))
            try:
                await asyncio.wait({waiter, sleeper}, return_when=asyncio.FIRST_COMPLETED)
            finally:
                waiter.cancel()
                sleeper.cancel()

    def _covered(self, t: float) -> bool:
        servo_ok = self.servo_history is None or self.servo_history.t_last >= t
        return servo_ok and self.attitude_history.t_last >= t

    def handle(self, frame_t: float, markers: Sequence[MarkerDetection]) -> list[Detection]:
        """Turn one frame's markers into detections (histories must cover ``frame_t``)."""
        if not markers:
            return []
        try:
            servo = 0.0 if self.servo_history is None else self.servo_history.angle_at(frame_t)
            attitude = self.attitude_history.attitude_at(frame_t)
        except HistoryError as exc:
            self.counters["unsynced"] += 1
            log.debug("vision_frame_unsynced", t=frame_t, reason=str(exc))
            return []
        yaws = self.peer_yaw() if self.peer_yaw is not None else None
        return self.builder.build(frame_t, markers, servo, attitude, yaws)

    async def run(self) -> None:
        """Run until cancelled (or the stream ends: returns; a camera fault: raises).

        Each run has its own hand-over mailbox and result queue, so the supervisor's restart after
        a camera fault starts clean (the source reopens on its next read, see
        :class:`~swarmd.daemon.drivers.LazyFrameSource`) instead of finding the last run's end.
        """
        loop = asyncio.get_running_loop()
        self._dropped_before += self._mailbox.dropped
        self._mailbox = _Mailbox()
        self._results = asyncio.Queue()
        stop = threading.Event()
        threads = [
            threading.Thread(target=self._capture_loop, args=(loop, stop), daemon=True),
            threading.Thread(target=self._detect_loop, args=(loop, stop), daemon=True),
        ]
        for th in threads:
            th.start()
        try:
            while True:
                item = await self._results.get()
                if isinstance(item, EOFError):
                    log.info("camera_stream_ended", counters=dict(self.counters))
                    return
                if isinstance(item, BaseException):
                    raise CameraError(f"camera worker failed: {item}") from item
                frame, markers = item
                self.counters["frames"] += 1
                if markers:
                    await self._wait_for_samples(frame.t)
                detections = self.handle(frame.t, markers)
                self.counters["detections"] += len(detections)
                if detections:
                    self.on_detections(detections)
        finally:
            stop.set()
            self._mailbox.close()
            # off the loop: closing a camera whose capture thread hangs in grab() waits for it
            await asyncio.to_thread(self.source.close)
            for th in threads:
                with contextlib.suppress(RuntimeError):
                    await asyncio.to_thread(th.join, 2.0)
            self.counters["dropped"] = self.frames_dropped


def camera_task_from_config(
    cfg: SwarmConfig,
    self_index: int,
    source: FrameSource,
    clock: Clock,
    on_detections: Callable[[Sequence[Detection]], None],
    *,
    peer_yaw: Callable[[], Mapping[int, float]] | None = None,
) -> CameraTask:
    """A :class:`CameraTask` for drone ``self_index`` of ``cfg`` (servo angle from the encoder
    history in both vision modes)."""
    v = cfg.vision
    camera = CameraModel.from_config(cfg.drone(self_index).camera)
    processor = DetectionPipeline(
        camera,
        v.marker_size_m,
        v.dictionary,
        min_side_px=v.min_marker_px,
        full_frame_every=v.roi_full_frame_every,
        roi_margin=v.roi_margin,
        wanted_ids={d.marker_id for d in cfg.drones},
    )
    gap, extra = v.history_max_gap_s, v.history_max_extrapolation_s
    return CameraTask(
        source,
        processor,
        DetectionBuilder.from_config(cfg, self_index),
        clock,
        on_detections,
        # the encoder is read in fixed-vision mode too (the camera scans for the initialization)
        servo_history=ServoHistory(max_gap_s=gap, max_extrapolation_s=extra),
        attitude_history=AttitudeHistory(max_gap_s=gap, max_extrapolation_s=extra),
        sync_wait_s=v.sync_wait_s,
        peer_yaw=peer_yaw,
        camera=camera,
    )


def topic_publisher(
    topics: Mapping[int, Topic[Detection]], clock: Clock
) -> Callable[[Sequence[Detection]], None]:
    """An ``on_detections`` callback publishing each detection on its peer's topic
    (``topics[peer]``; peers without a topic are skipped)."""

    def publish(detections: Sequence[Detection]) -> None:
        now = clock.now()
        for d in detections:
            topic = topics.get(d.peer)
            if topic is not None:
                topic.publish(d, now)

    return publish
