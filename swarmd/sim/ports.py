"""The simulator's implementations of the daemon's driver interfaces.

Each reads the world's truth and passes it through the sensor models of
:mod:`swarmd.sim.sensors`, timed on the virtual clock: the daemon tasks above them are exactly
the flight ones.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import AsyncIterator

import numpy as np

from swarmd.comms.transport import ReceiveQueue
from swarmd.daemon.ports import CameraFrame, RawRange
from swarmd.runtime.clock import Clock, ticks
from swarmd.runtime.datums import VioSample
from swarmd.servo.simulated import SimulatedServo
from swarmd.sim.camera_pool import (
    CameraPool,
    FrameFactory,
    FrameFn,
    geometric_frames,
    rendered_frames,
)
from swarmd.sim.world import World
from swarmd.vio import monitor_from_config
from swarmd.vio.monitor import OdometryReading
from swarmd.vision.camera import CameraModel
from swarmd.vision.chain import Attitude, CameraMount
from swarmd.vision.scene import DronePose


class SimVio:
    """T265-like odometry of drone ``i`` at ``sim.vio_rate_hz`` (its own VIO frame).

    Readings go through the same :class:`~swarmd.vio.monitor.VioMonitor` as the real backends,
    so a simulated jump is flagged (RESET, ``reset_count``) exactly as a T265's would be.
    Fault injection: ``blackout_until`` stops the samples (VIO silent); ``tracking_lost`` keeps
    them coming at the rate with confidence 0 and the pose frozen where tracking failed, as a
    T265 does when it loses tracking (the monitor marks them ``LOST``).
    """

    def __init__(self, world: World, i: int, clock: Clock) -> None:
        self.world, self.i, self.clock = world, i, clock
        self.blackout_until = -math.inf
        self.tracking_lost = False
        self.monitor = monitor_from_config(world.cfg.vio, "sim.vio")

    async def samples(self) -> AsyncIterator[VioSample]:
        model = self.world.vio[self.i]
        frozen: OdometryReading | None = None
        async for now in ticks(self.clock, 1.0 / self.world.cfg.sim.vio_rate_hz):
            if model.lost or now < self.blackout_until:
                continue
            s = self.world.state(self.i)
            pos, vel = model.sample(now, s.pos_ned, s.vel_ned)
            reading = OdometryReading(now, pos, vel, s.roll_rad, s.pitch_rad, s.yaw_rad, 1.0)
            if self.tracking_lost:
                frozen = frozen or reading
                reading = dataclasses.replace(frozen, t=now, confidence=0.0)
            else:
                frozen = None
            sample = self.monitor.update(reading)
            if sample is not None:
                yield sample


class SimRanging:
    """LinkTrack ranges from drone ``i`` to every other drone at ``sim.uwb_rate_hz``."""

    def __init__(self, world: World, i: int, clock: Clock) -> None:
        self.world, self.i, self.clock = world, i, clock
        self.silent_peers: set[int] = set()

    async def ranges(self) -> AsyncIterator[RawRange]:
        model = self.world.uwb[self.i]
        async for now in ticks(self.clock, 1.0 / self.world.cfg.sim.uwb_rate_hz):
            p = self.world.positions_ned()
            for j in range(self.world.n):
                if j == self.i or j in self.silent_peers:
                    continue
                r = p[j] - p[self.i]
                d = model.sample(math.sqrt(float(r @ r)))  # |r| as np.linalg.norm computes it
                if d is not None:
                    yield RawRange(now, j, d)


class SimRadio:
    """Drone ``i``'s end of the simulated UWB data channel (a ``comms`` Transport)."""

    def __init__(self, world: World, i: int, clock: Clock) -> None:
        self.world, self.i, self.clock = world, i, clock
        self.inbox = ReceiveQueue()
        self.mute = False

    async def send(self, data: bytes) -> None:
        if not self.mute:
            self.world.radio.broadcast(self.i, data, self.world.t)

    async def receive(self) -> tuple[bytes, float]:
        return await self.inbox.get()

    async def close(self) -> None:
        self.inbox.close()


class SimCamera:
    """Drone ``i``'s camera at ``sim.camera_rate_hz`` (a ``CameraPort``).

    Frames are exposed every ``1 / camera_rate_hz`` at phase ``i / N`` of the period (the
    drones' cameras are not synchronised), from the world's truth and the servo's true shaft angle,
    then delivered ``capture_latency_s`` later, like a real camera. ``geometric`` frames carry
    the markers measured from projected, noisy corners through the real PnP path; ``rendered``
    frames carry the image (the daemon's detector searches it). With a :attr:`pool`, frames
    are made in a worker process through the latency while the clock runs on (the same frames).
    ``blind`` blacks the camera out (fault injection): frames keep coming, empty. ``cpu_s``: CPU
    seconds spent projecting or rendering so far (the simulator's cost, not the daemon's), of
    which ``pool_cpu_s`` in the pool.
    """

    def __init__(
        self,
        world: World,
        i: int,
        clock: Clock,
        servo: SimulatedServo,
        *,
        mode: str = "geometric",
    ) -> None:
        cfg = world.cfg
        self.world, self.i, self.clock, self.servo = world, i, clock, servo
        d = cfg.drone(i)
        self._ccw = d.servo.ticks_ccw_from_above
        self._latency = d.camera.capture_latency_s
        self._period = 1.0 / cfg.sim.camera_rate_hz
        self._phase = self._period * i / world.n  # the drones' cameras are not synchronised
        self._next: float | None = None
        self.blind = False
        self.cpu_s = 0.0
        self.pool_cpu_s = 0.0
        self.pool: CameraPool | None = None
        self.hidden: set[int] = set()  # marker ids no camera sees (fault injection)
        model = CameraModel.from_config(d.camera)
        mount = CameraMount.from_config(d.camera)
        seed = int(world.camera_rngs[i].integers(2**31))
        v = cfg.vision
        #: the camera model, built where its frames are made (here, or in the pool)
        self.frame_factory: FrameFactory = (
            functools.partial(
                rendered_frames, model, mount, marker_size_m=v.marker_size_m,
                body_radius_m=v.body_radius_m, dictionary=v.dictionary, seed=seed,
            )
            if mode == "rendered"
            else functools.partial(
                geometric_frames, model, mount, marker_size_m=v.marker_size_m,
                body_radius_m=v.body_radius_m, pixel_sigma_px=cfg.sim.pixel_sigma_px,
                min_marker_px=cfg.sim.min_marker_px, seed=seed,
            )
        )  # fmt: skip
        self._frames: FrameFn | None = None
        self._markers = [d.marker_id for d in cfg.drones]

    def poses(self) -> list[DronePose]:
        out = []
        for k, marker in enumerate(self._markers):
            if marker in self.hidden and k != self.i:
                continue
            s = self.world.state(k)
            out.append(DronePose(marker, s.pos_ned, Attitude(s.roll_rad, s.pitch_rad, s.yaw_rad)))
        return out

    async def next_frame(self) -> CameraFrame:
        now = self.clock.now()
        if self._next is None or self._next < now:  # the next exposure on this camera's grid
            k = math.ceil((now - self._phase) / self._period)
            self._next = self._phase + k * self._period
        await self.clock.sleep_until(self._next)
        t = self._next
        self._next = t + self._period
        if self.blind:
            await self.clock.sleep(self._latency)
            return CameraFrame(t)
        cpu0 = time.thread_time()
        poses = self.poses()
        me = next(p for p in poses if p.marker_id == self._markers[self.i])
        self.servo.advance(self.world.t)
        angle = self.servo.camera_angle_rad(ticks_ccw_from_above=self._ccw)
        if self.pool is None:
            if self._frames is None:
                self._frames = self.frame_factory()
            frame = self._frames(me, angle, poses)
            self.cpu_s += time.thread_time() - cpu0
            await self.clock.sleep(self._latency)
        else:
            self.pool.submit(self.i, me, angle, poses)
            self.cpu_s += time.thread_time() - cpu0
            await self.clock.sleep(self._latency)
            cpu0 = time.thread_time()
            frame, pool_cpu = self.pool.result(self.i)  # waits only if it is still being made
            self.pool_cpu_s += pool_cpu
            self.cpu_s += pool_cpu + time.thread_time() - cpu0
        if isinstance(frame, np.ndarray):
            return CameraFrame(t, image=frame)
        return CameraFrame(t, markers=tuple(frame))
