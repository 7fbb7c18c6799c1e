"""Formation metrics: angle error on the circle, tracking error, minimum pairwise distance.

All positions are common-frame NED (metres). Angles about the formation centre are bearings
``atan2(e, n)`` (from North towards East), in the horizontal plane.

*Formation angle error* (paper, Fig. "formation angle error"): for ``N`` drones on a circle, in slot
order ``k = 0..N-1`` around it (``FormationReference.drone_in_slot``), the angle from drone
``k`` to drone ``k+1`` about the centre, measured in the direction of increasing slot angle, minus
``360/N`` degrees (90 deg for 4 drones). Their signed values always sum to zero over one sample,
so the statistics are of the error's magnitude (``mean``, ``max``) and of its signed value
(``std``). The centre is the drones' horizontal centroid unless given (a common offset of the
whole formation is a tracking error, not a formation error).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class AngleErrorStats:
    """Formation angle error over a set of samples, degrees."""

    mean_deg: float  # mean |error|
    max_deg: float  # max |error|
    std_deg: float  # std of the signed error
    samples: int


@dataclass(frozen=True, slots=True)
class TrackingStats:
    """Distance from the reference ``|X_i - r*_i|``, metres."""

    rms_m: float
    max_m: float
    per_drone_rms_m: tuple[float, ...]


@dataclass(frozen=True, slots=True)
class PairDistance:
    """The closest two drones: distance, sample index and the pair."""

    distance_m: float
    sample: int
    i: int
    j: int


def angle_errors_deg(
    pos_ned: ArrayLike, drone_in_slot: ArrayLike, center_ned: ArrayLike | None = None
) -> FloatArray:
    """Signed angle errors ``(..., N)`` in degrees for positions ``(..., N, 3)``.

    Entry ``k`` is the error of the gap from slot ``k`` to slot ``k+1`` (cyclic).
    """
    p = np.asarray(pos_ned, dtype=np.float64)
    order = np.asarray(drone_in_slot, dtype=np.intp)
    n = p.shape[-2]
    if n < 2 or sorted(order.tolist()) != list(range(n)):
        raise ValueError(f"drone_in_slot must be a permutation of 0..{n - 1}, got {order}")
    c = p[..., :2].mean(axis=-2) if center_ned is None else np.asarray(center_ned)[..., :2]
    rel = p[..., order, :2] - c[..., None, :]
    bearing = np.arctan2(rel[..., 1], rel[..., 0])
    gap = np.mod(np.roll(bearing, -1, axis=-1) - bearing, 2.0 * math.pi)
    err = np.mod(gap - 2.0 * math.pi / n + math.pi, 2.0 * math.pi) - math.pi
    return np.asarray(np.degrees(err), dtype=np.float64)


def angle_error_stats(
    pos_ned: ArrayLike, drone_in_slot: ArrayLike, center_ned: ArrayLike | None = None
) -> AngleErrorStats:
    """:class:`AngleErrorStats` over positions ``(T, N, 3)`` (e.g. the hold phase)."""
    err = angle_errors_deg(pos_ned, drone_in_slot, center_ned)
    if err.size == 0:
        raise ValueError("no samples")
    mag = np.abs(err)
    return AngleErrorStats(float(mag.mean()), float(mag.max()), float(err.std()), err.shape[0])


def tracking_stats(pos_ned: ArrayLike, ref_pos_ned: ArrayLike) -> TrackingStats:
    """:class:`TrackingStats` of positions against the reference, both ``(T, N, 3)``."""
    p = np.asarray(pos_ned, dtype=np.float64)
    r = np.asarray(ref_pos_ned, dtype=np.float64)
    if p.shape != r.shape or p.ndim != 3 or p.shape[0] == 0:
        raise ValueError(f"positions {p.shape} and reference {r.shape} must be equal (T, N, 3)")
    err = np.linalg.norm(p - r, axis=2)
    per = np.sqrt((err**2).mean(axis=0))
    return TrackingStats(
        float(np.sqrt((err**2).mean())), float(err.max()), tuple(float(x) for x in per)
    )


def min_pairwise_distance(pos_ned: ArrayLike) -> PairDistance:
    """Closest approach of any two drones over positions ``(T, N, 3)`` (or one sample ``(N, 3)``)."""
    p = np.asarray(pos_ned, dtype=np.float64)
    if p.ndim == 2:
        p = p[None]
    n = p.shape[1]
    if n < 2 or p.shape[0] == 0:
        raise ValueError(f"need samples of at least two drones, got shape {p.shape}")
    ii, jj = np.triu_indices(n, k=1)
    d = np.linalg.norm(p[:, ii] - p[:, jj], axis=2)
    t, k = np.unravel_index(int(np.argmin(d)), d.shape)
    return PairDistance(float(d[t, k]), int(t), int(ii[k]), int(jj[k]))


class RunningStats:
    """Sums of values, |values| and values^2, the largest |value|, and the counts."""

    def __init__(self) -> None:
        self.rows = 0
        self.count = 0
        self.total = self.total_abs = self.total_sq = self.max_abs = 0.0

    def add(self, values: FloatArray) -> None:
        self.rows += 1
        self.count += values.size
        self.total += float(values.sum())
        mag = np.abs(values)
        self.total_abs += float(mag.sum())
        self.total_sq += float((values * values).sum())
        self.max_abs = max(self.max_abs, float(mag.max()))


class FormationMetrics:
    """Streaming accumulator for a flight: call :meth:`add` every tick, read :meth:`summary`.

    Running sums and extremes only (the angle statistics too), so memory stays constant however
    long the flight: a two-hour soak adds ~580 k angle samples.
    """

    def __init__(self, drone_in_slot: ArrayLike, *, circle: bool = True) -> None:
        self._order = np.asarray(drone_in_slot, dtype=np.intp)
        self._circle = circle
        self.angle = RunningStats()
        self._sq_sum = np.zeros(len(self._order))
        self._count = 0
        self._track_max = 0.0
        self._hold_sq_sum = np.zeros(len(self._order))
        self._hold_count = 0
        self.min_distance = PairDistance(math.inf, -1, -1, -1)
        self.max_speed_mps = 0.0
        self.max_accel_mps2 = 0.0

    def add(
        self,
        pos_ned: ArrayLike,
        ref_pos_ned: ArrayLike,
        *,
        in_hold: bool,
        vel_ned: ArrayLike | None = None,
        acc_ned: ArrayLike | None = None,
    ) -> None:
        """One sample of the swarm's true positions ``(N, 3)`` and the reference."""
        p = np.asarray(pos_ned, dtype=np.float64)
        err = np.linalg.norm(p - np.asarray(ref_pos_ned, dtype=np.float64), axis=1)
        self._sq_sum += err**2
        self._count += 1
        self._track_max = max(self._track_max, float(err.max()))
        if in_hold:
            self._hold_sq_sum += err**2
            self._hold_count += 1
            if self._circle:
                self.angle.add(angle_errors_deg(p, self._order))
        closest = min_pairwise_distance(p)
        if closest.distance_m < self.min_distance.distance_m:
            self.min_distance = PairDistance(
                closest.distance_m, self._count - 1, closest.i, closest.j
            )
        if vel_ned is not None:
            speed = float(np.linalg.norm(np.asarray(vel_ned), axis=1).max())
            self.max_speed_mps = max(self.max_speed_mps, speed)
        if acc_ned is not None:
            accel = float(np.linalg.norm(np.asarray(acc_ned), axis=1).max())
            self.max_accel_mps2 = max(self.max_accel_mps2, accel)

    def angle_stats(self) -> AngleErrorStats | None:
        """Hold-phase angle statistics (``None`` before any hold sample or off the circle)."""
        a = self.angle
        if a.rows == 0:
            return None
        mean = a.total / a.count
        std = math.sqrt(max(a.total_sq / a.count - mean * mean, 0.0))
        return AngleErrorStats(a.total_abs / a.count, a.max_abs, std, a.rows)

    def tracking_rms_m(self, *, hold_only: bool = False) -> float:
        """RMS tracking error over all drones (whole flight or hold phase)."""
        sq, cnt = (
            (self._hold_sq_sum, self._hold_count) if hold_only else (self._sq_sum, self._count)
        )
        if cnt == 0:
            return math.nan
        return float(np.sqrt(sq.sum() / (cnt * len(sq))))

    @property
    def tracking_max_m(self) -> float:
        return self._track_max

    def summary(self) -> dict[str, float | int | None]:
        """Flat figures for tables and JSON."""
        a = self.angle_stats()
        return {
            "angle_err_mean_deg": None if a is None else a.mean_deg,
            "angle_err_max_deg": None if a is None else a.max_deg,
            "angle_err_std_deg": None if a is None else a.std_deg,
            "tracking_rms_m": self.tracking_rms_m(),
            "tracking_hold_rms_m": self.tracking_rms_m(hold_only=True),
            "tracking_max_m": self._track_max,
            "min_distance_m": self.min_distance.distance_m,
            "max_speed_mps": self.max_speed_mps,
            "max_accel_mps2": self.max_accel_mps2,
            "samples": self._count,
        }
