"""What the estimator eats each frame, and the per-item checks that keep bad values out.

Frames: ``own_vio`` and each ``peer_vio`` entry are (position, velocity) in the *sending drone's
own* VIO frame (local NED, origin where its VIO started; orientations agree because compasses are
aligned). ``detections[j] = p_ij`` is drone j as seen by this drone i, in i's local NED frame;
``peer_detections[j] = p_ji`` is this drone as seen by j, in j's local NED frame (received by
radio). ``ranges[j] = d_ij`` is the raw UWB distance, metres. Optional ``*_sigmas`` override the
config's distance-based detection sigma per item (the vision layer's quality figure), metres.
Optional ``*_times`` give a detection's capture time on this daemon's clock (seconds; default
``t``): the estimator moves a late detection to ``t`` with the relative velocity. Peer VIO is
expected at ``t``: the daemon extrapolates the last report with its velocity,
``pos + vel (t - t_report)``, and gives the report time in ``peer_vio_times[j]`` (default ``t``,
a fresh report); the estimator widens that VIO block by the extrapolation's error bound and
counts it as a measurement at ``t_report``, not ``t``. ``own_vio_status`` is the own odometry's
health (:class:`~swarmd.runtime.datums.VioStatus`): ``LOST`` means the own position and velocity
are not used this frame (as if missing), ``DEGRADED`` that every VIO block's sigma is multiplied
by ``vio_degraded_sigma_scale``; ``OK`` and ``RESET`` are used as they are (a reset is signalled
to the estimator by :meth:`~swarmd.estimation.RelativeEstimator.reset_vio_offset`).
``relayed_detections[(j, k)] = p_jk`` is neighbour j's detection of another drone k (k minus j,
j's local NED), relayed in j's state message: the initialization composes them to reach drones
that no camera pairs with this drone directly (:mod:`swarmd.estimation.relay`).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import structlog
from numpy.typing import ArrayLike, NDArray

from swarmd.estimation.config import EstimatorConfig
from swarmd.runtime.datums import VioStatus

_log = structlog.get_logger(__name__)

Vec3 = NDArray[np.float64]
# isinstance() classes, built once (a union written inline in the call is built on every call)
_REAL = int | float | np.floating
_SEQUENCE = (tuple, list)
PosVel = tuple[ArrayLike, ArrayLike]


@dataclass(frozen=True, slots=True)
class EstimatorInput:
    """One estimator frame of drone i at time ``t`` (seconds, daemon clock)."""

    t: float
    own_vio: PosVel
    peer_vio: Mapping[int, PosVel] = field(default_factory=dict)
    detections: Mapping[int, ArrayLike] = field(default_factory=dict)
    peer_detections: Mapping[int, ArrayLike] = field(default_factory=dict)
    ranges: Mapping[int, float] = field(default_factory=dict)
    detection_sigmas: Mapping[int, float] = field(default_factory=dict)
    peer_detection_sigmas: Mapping[int, float] = field(default_factory=dict)
    detection_times: Mapping[int, float] = field(default_factory=dict)
    peer_detection_times: Mapping[int, float] = field(default_factory=dict)
    relayed_detections: Mapping[tuple[int, int], ArrayLike] = field(default_factory=dict)
    peer_vio_times: Mapping[int, float] = field(default_factory=dict)
    own_vio_status: VioStatus = VioStatus.OK


@dataclass(slots=True)
class CleanFrame:
    """A validated frame: only finite, plausible items remain (indices are neighbours of i)."""

    t: float
    own_pos: Vec3 | None
    own_vel: Vec3 | None
    peer_pos: dict[int, Vec3]
    peer_vel: dict[int, Vec3]
    detections: dict[int, tuple[Vec3, float, float]]  # p_ij, sigma_m, age_s (t - capture time)
    peer_detections: dict[int, tuple[Vec3, float, float]]  # p_ji, sigma_m, age_s
    ranges: dict[int, float]
    relayed: dict[tuple[int, int], tuple[Vec3, float]] = field(default_factory=dict)  # p_jk, sigma
    # t - report time of each peer_pos/peer_vel entry (>= 0; absent: 0, a fresh report)
    peer_vio_age: dict[int, float] = field(default_factory=dict)
    own_vio_degraded: bool = False  # own VIO DEGRADED: VIO block sigmas scaled up


class InputChecker:
    """Per-item validation of :class:`EstimatorInput`; counts and logs every rejection.

    A rejection is logged at the 1st, 2nd, 4th, 8th, ... occurrence of its kind (with the running
    count), so a persistently bad source is visible without flooding the log.
    """

    def __init__(self, self_index: int, n_drones: int, config: EstimatorConfig) -> None:
        self._i = self_index
        self._n = n_drones
        self._cfg = config
        self.counts: Counter[str] = Counter()
        # the limits, read once per checker (the config is frozen)
        self._max_vio_position_m = config.max_vio_position_m
        self._max_vio_speed_mps = config.max_vio_speed_mps
        self._min_detection_m = config.min_detection_m
        self._max_detection_m = config.max_detection_m
        self._max_detection_age_s = config.max_detection_age_s
        self._max_detection_lead_s = config.max_detection_lead_s
        self._detection_sigma_min_m = config.detection_sigma_min_m
        self._detection_sigma_rel = config.detection_sigma_rel
        self._max_range_m = config.max_range_m

    def reject(self, kind: str, **context: Any) -> None:
        """Count one rejected item of ``kind`` and log it (rate-limited by powers of two)."""
        self.counts[kind] += 1
        count = self.counts[kind]
        if count & (count - 1) == 0:
            _log.warning("estimator_input_rejected", kind=kind, count=count, **context)

    def _peer_ok(self, j: object, what: str) -> bool:
        if type(j) is int and 0 <= j < self._n and j != self._i:  # the common case, same verdict
            return True
        if isinstance(j, bool) or not isinstance(j, int | np.integer) or not 0 <= j < self._n:
            self.reject(f"{what}_unknown_peer", peer=repr(j))
            return False
        if j == self._i:
            self.reject(f"{what}_self", peer=int(j))
            return False
        return True

    def _vec(self, value: object, what: str, peer: int | None, part: str = "") -> Vec3 | None:
        """``value`` as a finite float 3-vector, or None (rejected as ``{what}{part}_...``)."""
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            self.reject(f"{what}{part}_malformed", peer=peer)
            return None
        if arr.shape != (3,):
            self.reject(f"{what}{part}_malformed", peer=peer, shape=str(arr.shape))
            return None
        x, y, z = arr.tolist()  # == np.isfinite(arr).all(), without two ufunc calls
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            self.reject(f"{what}{part}_nonfinite", peer=peer)
            return None
        return arr

    def _sigma(self, sigmas: Mapping[int, float], j: int, what: str, default: float) -> float:
        if j not in sigmas:
            return default
        s = sigmas[j]
        if isinstance(s, _REAL) and math.isfinite(s) and s > 0.0:
            return max(float(s), self._detection_sigma_min_m)  # the floor holds for overrides too
        self.reject(f"{what}_sigma_invalid", peer=j)
        return default

    def _pos_vel(self, pv: object, what: str, peer: int | None) -> tuple[Vec3 | None, Vec3 | None]:
        """Position and velocity, each checked on its own (a lost position keeps the velocity)."""
        if not isinstance(pv, _SEQUENCE) or len(pv) != 2:
            self.reject(f"{what}_malformed", peer=peer)
            return None, None
        pos = self._vec(pv[0], what, peer, "_pos")
        vel = self._vec(pv[1], what, peer, "_vel")
        # |v| as np.linalg.norm(v) computes it: sqrt(v.dot(v)), the same BLAS dot
        if pos is not None and math.sqrt(pos.dot(pos)) > self._max_vio_position_m:
            self.reject(f"{what}_pos_absurd", peer=peer)
            pos = None
        if vel is not None and math.sqrt(vel.dot(vel)) > self._max_vio_speed_mps:
            self.reject(f"{what}_vel_absurd", peer=peer)
            vel = None
        return pos, vel

    def _detection(
        self,
        value: object,
        j: int,
        sigmas: Mapping[int, float],
        times: Mapping[int, float],
        t: float,
        what: str,
    ) -> tuple[Vec3, float, float] | None:
        p = self._vec(value, what, j)
        if p is None:
            return None
        dist = math.sqrt(p.dot(p))  # == np.linalg.norm(p)
        if not self._min_detection_m <= dist <= self._max_detection_m:
            self.reject(f"{what}_out_of_range", peer=j, distance_m=dist)
            return None
        age = 0.0
        if j in times:
            t_meas = times[j]
            if not isinstance(t_meas, _REAL) or not math.isfinite(t_meas):
                self.reject(f"{what}_time_invalid", peer=j)
                return None
            age = t - float(t_meas)
            if age > self._max_detection_age_s or age < -self._max_detection_lead_s:
                self.reject(f"{what}_time_out_of_window", peer=j, age_s=age)
                return None
            age = max(age, 0.0)
        default = max(self._detection_sigma_min_m, self._detection_sigma_rel * dist)
        return p, self._sigma(sigmas, j, what, default), age

    def check(self, inp: EstimatorInput) -> CleanFrame | None:
        """Validate ``inp`` item by item; None when the frame itself is unusable (bad ``t``)."""
        if not isinstance(inp.t, _REAL) or not math.isfinite(inp.t):
            self.reject("frame_time_nonfinite")
            return None
        frame = CleanFrame(float(inp.t), None, None, {}, {}, {}, {}, {})
        status = inp.own_vio_status
        if status is not VioStatus.LOST:  # LOST: finite but meaningless, never fused
            frame.own_pos, frame.own_vel = self._pos_vel(inp.own_vio, "own_vio", None)
            frame.own_vio_degraded = status is VioStatus.DEGRADED
        vio_times = inp.peer_vio_times
        for j, pv in inp.peer_vio.items():
            if not self._peer_ok(j, "peer_vio"):
                continue
            age = 0.0
            if j in vio_times:
                t_report = vio_times[j]
                if not isinstance(t_report, _REAL) or not math.isfinite(t_report):
                    self.reject("peer_vio_time_invalid", peer=int(j))
                    continue  # an unknown report age: the extrapolation cannot be bounded
                age = max(frame.t - float(t_report), 0.0)
            pos, vel = self._pos_vel(pv, "peer_vio", j)
            if pos is not None:
                frame.peer_pos[int(j)] = pos
            if vel is not None:
                frame.peer_vel[int(j)] = vel
            if age != 0.0 and (pos is not None or vel is not None):
                frame.peer_vio_age[int(j)] = age
        for j, p in inp.detections.items():
            if self._peer_ok(j, "detection") and (
                det := self._detection(
                    p, int(j), inp.detection_sigmas, inp.detection_times, frame.t, "detection"
                )
            ):
                frame.detections[int(j)] = det
        for j, p in inp.peer_detections.items():
            if self._peer_ok(j, "peer_detection") and (
                det := self._detection(
                    p,
                    int(j),
                    inp.peer_detection_sigmas,
                    inp.peer_detection_times,
                    frame.t,
                    "peer_detection",
                )
            ):
                frame.peer_detections[int(j)] = det
        for j, d in inp.ranges.items():
            if not self._peer_ok(j, "range"):
                continue
            if not isinstance(d, _REAL) or isinstance(d, bool):
                self.reject("range_malformed", peer=int(j))
            elif not math.isfinite(d):
                self.reject("range_nonfinite", peer=int(j))
            elif not 0.0 <= d <= self._max_range_m:
                self.reject("range_out_of_range", peer=int(j), range_m=float(d))
            else:
                frame.ranges[int(j)] = float(d)
        for pair, p in inp.relayed_detections.items():
            if not isinstance(pair, tuple) or len(pair) != 2:
                self.reject("relayed_detection_malformed", pair=repr(pair))
                continue
            j, k = pair
            if not (
                self._peer_ok(j, "relayed_detection") and self._peer_ok(k, "relayed_detection")
            ):
                continue
            if j == k:
                self.reject("relayed_detection_self", peer=int(j))
                continue
            det = self._detection(p, int(j), {}, {}, frame.t, "relayed_detection")
            if det is not None:
                frame.relayed[(int(j), int(k))] = (det[0], det[1])
        return frame
