"""Drone i's relative-position estimator: eq. J per frame, eq. J_init over a static window.

Output frame: ``x[j] = x_ij = pos_j - pos_i`` in drone i's local NED frame (z down), metres; row
i is zero, rows never initialised are NaN.

Per frame k and neighbour j the cost J (see :mod:`swarmd.estimation.residuals`) has the blocks

* ``detection``       ``p_ij - x``, sigma from the vision layer or ``max(floor, rel * |p|)``, Huber;
* ``peer_detection``  ``p_ji + x``, same sigma model, Huber;
* ``range``           ``|x| - d_ij`` with ``d_ij`` from the pair's causal SG filter, Huber;
* ``vio``             ``(X_j - X_i) - x`` with ``X_j - X_i = vio_j - vio_i + c_j``: the VIO offset
  ``c_j`` is fixed when j is anchored (at :meth:`RelativeEstimator.initialize`, or on the first
  frame after :meth:`RelativeEstimator.reset_vio_offset` whose VIO of j is recent enough,
  ``0.5 a_max age^2 <= vio_sigma_m``); sigma
  ``hypot(g * hypot(vio_sigma_m, vio_drift_rel * s), 0.5 * a_max * age^2)``: the drift part
  grows with the path ``s`` both drones flew since, ``g = vio_degraded_sigma_scale`` while the
  own VIO is DEGRADED (1 otherwise), and ``vio_j`` extrapolated by the daemon from a report
  ``age`` seconds old at that report's velocity is off by at most ``0.5 a_max age^2`` if j
  accelerates by at most ``a_max = peer_accel_max_mps2``. No own VIO (missing, or LOST) or no
  VIO of j: no block;
* ``prior``           ``x(k-1) + dv dt - x`` with ``dv = v_j - v_i`` averaged over the interval
  (trapezoid), sigma ``prior_sigma_mps * dt``; when a velocity is unknown -- own missing or
  LOST, or j's last report older than ``peer_velocity_hold_s`` (its report time, not the frame
  that carried it) -- the prior holds ``x(k-1)`` with the looser ``hold_sigma_mps * dt``.

A detection captured ``age`` seconds before the frame (camera pipeline, radio) is first moved to
the frame time with the relative velocity: ``p_ij + dv age``, ``p_ji - dv age``.

Each block exists only when its data arrived this frame (and its ablation switch is on); the prior
is always there, so every row stays solvable. A row's last-measurement time (``age_s``, ``stale``)
is the frame time for a detection or range, and the report time ``t - age`` for a VIO block, so a
neighbour heard of only through extrapolated VIO goes stale ``stale_after_s`` after its report.
Rows are independent given the frame, and are solved together by the batched Gauss-Newton in
:func:`swarmd.estimation.residuals.solve`, warm-started from ``x(k-1)``.

Eq. J_init (static window, no VIO): every own detection, peer detection and gated range of the
window is a block on the constant ``x_ij^0``. A neighbour with no detection in the window stays
unknown (NaN) until the first detection in flight initialises it from that frame's vision blocks.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import structlog
from numpy.typing import NDArray

from swarmd.estimation.config import EstimatorConfig
from swarmd.estimation.inputs import CleanFrame, EstimatorInput, InputChecker
from swarmd.estimation.range_filter import RangeFilter
from swarmd.estimation.relay import compose_positions
from swarmd.estimation.residuals import BlockStack, linear_residuals, solve
from swarmd.runtime.datums import RelativeEstimate

_log = structlog.get_logger(__name__)

DETECTION = "detection"
PEER_DETECTION = "peer_detection"
RANGE = "range"
VIO = "vio"
PRIOR = "prior"
RELAYED = "relayed_detection"  # initialization only: through other drones' detections
MEASUREMENT_BLOCKS = frozenset({DETECTION, PEER_DETECTION, RANGE, VIO})

_MAD_TO_SIGMA = 1.4826
_INIT_SCATTER_WARN = 2.0  # whitened per-axis RMS of the init detections that means "not static"
# Linear block slots of one update row: (name, sign of x in the residual, Huber?).
_SLOTS = (
    (DETECTION, -1.0, True),
    (PEER_DETECTION, 1.0, True),
    (VIO, -1.0, False),
    (PRIOR, -1.0, False),
)
_SLOT_SIGN = np.array([s for _, s, _ in _SLOTS])
_SLOT_ROBUST = np.array([r for _, _, r in _SLOTS])
_VISION_SIGN = np.array([-1.0, 1.0])
_VISION_ROBUST = np.array([True, True])
# A row's blocks as a bit mask in update(): bit k set = block _BLOCK_NAMES[k] used.
_BLOCK_NAMES = (DETECTION, PEER_DETECTION, RANGE, VIO, PRIOR)
_DETECTION_BIT, _PEER_DETECTION_BIT, _RANGE_BIT, _VIO_BIT, _PRIOR_BIT = 1, 2, 4, 8, 16
_VISION_MASK = _DETECTION_BIT | _PEER_DETECTION_BIT
_MEASUREMENT_MASK = _DETECTION_BIT | _PEER_DETECTION_BIT | _RANGE_BIT | _VIO_BIT
_FRESH_MASK = _DETECTION_BIT | _PEER_DETECTION_BIT | _RANGE_BIT  # measured at the frame time
_BLOCK_SETS = tuple(
    frozenset(name for k, name in enumerate(_BLOCK_NAMES) if mask >> k & 1)
    for mask in range(1 << len(_BLOCK_NAMES))
)
Vec = list[float]  # a 3-vector as Python floats (NED, metres or m/s)
_ZERO3: Vec = [0.0, 0.0, 0.0]
_NAN3: Vec = [math.nan, math.nan, math.nan]  # never modified in place (rows are replaced)


def _norm(v: NDArray[np.float64]) -> float:
    """``np.linalg.norm(v)`` of a 3-vector, which is ``sqrt(v.dot(v))``, without its wrapper."""
    return math.sqrt(v.dot(v))


def _moved_detection(
    detection: tuple[NDArray[np.float64], float, float], rel_vel: Vec | None, sign: float
) -> tuple[Vec, float]:
    """``(p + sign dv age, 1 / sigma^2)`` of a detection ``(p, sigma, age)`` (``dv = rel_vel``)."""
    p, sigma, age = detection
    target: Vec = p.tolist()
    if rel_vel is not None and age != 0.0:
        target = [
            target[0] + sign * rel_vel[0] * age,
            target[1] + sign * rel_vel[1] * age,
            target[2] + sign * rel_vel[2] * age,
        ]
    return target, 1.0 / (sigma * sigma)


@dataclass(frozen=True, slots=True)
class _InitBlocks:
    """One neighbour's J_init data: (p, sigma, age) of own and peer detections, gated ranges.

    ``relayed``: no camera pairs the two directly; ``own`` then holds the one position composed
    through other drones' detections (:mod:`swarmd.estimation.relay`) with its sigma.
    """

    own: list[tuple[NDArray[np.float64], float, float]]  # p_ij, sigma_m, age_s
    peer: list[tuple[NDArray[np.float64], float, float]]
    ranges: list[float]
    relayed: bool = False


class NotInitializedError(RuntimeError):
    """:meth:`RelativeEstimator.update` was called before :meth:`RelativeEstimator.initialize`."""


@dataclass(frozen=True, slots=True)
class NeighbourQuality:
    """How much to trust row j.

    ``age_s`` is the time since the last measurement block (detection either way or range at its
    frame time, VIO at its report time; inf if never); ``stale`` is ``age_s > stale_after_s`` or
    not initialised; ``blocks_used`` are the blocks of the last solve; ``cov_ned`` is the
    Gauss-Newton covariance ``H^-1`` (m^2, NED).
    """

    peer: int
    initialized: bool
    stale: bool
    age_s: float
    blocks_used: frozenset[str]
    cov_ned: NDArray[np.float64]
    vio_anchored: bool

    @property
    def sigma_m(self) -> float:
        """Largest 1-sigma axis of the covariance ellipsoid, metres (NaN if unknown)."""
        if not np.isfinite(self.cov_ned).all():
            return math.nan
        return float(math.sqrt(max(float(np.linalg.eigvalsh(self.cov_ned)[-1]), 0.0)))


class RelativeEstimator:
    """Estimates ``x_ij`` for every neighbour j of drone ``self_index`` (see the module doc)."""

    def __init__(
        self, self_index: int, n_drones: int, config: EstimatorConfig | None = None
    ) -> None:
        if n_drones < 1 or not 0 <= self_index < n_drones:
            raise ValueError(f"self_index {self_index} outside a swarm of {n_drones}")
        self.self_index = self_index
        self.n_drones = n_drones
        self.config = config if config is not None else EstimatorConfig()
        cfg = self.config
        n = n_drones
        self._checker = InputChecker(self_index, n, cfg)
        self._neighbours = [j for j in range(n) if j != self_index]
        self._neighbour_index = np.array(self._neighbours, dtype=np.intp)  # rows: all neighbours
        self._filters = {
            j: RangeFilter(cfg.range_filter, max_range_m=cfg.max_range_m) for j in self._neighbours
        }
        self._use_vision = cfg.use_vision
        self._use_uwb = cfg.use_uwb
        self._range_inv_var = 1.0 / cfg.uwb_sigma_m**2
        self._peer_velocity_hold_s = cfg.peer_velocity_hold_s
        self._x = np.full((n, 3), np.nan)
        self._x[self_index] = 0.0
        self._cov = np.full((n, 3, 3), np.nan)
        self._blocks: list[frozenset[str]] = [frozenset()] * n
        # Per-drone state, indexed by drone; 3-vectors as lists of floats, NaN when unknown.
        self._last_meas_t = [-math.inf] * n
        self._vio_offset = [_NAN3] * n
        self._anchor_pending = [False] * n
        self._peer_vel = [_NAN3] * n
        self._peer_speed = [math.nan] * n  # |peer_vel|
        self._peer_vel_t = [-math.inf] * n  # report time of _peer_vel
        self._prev_rel_vel = [_NAN3] * n
        self._path_m = [0.0] * n  # distance flown per drone since initialize (own row = i)
        self._path_at_anchor_m = [(0.0, 0.0)] * n  # (own, peer) path when j was anchored
        self._t_prev: float | None = None
        self._initialized = False

    # -- public API -------------------------------------------------------------------------

    @property
    def initialized(self) -> bool:
        """True once :meth:`initialize` succeeded."""
        return self._initialized

    @property
    def t(self) -> float | None:
        """Time of the last accepted frame, seconds."""
        return self._t_prev

    @property
    def rejections(self) -> Mapping[str, int]:
        """Rejected input items by kind (``detection_nonfinite``, ``range_outlier``, ...)."""
        return dict(self._checker.counts)

    def initialize(self, window: Sequence[EstimatorInput]) -> NDArray[np.float64]:
        """Solve eq. J_init over ``window`` (all drones static), anchor the VIO offsets.

        Uses detections both ways and the window's ranges (gated by the window's median/MAD, then
        Huber) regardless of the ablation switches; frames older than ``init_window_s`` before the
        newest are ignored (the caller may pass a longer ring buffer); primes the range filters.
        Logs ``estimator_init_inconsistent`` when a neighbour's detections scatter far more than
        their sigmas allow (someone moved during the window). Returns ``(N, 3)``.

        Raises:
            ValueError: the window is empty or holds no usable frame.
        """
        frames = [f for f in (self._checker.check(w) for w in window) if f is not None]
        if not frames:
            raise ValueError("initialization window holds no usable frame")
        frames.sort(key=lambda f: f.t)
        cfg = self.config
        oldest = frames[-1].t - cfg.init_window_s - 1e-9
        frames = [f for f in frames if f.t >= oldest]
        n = self.n_drones
        self._x = np.full((n, 3), np.nan)
        self._x[self.self_index] = 0.0
        self._cov = np.full((n, 3, 3), np.nan)
        self._blocks = [frozenset()] * n
        self._last_meas_t = [-math.inf] * n
        self._vio_offset = [_NAN3] * n
        self._anchor_pending = [False] * n
        self._path_m = [0.0] * n
        self._path_at_anchor_m = [(0.0, 0.0)] * n

        rows: list[int] = []
        blocks: list[_InitBlocks] = []
        composed: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None
        for j in self._neighbours:
            own = [f.detections[j] for f in frames if j in f.detections]
            peer = [f.peer_detections[j] for f in frames if j in f.peer_detections]
            ranges = self._gated_window_ranges(j, frames)
            seen = [
                f.t for f in frames if j in f.detections or j in f.peer_detections or j in f.ranges
            ]
            if seen:
                self._last_meas_t[j] = max(seen)
            relayed = not own and not peer
            if relayed:
                if composed is None:
                    composed = compose_positions(self.self_index, n, self._detection_edges(frames))
                x_j, sigma_j = composed[0][j], float(composed[1][j])
                if not np.isfinite(x_j).all():
                    _log.warning("estimator_init_no_vision", self_index=self.self_index, peer=j)
                    continue
                own = [(x_j, sigma_j, 0.0)]
            rows.append(j)
            blocks.append(_InitBlocks(own, peer, ranges, relayed))

        if rows:
            self._solve_init(rows, blocks)
        for j in rows:
            self._anchor_from_window(j, frames)
        for j in self._neighbours:
            flt = self._filters[j]
            flt.reset()
            for f in frames:
                if j in f.ranges:
                    flt.push(f.t, f.ranges[j])
        last = frames[-1]
        self._prev_rel_vel = [_NAN3] * n
        self._peer_vel = [_NAN3] * n
        self._peer_speed = [math.nan] * n
        self._peer_vel_t = [-math.inf] * n
        for f in frames:
            for j, v in f.peer_vel.items():
                self._peer_vel[j] = v.tolist()
                self._peer_speed[j] = _norm(v)
                self._peer_vel_t[j] = f.t - f.peer_vio_age.get(j, 0.0)
        if last.own_vel is not None:
            own_vel = last.own_vel.tolist()
            for j in self._neighbours:
                if last.t - self._peer_vel_t[j] <= cfg.peer_velocity_hold_s:
                    self._prev_rel_vel[j] = [
                        a - b for a, b in zip(self._peer_vel[j], own_vel, strict=True)
                    ]
        self._t_prev = last.t
        self._initialized = True
        _log.info(
            "estimator_initialized",
            self_index=self.self_index,
            frames=len(frames),
            span_s=round(last.t - frames[0].t, 3),
            known=rows,
            x0_ned={j: [round(float(v), 3) for v in self._x[j]] for j in rows},
        )
        return self.estimate()

    def update(self, inp: EstimatorInput) -> NDArray[np.float64]:
        """Fuse one frame (eq. J); returns ``(N, 3)``: row j = ``x_ij`` (NED), row i = 0.

        A frame with a non-finite or backwards time is rejected as a whole (counted, logged) and
        the previous estimate is returned.

        Raises:
            NotInitializedError: :meth:`initialize` has not run.
        """
        if not self._initialized or self._t_prev is None:
            raise NotInitializedError("RelativeEstimator.update() before initialize()")
        frame = self._checker.check(inp)
        if frame is None:
            return self.estimate()
        if frame.t < self._t_prev:
            self._checker.reject("frame_time_backwards", t=frame.t, t_prev=self._t_prev)
            return self.estimate()
        cfg = self.config
        dt = frame.t - self._t_prev
        # The 3-vectors of one row are Python floats here: a few float operations each, where
        # numpy would spend ~1 us per call on arrays this small (same IEEE operations, same order).
        own_vel: Vec | None = None
        if frame.own_vel is not None:
            self._path_m[self.self_index] += _norm(frame.own_vel) * dt
            own_vel = frame.own_vel.tolist()
        own_pos = None if frame.own_pos is None else frame.own_pos.tolist()
        x_prev: list[Vec] = self._x.tolist()

        # the stack of the solved rows, flat; slots: detection, peer_detection, vio, prior
        rows: list[int] = []
        x0: list[float] = []
        offset: list[float] = []
        inv_var: list[float] = []
        range_m: list[float] = []
        range_iv: list[float] = []
        used: dict[int, int] = {}  # block masks (see _BLOCK_SETS)
        for j in self._neighbours:
            peer_vel = self._peer_velocity(frame, j, dt)
            rel_vel = (
                [peer_vel[0] - own_vel[0], peer_vel[1] - own_vel[1], peer_vel[2] - own_vel[2]]
                if peer_vel is not None and own_vel is not None
                else None
            )
            prev_rel_vel = self._prev_rel_vel[j]
            self._prev_rel_vel[j] = rel_vel if rel_vel is not None else _NAN3
            names, det, peer_det, rng = self._measurement_blocks(frame, j, rel_vel)

            x_j = x_prev[j]
            if not math.isfinite(x_j[0]):  # never initialised: only vision can start it
                if names & _VISION_MASK:
                    self._late_init(j, det, peer_det, rng)
                    used[j] = names
                continue

            prior, s_prior = self._prior(x_j, rel_vel, prev_rel_vel, dt)
            names |= _PRIOR_BIT
            vio = self._vio_block(own_pos, frame, j, prediction=prior)
            if vio is not None:
                names |= _VIO_BIT
            rows.append(j)
            used[j] = names
            x0 += x_j
            offset += det[0] if det is not None else _ZERO3
            offset += peer_det[0] if peer_det is not None else _ZERO3
            offset += vio[0] if vio is not None else _ZERO3
            offset += prior
            inv_var.append(det[1] if det is not None else 0.0)
            inv_var.append(peer_det[1] if peer_det is not None else 0.0)
            inv_var.append(1.0 / (vio[1] * vio[1]) if vio is not None else 0.0)
            inv_var.append(1.0 / (s_prior * s_prior))
            range_m.append(rng if rng is not None else 0.0)
            range_iv.append(self._range_inv_var if rng is not None else 0.0)

        if rows:
            m = len(rows)
            stack = BlockStack(
                lin_sign=_SLOT_SIGN,
                lin_offset=np.array(offset).reshape(m, len(_SLOTS), 3),
                lin_inv_var=np.array(inv_var).reshape(m, len(_SLOTS)),
                lin_robust=_SLOT_ROBUST,
                range_m=np.array(range_m).reshape(m, 1),
                range_inv_var=np.array(range_iv).reshape(m, 1),
            )
            sol = solve(
                np.array(x0).reshape(m, 3),
                stack,
                huber_k=cfg.huber_k,
                max_iterations=cfg.max_iterations,
                tolerance_m=cfg.tolerance_m,
            )
            index = self._neighbour_index if m == len(self._neighbours) else rows
            self._x[index] = sol.x
            self._cov[index] = sol.cov
        for j in self._neighbours:
            names = used.get(j, 0)
            self._blocks[j] = _BLOCK_SETS[names]
            if names & _FRESH_MASK:
                self._last_meas_t[j] = frame.t
            elif names & _VIO_BIT:  # measured when j reported it, not now
                t_report = frame.t - frame.peer_vio_age.get(j, 0.0)
                if t_report > self._last_meas_t[j]:
                    self._last_meas_t[j] = t_report
        self._t_prev = frame.t
        return self.estimate()

    def reset_vio_offset(self, j: int) -> None:
        """Re-anchor neighbour j's VIO offset on the next frame carrying both VIO positions (j's
        report recent enough, see :meth:`_fresh_enough_to_anchor`; the own one not LOST).

        Call it when j reports a VIO reset or jump; ``j == self_index`` (own VIO reset) re-anchors
        every neighbour. The new offset is derived from the motion-prior prediction of that frame,
        ``c_j = x_pred - (vio_j - vio_i)``, and the drift model restarts from ``vio_sigma_m``.
        """
        if not 0 <= j < self.n_drones:
            raise ValueError(f"drone {j} outside a swarm of {self.n_drones}")
        targets = self._neighbours if j == self.self_index else [j]
        for k in targets:
            self._anchor_pending[k] = True
            self._vio_offset[k] = _NAN3
        _log.info("estimator_vio_reanchor", self_index=self.self_index, peers=targets)

    def estimate(self) -> NDArray[np.float64]:
        """A copy of the current ``(N, 3)`` estimate."""
        return self._x.copy()

    def quality(self, j: int) -> NeighbourQuality:
        """Quality of row j at the last frame."""
        if j == self.self_index or not 0 <= j < self.n_drones:
            raise ValueError(f"{j} is not a neighbour of drone {self.self_index}")
        initialized = bool(np.isfinite(self._x[j, 0]))
        age = (self._t_prev - self._last_meas_t[j]) if self._t_prev is not None else math.inf
        return NeighbourQuality(
            peer=j,
            initialized=initialized,
            stale=(not initialized) or age > self.config.stale_after_s,
            age_s=float(age),
            blocks_used=self._blocks[j],
            cov_ned=self._cov[j].copy(),
            vio_anchored=math.isfinite(self._vio_offset[j][0]),
        )

    def stale(self) -> tuple[bool, ...]:
        """Per-row stale flags (own row False)."""
        # == quality(j).stale for every neighbour, without building the NeighbourQuality objects
        t_prev, stale_after = self._t_prev, self.config.stale_after_s
        x0 = self._x[:, 0].tolist()
        last = self._last_meas_t
        return tuple(
            False
            if j == self.self_index
            else (not math.isfinite(x0[j]))
            or (t_prev - last[j] if t_prev is not None else math.inf) > stale_after
            for j in range(self.n_drones)
        )

    def as_datum(self, source: str = "estimator") -> RelativeEstimate:
        """The current estimate as the runtime's :class:`RelativeEstimate` datum."""
        if self._t_prev is None:
            raise NotInitializedError("no estimate before initialize()")
        return RelativeEstimate(
            t=self._t_prev,
            source=source,
            rel_pos_ned=self.estimate(),
            stale=self.stale(),
            blocks_used=tuple(self._blocks),
        )

    # -- internals --------------------------------------------------------------------------

    def _peer_velocity(self, frame: CleanFrame, j: int, dt: float) -> Vec | None:
        """j's velocity this frame (or its last one within the hold time); integrates its path.

        The hold runs from the velocity's report time ``t - age``: a report the daemon keeps
        extrapolating is no fresher for arriving in every frame."""
        if j in frame.peer_vel:
            vel = frame.peer_vel[j]
            self._peer_vel[j] = vel.tolist()
            self._peer_speed[j] = _norm(vel)
            self._peer_vel_t[j] = frame.t - frame.peer_vio_age.get(j, 0.0)
        if frame.t - self._peer_vel_t[j] > self._peer_velocity_hold_s:
            return None
        self._path_m[j] += self._peer_speed[j] * dt
        return self._peer_vel[j]

    def _measurement_blocks(
        self, frame: CleanFrame, j: int, rel_vel: Vec | None
    ) -> tuple[int, tuple[Vec, float] | None, tuple[Vec, float] | None, float | None]:
        """Row j's blocks from the frame (ablations applied): ``(mask, detection,
        peer_detection, range)``, a detection as ``(target, 1 / sigma^2)``, the range filtered.

        A detection captured ``age`` seconds before the frame is moved to the frame time with the
        relative velocity ``dv``: ``p_ij + dv age`` and ``p_ji - dv age``.
        """
        names = 0
        det = peer_det = None
        rng = None
        if self._use_vision:
            if j in frame.detections:
                det = _moved_detection(frame.detections[j], rel_vel, 1.0)
                names |= _DETECTION_BIT
            if j in frame.peer_detections:
                peer_det = _moved_detection(frame.peer_detections[j], rel_vel, -1.0)
                names |= _PEER_DETECTION_BIT
        if self._use_uwb and j in frame.ranges:
            out = self._filters[j].push(frame.t, frame.ranges[j])
            if out.outlier:
                self._checker.counts["range_outlier"] += 1
            elif out.filtered_m is not None:
                rng = out.filtered_m
                names |= _RANGE_BIT
        return names, det, peer_det, rng

    def _prior(
        self, x_prev: Vec, rel_vel: Vec | None, prev_rel_vel: Vec, dt: float
    ) -> tuple[Vec, float]:
        """Motion-prior target ``x(k-1) + dv dt`` (trapezoid ``dv``) and its sigma, metres."""
        cfg = self.config
        if rel_vel is None:
            return x_prev, max(cfg.hold_sigma_mps * dt, cfg.prior_sigma_min_m)
        v = rel_vel
        if math.isfinite(prev_rel_vel[0]):
            v = [
                0.5 * (rel_vel[0] + prev_rel_vel[0]),
                0.5 * (rel_vel[1] + prev_rel_vel[1]),
                0.5 * (rel_vel[2] + prev_rel_vel[2]),
            ]
        target = [x_prev[0] + v[0] * dt, x_prev[1] + v[1] * dt, x_prev[2] + v[2] * dt]
        return target, max(cfg.prior_sigma_mps * dt, cfg.prior_sigma_min_m)

    def _vio_block(
        self, own_pos: Vec | None, frame: CleanFrame, j: int, prediction: Vec
    ) -> tuple[Vec, float] | None:
        """VIO target ``vio_j - vio_i + c_j`` and its sigma (drift-grown, DEGRADED-scaled, widened
        by the report age, see the module doc); anchors a pending j."""
        if own_pos is None or j not in frame.peer_pos:
            return None
        p = frame.peer_pos[j].tolist()
        vio_rel = [p[0] - own_pos[0], p[1] - own_pos[1], p[2] - own_pos[2]]
        cfg = self.config
        age = frame.peer_vio_age.get(j, 0.0)
        if self._anchor_pending[j]:
            if not self._fresh_enough_to_anchor(age):
                return None  # the offset would keep the extrapolation error for good
            self._anchor(
                j,
                [
                    prediction[0] - vio_rel[0],
                    prediction[1] - vio_rel[1],
                    prediction[2] - vio_rel[2],
                ],
            )
            return None
        c = self._vio_offset[j]
        if not math.isfinite(c[0]):
            return None
        own_at_anchor, peer_at_anchor = self._path_at_anchor_m[j]
        own_path = self._path_m[self.self_index] - own_at_anchor
        peer_path = self._path_m[j] - peer_at_anchor
        sigma = math.hypot(cfg.vio_sigma_m, cfg.vio_drift_rel * (own_path + peer_path))
        if frame.own_vio_degraded:
            sigma *= cfg.vio_degraded_sigma_scale
        if age != 0.0:
            sigma = math.hypot(sigma, 0.5 * cfg.peer_accel_max_mps2 * age * age)
        return [vio_rel[0] + c[0], vio_rel[1] + c[1], vio_rel[2] + c[2]], sigma

    def _fresh_enough_to_anchor(self, age: float) -> bool:
        """An offset is only anchored on a VIO report whose extrapolation bound
        ``0.5 a_max age^2`` is within ``vio_sigma_m`` (the anchoring sigma)."""
        cfg = self.config
        return 0.5 * cfg.peer_accel_max_mps2 * age * age <= cfg.vio_sigma_m

    def _anchor(self, j: int, offset_ned: Vec) -> None:
        self._vio_offset[j] = offset_ned
        self._anchor_pending[j] = False
        self._path_at_anchor_m[j] = (self._path_m[self.self_index], self._path_m[j])

    def _detection_edges(
        self, frames: Sequence[CleanFrame]
    ) -> list[tuple[int, int, NDArray[np.float64], float]]:
        """The window's detections as graph edges ``(observer, target, p, sigma)``, one per pair:
        the mean detection with the mean sigma. Not sigma / sqrt(count): a static pair's
        detections share their error (marker pose bias), so repeating them proves little."""
        i = self.self_index
        by_pair: dict[tuple[int, int], list[tuple[NDArray[np.float64], float]]] = {}
        for f in frames:
            for j, (p, s, _) in f.detections.items():
                by_pair.setdefault((i, j), []).append((p, s))
            for j, (p, s, _) in f.peer_detections.items():
                by_pair.setdefault((j, i), []).append((p, s))
            for pair, ps in f.relayed.items():
                by_pair.setdefault(pair, []).append(ps)
        return [
            (a, b, np.mean([p for p, _ in items], axis=0), float(np.mean([s for _, s in items])))
            for (a, b), items in by_pair.items()
        ]

    def _anchor_from_window(self, j: int, frames: list[CleanFrame]) -> None:
        """``c_j = x_ij^0 - mean(vio_j - vio_i)`` over the window, or pending if j's VIO is absent.

        Frames whose VIO of j is too old to anchor on (see :meth:`_fresh_enough_to_anchor`) are
        left out."""
        rel = [
            f.peer_pos[j] - f.own_pos
            for f in frames
            if f.own_pos is not None
            and j in f.peer_pos
            and self._fresh_enough_to_anchor(f.peer_vio_age.get(j, 0.0))
        ]
        if rel:
            self._anchor(j, (self._x[j] - np.mean(rel, axis=0)).tolist())
        else:
            self._anchor_pending[j] = True

    def _gated_window_ranges(self, j: int, frames: list[CleanFrame]) -> list[float]:
        """The window's ranges to j within the median/MAD gate of the range filter config."""
        d = np.array([f.ranges[j] for f in frames if j in f.ranges])
        if d.size == 0:
            return []
        med = float(np.median(d))
        mad = float(np.median(np.abs(d - med)))
        rf = self.config.range_filter
        gate = max(rf.min_gate_m, rf.mad_gate * _MAD_TO_SIGMA * mad)
        keep = np.abs(d - med) <= gate
        dropped = int((~keep).sum())
        if dropped:
            self._checker.counts["range_outlier"] += dropped
        return [float(v) for v in d[keep]]

    def _solve_init(self, rows: list[int], blocks: list[_InitBlocks]) -> None:
        """Eq. J_init for all ``rows`` at once: own detections in the first slots (sign -1), peer
        detections after them (sign +1), padding slots have zero weight."""
        m = len(rows)
        n_own = max(len(b.own) for b in blocks)
        n_peer = max(len(b.peer) for b in blocks)
        n_rng = max(1, max(len(b.ranges) for b in blocks))
        sign = np.concatenate([-np.ones(n_own), np.ones(n_peer)])
        offset = np.zeros((m, n_own + n_peer, 3))
        inv_var = np.zeros((m, n_own + n_peer))
        range_m = np.zeros((m, n_rng))
        range_iv = np.zeros((m, n_rng))
        x0 = np.zeros((m, 3))
        for r, b in enumerate(blocks):
            for k, (p, s, _) in enumerate(b.own):
                offset[r, k] = p
                inv_var[r, k] = 1.0 / (s * s)
            for k, (p, s, _) in enumerate(b.peer):
                offset[r, n_own + k] = p
                inv_var[r, n_own + k] = 1.0 / (s * s)
            targets = [p for p, _, _ in b.own] + [-p for p, _, _ in b.peer]
            x0[r] = np.median(np.asarray(targets), axis=0)
            range_m[r, : len(b.ranges)] = b.ranges
            range_iv[r, : len(b.ranges)] = 1.0 / self.config.uwb_sigma_m**2
        stack = BlockStack(
            lin_sign=sign,
            lin_offset=offset,
            lin_inv_var=inv_var,
            lin_robust=np.ones(n_own + n_peer, dtype=bool),
            range_m=range_m,
            range_inv_var=range_iv,
        )
        sol = solve(x0, stack, huber_k=self.config.huber_k, max_iterations=50, tolerance_m=1e-7)
        self._x[rows] = sol.x
        self._cov[rows] = sol.cov
        # whitened scatter per axis: ~1 for detections consistent with their sigmas
        res = linear_residuals(sol.x, sign, offset)
        e2 = np.einsum("mli,mli->ml", res, res) * inv_var
        scatter = np.sqrt(e2.sum(axis=1) / (3.0 * np.count_nonzero(inv_var, axis=1)))
        for j, value in zip(rows, scatter, strict=True):
            if value > _INIT_SCATTER_WARN:
                _log.warning(
                    "estimator_init_inconsistent",
                    self_index=self.self_index,
                    peer=j,
                    whitened_scatter=round(float(value), 2),
                )
        for j, b in zip(rows, blocks, strict=True):
            names = {RELAYED if b.relayed else DETECTION} if b.own else set()
            names |= {PEER_DETECTION} if b.peer else set()
            names |= {RANGE} if b.ranges else set()
            self._blocks[j] = frozenset(names)

    def _late_init(
        self,
        j: int,
        det: tuple[Vec, float] | None,
        peer_det: tuple[Vec, float] | None,
        range_filtered_m: float | None,
    ) -> None:
        """Initialise a neighbour unseen in the init window from this frame's vision (+ range):
        the blocks of :meth:`_measurement_blocks`, ``(target, 1 / sigma^2)`` or None."""
        vision_offset = np.array(
            [det[0] if det is not None else _ZERO3, peer_det[0] if peer_det is not None else _ZERO3]
        )
        vision_inv_var = np.array(
            [det[1] if det is not None else 0.0, peer_det[1] if peer_det is not None else 0.0]
        )
        ranged = range_filtered_m is not None
        range_m = np.array([range_filtered_m if range_filtered_m is not None else 0.0])
        range_iv = np.array([self._range_inv_var if ranged else 0.0])  # 0: no range block
        present = vision_inv_var > 0.0
        targets = np.where(_VISION_SIGN[:, None] < 0, vision_offset, -vision_offset)
        x0 = targets[present].mean(axis=0)
        stack = BlockStack(
            lin_sign=_VISION_SIGN,
            lin_offset=vision_offset[None],
            lin_inv_var=vision_inv_var[None],
            lin_robust=_VISION_ROBUST,
            range_m=range_m[None],
            range_inv_var=range_iv[None],
        )
        sol = solve(
            x0[None], stack, huber_k=self.config.huber_k, max_iterations=20, tolerance_m=1e-6
        )
        self._x[j] = sol.x[0]
        self._cov[j] = sol.cov[0]
        self._anchor_pending[j] = True
        _log.info(
            "estimator_late_init",
            self_index=self.self_index,
            peer=j,
            x_ned=[round(float(v), 3) for v in sol.x[0]],
        )
