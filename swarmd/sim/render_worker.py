"""Rendered camera frames from worker processes, so the simulator's loop runs on meanwhile.

A rendered frame costs ~2 ms, mostly in numpy/OpenCV calls too short to release the GIL for
long: a thread would hold the loop back instead of overlapping it (measured: slower). A worker
*process* renders while the loop goes on with every drone's tasks. Each drone's
:class:`~swarmd.vision.render.RenderedCamera` lives in one worker and renders its frames in
order, so the frames -- noise included -- are exactly those rendered in the simulator's process.

Protocol: ``submit(drone, observer, angle, drones)`` sends the scene (one small array of
poses) down the worker's pipe; the worker renders into the drone's shared-memory frame buffer
and answers ``(drone, cpu_s, error)``; :meth:`RenderPool.result` waits for that answer and
copies the frame out. A drone has at most one frame in flight.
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

import cv2
import numpy as np
from numpy.typing import NDArray

from swarmd.vision.chain import Attitude
from swarmd.vision.render import Image, RenderedCamera
from swarmd.vision.scene import DronePose

RendererFactory = Callable[[], RenderedCamera]
"""Builds one drone's renderer in the worker (picklable: e.g. a ``functools.partial``)."""


class RenderWorkerError(RuntimeError):
    """A worker could not render a frame (its traceback is the message) or has died."""


def _serve(
    conn: Connection,
    factories: dict[int, RendererFactory],
    shm_names: dict[int, str],
    opencv_threads: int,
) -> None:
    """The worker's loop: render requests until ``None`` (or the pipe closes)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the simulator's to handle: it stops us
    cv2.setNumThreads(opencv_threads)
    renderers = {i: f() for i, f in factories.items()}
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
                image = renderers[drone].render(observer, angle, drones)
                out = np.ndarray(image.shape, np.uint8, buffer=buffers[drone].buf)
                out[...] = image
                conn.send((drone, time.process_time() - cpu0, None))
            except Exception:
                conn.send((drone, time.process_time() - cpu0, traceback.format_exc()))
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


class RenderPool:
    """``workers`` processes rendering the frames of the drones in ``factories`` (drone index ->
    factory), the drones dealt to the workers in turn. ``shape``: frame ``(H, W)``."""

    def __init__(
        self,
        factories: dict[int, RendererFactory],
        shape: tuple[int, int],
        workers: int = 1,
        *,
        opencv_threads: int = 1,
    ) -> None:
        self.shape = shape
        workers = max(1, min(workers, len(factories)))
        ctx = mp.get_context("spawn")  # no fork of a process running an event loop and threads
        size = shape[0] * shape[1]
        self._shm = {i: SharedMemory(create=True, size=size) for i in factories}
        self._conns: list[Connection] = []
        self._procs: list[mp.process.BaseProcess] = []
        self._route: dict[int, int] = {}
        self._done: dict[int, tuple[float, str | None]] = {}
        try:
            for w in range(workers):
                mine = [i for k, i in enumerate(sorted(factories)) if k % workers == w]
                parent, child = ctx.Pipe()
                proc = ctx.Process(
                    target=_serve,
                    args=(
                        child,
                        {i: factories[i] for i in mine},
                        {i: self._shm[i].name for i in mine},
                        opencv_threads,
                    ),
                    name=f"swarmd-render-{w}",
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
        """Start rendering ``drone``'s next frame (see :meth:`RenderedCamera.render`)."""
        w = self._route[drone]
        rows = _encode([observer, *drones])
        try:
            self._conns[w].send((drone, angle_rad, rows))
        except OSError as exc:
            raise RenderWorkerError(f"render worker {w} died") from exc

    def result(self, drone: int) -> tuple[Image, float]:
        """``drone``'s submitted frame (waits for it) and the worker CPU seconds it took."""
        w = self._route[drone]
        while drone not in self._done:
            try:
                msg = self._conns[w].recv()
            except (EOFError, OSError) as exc:
                raise RenderWorkerError(f"render worker {w} died") from exc
            i, cpu, error = msg
            self._done[i] = (cpu, error)
        cpu, error = self._done.pop(drone)
        if error is not None:
            raise RenderWorkerError(f"rendering drone {drone}'s frame failed:\n{error}")
        image = np.ndarray(self.shape, np.uint8, buffer=self._shm[drone].buf).copy()
        return image, cpu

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
