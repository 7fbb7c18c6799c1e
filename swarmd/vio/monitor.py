"""``VioMonitor``: turns raw odometry readings into ``VioSample`` with a health status.

Per reading (time ``t``, position ``p``, velocity ``v`` in the drone's local NED frame,
confidence ``c`` in 0..1):

* ``LOST``: the reading is not usable -- any non-finite value, or ``c == 0`` (T265 tracker
  confidence "failed"). The sample is published with ``status=LOST``; consumers must not fuse it.
* ``RESET``: the odometry origin moved, so positions before and after are not comparable. Raised
  when the source says so (``reading.reset``, e.g. a PX4 reset counter), on a position jump
  ``|p - (p_prev + v_prev dt)| > jump_threshold_m`` against the last usable reading, and when
  tracking resumes after a gap longer than ``max_gap_s`` or after ``LOST`` with a jump (the T265
  re-initialises its origin at the current pose). Each reset increments ``reset_count``; the
  status stays ``RESET`` for ``reset_hold_s`` so a slower reader (the estimator) cannot miss it,
  and ``reset_count`` is the durable signal.
* ``DEGRADED``: ``c < min_confidence`` (T265 "low"; the estimator lowers the VIO weight).
* ``OK`` otherwise.

Readings not newer than the previous one are dropped (counted in ``dropped``): a time stamp
going backwards is a driver fault, never a sample.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from swarmd.runtime.datums import Vec3, VioSample, VioStatus


@dataclass(frozen=True, slots=True)
class OdometryReading:
    """One raw odometry reading, already in the drone's local NED frame (daemon clock ``t``)."""

    t: float
    pos_ned: Vec3
    vel_ned: Vec3
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0
    confidence: float = 1.0
    reset: bool = False  # the source itself reports an origin reset


def _is_vec3(v: object) -> bool:
    """True for a float64 numpy 3-vector (the readings' usual form, checked on Python floats)."""
    return type(v) is np.ndarray and v.shape == (3,) and v.dtype == np.float64


def _all_finite(v: Vec3) -> bool:
    """``np.isfinite(v).all()``, on Python floats for a float64 3-vector."""
    if _is_vec3(v):
        x, y, z = v.tolist()
        return math.isfinite(x) and math.isfinite(y) and math.isfinite(z)
    return bool(np.isfinite(v).all())


class VioMonitor:
    """Health classification and jump/reset detection over a stream of readings. Pure."""

    def __init__(
        self,
        *,
        source: str,
        jump_threshold_m: float = 0.3,
        min_confidence: float = 0.34,
        reset_hold_s: float = 0.5,
        max_gap_s: float = 0.5,
    ) -> None:
        if not (jump_threshold_m > 0 and 0 <= min_confidence <= 1):
            raise ValueError("jump_threshold_m must be > 0 and min_confidence in 0..1")
        self.source = source
        self.jump_threshold_m = jump_threshold_m
        self.min_confidence = min_confidence
        self.reset_hold_s = reset_hold_s
        self.max_gap_s = max_gap_s
        self.reset_count = 0
        self.dropped = 0
        self.lost_count = 0
        self._last_t = -math.inf
        self._good: OdometryReading | None = None  # last usable reading
        self._lost = False
        self._reset_until = -math.inf

    def update(self, r: OdometryReading) -> VioSample | None:
        """Classify ``r``; ``None`` (and ``dropped += 1``) if it is not newer than the last one."""
        if not (math.isfinite(r.t) and r.t > self._last_t):
            self.dropped += 1
            return None
        self._last_t = r.t
        usable = (
            r.confidence > 0.0
            and _all_finite(r.pos_ned)
            and _all_finite(r.vel_ned)
            and math.isfinite(r.roll_rad + r.pitch_rad + r.yaw_rad + r.confidence)
        )
        if not usable:
            if not self._lost:
                self.lost_count += 1
            self._lost = True
            return self._sample(r, VioStatus.LOST, confidence=0.0)
        if r.reset or self._jumped(r):
            self.reset_count += 1
            self._reset_until = r.t + self.reset_hold_s
        self._lost = False
        self._good = r
        if r.t < self._reset_until:
            status = VioStatus.RESET
        elif r.confidence < self.min_confidence:
            status = VioStatus.DEGRADED
        else:
            status = VioStatus.OK
        return self._sample(r, status, confidence=min(1.0, r.confidence))

    def _jumped(self, r: OdometryReading) -> bool:
        prev = self._good
        if prev is None:
            return False
        dt = r.t - prev.t
        if dt > self.max_gap_s:
            return True  # continuity cannot be checked across the gap
        if _is_vec3(r.pos_ned) and _is_vec3(prev.pos_ned) and _is_vec3(prev.vel_ned):
            # |p - (p_prev + v_prev dt)| on floats: the same element-wise operations as below
            (px, py, pz), (qx, qy, qz) = r.pos_ned.tolist(), prev.pos_ned.tolist()
            vx, vy, vz = prev.vel_ned.tolist()
            dx, dy, dz = px - (qx + vx * dt), py - (qy + vy * dt), pz - (qz + vz * dt)
            return math.sqrt(dx * dx + dy * dy + dz * dz) > self.jump_threshold_m
        predicted = prev.pos_ned + prev.vel_ned * dt
        return float(np.linalg.norm(r.pos_ned - predicted)) > self.jump_threshold_m

    def _sample(self, r: OdometryReading, status: VioStatus, confidence: float) -> VioSample:
        return VioSample(
            t=r.t,
            source=self.source,
            pos_ned=np.asarray(r.pos_ned, dtype=np.float64),
            vel_ned=np.asarray(r.vel_ned, dtype=np.float64),
            roll_rad=r.roll_rad,
            pitch_rad=r.pitch_rad,
            yaw_rad=r.yaw_rad,
            confidence=confidence,
            status=status,
            reset_count=self.reset_count,
        )
