"""Simulated camera frames made in worker processes, so the simulator's loop runs on meanwhile.

A rendered frame costs ~2 ms, a geometric one ~0.4 ms, mostly in numpy/OpenCV calls too short to
release the GIL for long: a thread would hold the loop back instead of overlapping it (measured:
slower). A worker *process* makes the frames while the loop goes on with every drone's tasks.
Each drone's camera model lives in one worker and makes its frames in order, so they -- noise
included -- are exactly those the simulator's process would make.

Protocol: ``submit(drone, observer, angle, drones)`` sends the scene (one small array of poses)
down the worker's pipe; the worker calls the drone's :data:`FrameFn` and answers ``(drone,
cpu_s, error, markers)``: an image goes through the drone's shared-memory frame buffer, a
geometric frame's markers through the pipe. :meth:`CameraPool.result` waits for the answer. A
drone has at most one frame in flight.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import signal
import time
import traceback
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection
from multiprocessing.shared_memory import SharedMemory
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from swarmd.vision.chain import Attitude
from swarmd.vision.detect import MarkerDetection
from swarmd.vision.geometric import GeometricCamera
from swarmd.vision.render import Image, RenderedCamera
from swarmd.vision.scene import DronePose

SimFrame = Image | list[MarkerDetection]
FrameFn = Callable[[DronePose, float, list[DronePose]], SimFrame]
"""``(observer, servo_angle_rad, drones) -> frame``: a rendered image or the measured markers."""
FrameFactory = Callable[[], FrameFn]
"""Builds one drone's :data:`FrameFn` where it runs (picklable: a ``functools.partial`` of
:func:`rendered_frames` or :func:`geometric_frames`)."""


def rendered_frames(*args: Any, **kwargs: Any) -> FrameFn:
    """:meth:`RenderedCamera.render` of ``RenderedCamera(*args, **kwargs)``."""
    return RenderedCamera(*args, **kwargs).render


def geometric_frames(*args: Any, **kwargs: Any) -> FrameFn:
    """:meth:`GeometricCamera.observe` of ``GeometricCamera(*args, **kwargs)``."""
    return GeometricCamera(*args, **kwargs).observe


class CameraPoolError(RuntimeError):
    """A worker could not make a frame (its traceback is the message) or has died."""


def _serve(
    conn: Connection,
    factories: dict[int, FrameFactory],
    shm_names: dict[int, str],
    opencv_threads: int,
) -> None:
    """The worker's loop: frame requests until ``None`` (or the pipe closes)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the simulator's to handle: it stops us
    cv2.setNumThreads(opencv_threads)
    cameras = {i: f() for i, f in factories.items()}
    buffers = {i: SharedMemory(name) for i, name in shm_names.items()}
    try:
        while True:
            try:
                request = conn.recv()
            except EOFError:
                return
            if request is None:
                return
            drone, angle, rows = request
            cpu0 = time.process_time()
            try:
                observer, *drones = _decode(rows)
                frame = cameras[drone](observer, angle, drones)
                if isinstance(frame, np.ndarray):
                    np.ndarray(frame.shape, np.uint8, buffer=buffers[drone].buf)[...] = frame
                    conn.send((drone, time.process_time() - cpu0, None, None))
                else:
                    conn.send((drone, time.process_time() - cpu0, None, frame))
            except Exception:
                conn.send((drone, time.process_time() - cpu0, traceback.format_exc(), None))
    finally:
        for shm in buffers.values():
            shm.close()


def _encode(drones: Sequence[DronePose]) -> NDArray[np.float64]:
    """Poses as rows ``(marker_id, north, east, down, roll, pitch, yaw)``: one array pickles in
    a tenth of the time of the objects."""
    rows = np.empty((len(drones), 7))
    for k, d in enumerate(drones):
        a = d.attitude
        rows[k, 0] = d.marker_id
        rows[k, 1:4] = d.pos_ned
        rows[k, 4:] = (a.roll_rad, a.pitch_rad, a.yaw_rad)
    return rows


def _decode(rows: NDArray[np.float64]) -> list[DronePose]:
    return [
        DronePose(int(r[0]), r[1:4].copy(), Attitude(float(r[4]), float(r[5]), float(r[6])))
        for r in rows
    ]


class CameraPool:
    """``workers`` processes making the frames of the drones in ``factories`` (drone index ->
    factory), the drones dealt to the workers in turn. ``image_shape`` ``(H, W)``: the size of
    rendered frames (a shared-memory buffer per drone); ``None`` for geometric cameras."""

    def __init__(
        self,
        factories: dict[int, FrameFactory],
        workers: int = 1,
        *,
        image_shape: tuple[int, int] | None = None,
        opencv_threads: int = 1,
    ) -> None:
        self.image_shape = image_shape
        workers = max(1, min(workers, len(factories)))
        ctx = mp.get_context("spawn")  # no fork of a process running an event loop and threads
        self._shm: dict[int, SharedMemory] = {}
        if image_shape is not None:
            size = image_shape[0] * image_shape[1]
            self._shm = {i: SharedMemory(create=True, size=size) for i in factories}
        self._conns: list[Connection] = []
        self._procs: list[mp.process.BaseProcess] = []
        self._route: dict[int, int] = {}
        self._done: dict[int, tuple[float, str | None, list[MarkerDetection] | None]] = {}
        try:
            for w in range(workers):
                mine = [i for k, i in enumerate(sorted(factories)) if k % workers == w]
                parent, child = ctx.Pipe()
                proc = ctx.Process(
                    target=_serve,
                    args=(
                        child,
                        {i: factories[i] for i in mine},
                        {i: self._shm[i].name for i in mine if i in self._shm},
                        opencv_threads,
                    ),
                    name=f"swarmd-camera-{w}",
                    daemon=True,
                )
                proc.start()
                child.close()
                self._conns.append(parent)
                self._procs.append(proc)
                self._route.update(dict.fromkeys(mine, w))
        except BaseException:
            self.close()
            raise

    def submit(
        self, drone: int, observer: DronePose, angle_rad: float, drones: Sequence[DronePose]
    ) -> None:
        """Start making ``drone``'s next frame (``observer`` seen from, ``drones`` in the scene)."""
        w = self._route[drone]
        rows = _encode([observer, *drones])
        try:
            self._conns[w].send((drone, angle_rad, rows))
        except OSError as exc:
            raise CameraPoolError(f"camera worker {w} died") from exc

    def result(self, drone: int) -> tuple[SimFrame, float]:
        """``drone``'s submitted frame (waits for it) and the worker CPU seconds it took."""
        w = self._route[drone]
        while drone not in self._done:
            try:
                i, cpu, error, markers = self._conns[w].recv()
            except (EOFError, OSError) as exc:
                raise CameraPoolError(f"camera worker {w} died") from exc
            self._done[i] = (cpu, error, markers)
        cpu, error, markers = self._done.pop(drone)
        if error is not None:
            raise CameraPoolError(f"drone {drone}'s frame failed:\n{error}")
        if markers is not None:
            return markers, cpu
        assert self.image_shape is not None  # the worker had the drone's buffer
        return np.ndarray(self.image_shape, np.uint8, buffer=self._shm[drone].buf).copy(), cpu

    def close(self) -> None:
        """Stop the workers (at most 2 s each, then killed) and free the frame buffers."""
        for conn in self._conns:
            with contextlib.suppress(OSError):  # a dead worker's pipe
                conn.send(None)
        for proc in self._procs:
            proc.join(2.0)
            if proc.is_alive():
                proc.kill()
                proc.join()
        for conn in self._conns:
            conn.close()
        for shm in self._shm.values():
            shm.close()
            shm.unlink()
        self._conns, self._procs, self._shm = [], [], {}
