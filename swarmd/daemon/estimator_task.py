"""The estimator task: builds each frame's :class:`EstimatorInput` from the shared state, runs
the initialization while the swarm is static, then eq. J at ``estimator.rate_hz``.

Each measurement is used once: the task remembers the topic sequence numbers it consumed.
The own VIO position is carried from its sample time to now with its velocity,
``pos + vel (now - t_sample)``; a ``LOST`` sample is given to the estimator as no own VIO at all
(NaN, status ``LOST``), a ``DEGRADED`` one with its status (the estimator widens the VIO blocks).
Neighbours' VIO positions (their own frames) are carried from their report time to now with
their reported velocity, for up to ``safety.peer_timeout_s``, and the report time goes with them
(``peer_vio_times``: the estimator widens the block with the age and counts it as measured at the
report time). Detections keep their capture times, which the estimator uses to move them to the
frame time.

Initialization (phase ``initializing``): frames are collected; once the window spans
``init_window_s`` and every neighbour is connected to this drone by the window's detections
(ours, theirs, or between other drones, relayed in their state messages: see
:mod:`swarmd.estimation.relay`), eq. J_init is solved. Success publishes the estimate and the
common-frame offset of this drone

    offset_i = start_0 - x_i0 - vio_i(t_init)        (offset_0 = start_0 - vio_0(t_init))

(``start_0`` = drone 0's configured ``start_ned``), and tells the flight task ``init_done``.
The connectivity check uses exactly the frames :meth:`RelativeEstimator.initialize` will use (the
last ``init_window_s``); the solve runs on a fresh estimator, which replaces the task's only if
every neighbour came out known, so a neighbour the checked window still misses means collecting
on. After ``init_timeout_s`` without all neighbours it reports ``init_failed`` with the missing
ones. No initialization while the newest own VIO sample is ``LOST``.

VIO origin changes -- an own or a neighbour's VIO reset (``reset_count``), a neighbour's
``vio_ok`` coming back, the own VIO usable again after ``LOST`` -- re-anchor the VIO offsets
concerned once initialized; before, they restart the window (its frames mix two VIO origins,
and the initial VIO offsets average over the window).
"""

from __future__ import annotations

import asyncio
import math
from collections import deque
from collections.abc import Callable, Sequence

import numpy as np
import structlog
from numpy.typing import NDArray

from swarmd.config import SwarmConfig
from swarmd.config.schema import nominal_starts_ned
from swarmd.daemon.flight_task import InternalEvent
from swarmd.daemon.state import DroneState, FrameOffset
from swarmd.estimation import EstimatorInput, RelativeEstimator
from swarmd.estimation.relay import connected
from swarmd.flight.phases import Event
from swarmd.runtime.clock import ticks
from swarmd.runtime.datums import VioSample, VioStatus
from swarmd.runtime.supervisor import TaskContext

log = structlog.get_logger(__name__)

#: Innovation check: an estimate whose distance disagrees with the filtered UWB range by more
#: than this (m, or 5 UWB sigmas if larger) is inconsistent; all known neighbours inconsistent
#: for DIVERGED_AFTER_S means the estimator has diverged (a fault: the flight holds, then lands).
INNOVATION_GATE_M = 0.5
DIVERGED_AFTER_S = 1.0
#: The frame consensus trusts a neighbour's VIO-drift figure this long after a detection of it.
CONSENSUS_VISION_S = 1.0
_VISION_BLOCKS = frozenset({"detection", "peer_detection"})
#: A solved initialization that left a neighbour unknown is retried this often (s) until
#: ``init_timeout_s``: each try solves the whole window.
INIT_RETRY_S = 0.5
_NAN3 = np.full(3, np.nan)
_NAN3.flags.writeable = False


class EstimatorTask:
    """See the module docstring."""

    def __init__(
        self, cfg: SwarmConfig, state: DroneState, events: asyncio.Queue[InternalEvent]
    ) -> None:
        self.cfg = cfg
        self.state = state
        self.events = events
        self.i = state.self_index
        self._neighbours = tuple(state.neighbours)
        self.estimator = RelativeEstimator(self.i, cfg.n_drones, cfg.estimator)
        self._starts = nominal_starts_ned(cfg)
        self._seen_detection_seq = 0
        self._seen_peer_seq = dict.fromkeys(state.neighbours, 0)
        self._seen_range_seq = dict.fromkeys(state.neighbours, 0)
        self._peer_vio_ok = dict.fromkeys(state.neighbours, True)
        self._peer_resets: dict[int, int | None] = dict.fromkeys(state.neighbours, None)
        self._own_resets: int | None = None
        self._own_lost = False  # the last own sample was LOST
        self._last_vio: VioSample | None = None  # the last usable own sample
        self._init_retry_t = -math.inf  # no initialization try before this
        self._inconsistent_since: float | None = None
        self.diverged = False
        self._window: deque[EstimatorInput] = deque()
        self._init_started: float | None = None
        self._frame_base: NDArray[np.float64] | None = None  # offset from init and VIO resets
        self._frame_corr = np.zeros(3)  # the consensus correction on top (see _frame_consensus)
        self._t_last: float | None = None
        self._vision_t = dict.fromkeys(state.neighbours, -np.inf)  # last detection either way
        self._peer_reset_t = dict.fromkeys(state.neighbours, -np.inf)
        self.last_input: EstimatorInput | None = None
        self.on_input: Callable[[EstimatorInput], None] | None = None  # e.g. the flight recorder

    def provisional_frame(self, now: float) -> FrameOffset:
        """Before initialization: assume the VIO origin is this drone's configured start."""
        return FrameOffset(now, "config", self._starts[self.i].copy())

    def build_input(self, now: float) -> EstimatorInput | None:
        """This frame's input from the shared state, or ``None`` without fresh own VIO."""
        s = self.state
        vio = s.vio.fresh(now, self.cfg.safety.vio_timeout_s)
        if vio is None:
            return None
        usable = vio.status is not VioStatus.LOST
        if usable:
            reset = self._own_resets is not None and vio.reset_count != self._own_resets
            if reset or self._own_lost:
                self._own_origin_changed(now, vio, reset)
            self._own_resets = vio.reset_count
            self._last_vio = vio
            own_vio = (vio.pos_ned + vio.vel_ned * (now - vio.t), vio.vel_ned)
        else:
            own_vio = (_NAN3, _NAN3)  # the LOST values may look finite: never hand them on
        self._own_lost = not usable
        peer_vio: dict[int, tuple[NDArray[np.float64], NDArray[np.float64]]] = {}
        peer_vio_t: dict[int, float] = {}
        peer_det: dict[int, NDArray[np.float64]] = {}
        peer_det_t: dict[int, float] = {}
        relayed: dict[tuple[int, int], NDArray[np.float64]] = {}
        for j, topic in s.peers.items():
            snap = topic.latest
            if snap is None:
                continue
            rep = snap.value
            if now - rep.t <= self.cfg.safety.peer_timeout_s and rep.vio_ok:
                peer_vio[j] = (rep.pos_ned + rep.vel_ned * (now - rep.t), rep.vel_ned)
                peer_vio_t[j] = rep.t
            if snap.seq != self._seen_peer_seq[j]:
                self._seen_peer_seq[j] = snap.seq
                reset = (
                    self._peer_resets[j] is not None and rep.vio_reset_count != self._peer_resets[j]
                )
                recovered = rep.vio_ok and not self._peer_vio_ok[j]
                if (reset or recovered) and self.estimator.initialized:
                    log.warning("estimator.peer_vio_reset", peer=j, reset_count=rep.vio_reset_count)
                    self.estimator.reset_vio_offset(j)
                    self._peer_reset_t[j] = now
                elif reset or recovered:
                    self._restart_window(f"drone {j} VIO origin changed")
                self._peer_resets[j] = rep.vio_reset_count
                self._peer_vio_ok[j] = rep.vio_ok
                p_ji = rep.detections.get(self.i)
                if p_ji is not None:
                    peer_det[j] = np.asarray(p_ji, dtype=np.float64)
                    peer_det_t[j] = rep.t
                if not self.estimator.initialized:
                    for k, p_jk in rep.detections.items():
                        if k != self.i:
                            relayed[(j, k)] = np.asarray(p_jk, dtype=np.float64)
        detections: dict[int, NDArray[np.float64]] = {}
        det_sigma: dict[int, float] = {}
        det_t: dict[int, float] = {}
        dsnap = s.detections.latest
        if dsnap is not None and dsnap.seq != self._seen_detection_seq:
            self._seen_detection_seq = dsnap.seq
            for j, d in dsnap.value.detections.items():
                detections[j] = d.rel_pos_ned
                det_sigma[j] = d.sigma_m
                det_t[j] = d.t
        ranges: dict[int, float] = {}
        for j, rtopic in s.ranges.items():
            rsnap = rtopic.latest
            if rsnap is not None and rsnap.seq != self._seen_range_seq[j]:
                self._seen_range_seq[j] = rsnap.seq
                ranges[j] = rsnap.value.raw_m
        return EstimatorInput(
            t=now,
            own_vio=own_vio,
            peer_vio=peer_vio,
            detections=detections,
            peer_detections=peer_det,
            ranges=ranges,
            detection_sigmas=det_sigma,
            detection_times=det_t,
            peer_detection_times=peer_det_t,
            relayed_detections=relayed,
            peer_vio_times=peer_vio_t,
            own_vio_status=vio.status,
        )

    def _own_origin_changed(self, now: float, vio: VioSample, reset: bool) -> None:
        """The own VIO reset (``reset``) or is usable again after ``LOST``: re-anchor every
        neighbour (a reset also moves the common frame, see :meth:`_own_vio_reset`), or restart
        the initialization window before initialization."""
        if not self.estimator.initialized:
            self._restart_window("own VIO reset" if reset else "own VIO back from LOST")
        elif reset:
            self._own_vio_reset(now, vio)
        else:
            log.warning("estimator.own_vio_recovered")
            self.estimator.reset_vio_offset(self.i)

    def _restart_window(self, why: str) -> None:
        """Drop the initialization window's frames (the init timeout keeps running)."""
        if self._window:
            log.info("estimator.init_window_restarted", reason=why, dropped=len(self._window))
        self._window.clear()

    def _init_frames(self) -> list[EstimatorInput]:
        """The frames :meth:`RelativeEstimator.initialize` uses: the last ``init_window_s``."""
        window = self._window
        oldest = window[-1].t - self.cfg.estimator.init_window_s - 1e-9
        return [w for w in window if w.t >= oldest]

    def _try_initialize(self, now: float) -> None:
        window = self._window
        cfg = self.cfg.estimator
        if not window or window[-1].t - window[0].t < cfg.init_window_s:
            return
        if window[-1].own_vio_status is VioStatus.LOST:
            return  # no own VIO position to fix the common frame with
        timeout = cfg.init_timeout_s
        timed_out = self._init_started is not None and now - self._init_started > timeout
        frames = self._init_frames()
        reach = connected(self.i, self._detection_links(frames))
        missing = [j for j in self.state.neighbours if j not in reach]
        if missing:
            if timed_out:
                self._fail(
                    now,
                    f"no camera detection reaches drones {missing} "
                    f"(directly or through neighbours) in {timeout:.0f} s",
                )
            return
        if now < self._init_retry_t and not timed_out:
            return
        trial = RelativeEstimator(self.i, self.cfg.n_drones, cfg)
        x0 = trial.initialize(frames)
        unknown = [j for j in self.state.neighbours if not np.isfinite(x0[j]).all()]
        if unknown:
            if timed_out:
                self._fail(now, f"initialization left drones {unknown} unknown in {timeout:.0f} s")
            else:
                self._init_retry_t = now + INIT_RETRY_S
            return
        self.estimator = trial
        vio_now = window[-1].own_vio[0]
        start0 = self._starts[0]
        x_i0 = np.zeros(3) if self.i == 0 else x0[0]
        offset = start0 - x_i0 - np.asarray(vio_now, dtype=np.float64)
        self._frame_base = offset
        self._frame_corr = np.zeros(3)
        self._t_last = None
        self.state.frame.publish(FrameOffset(now, "init", offset), now)
        self.state.estimate.publish(self.estimator.as_datum(), now)
        self.events.put_nowait(InternalEvent(Event.INIT_DONE, "relative positions initialized"))
        log.info("estimator.initialized", offset_ned=[round(float(v), 3) for v in offset])
        self._window.clear()

    def _frame_consensus(
        self, inp: EstimatorInput, dt: float, blocks: Sequence[frozenset[str]]
    ) -> None:
        """Keep the drones' common frames together as their VIO drifts apart.

        Drone i's common-frame position is ``F_i = vio_i + offset_i``; VIO drift moves it away
        from where the others have it, and the position feedback then bends the formation.
        Each neighbour j broadcasts its offset, so i can compare the frames' disagreement with
        the fused relative estimate (vision and UWB, not VIO):

            e_ij = (F_j - F_i) - x_ij = drift_j - drift_i (in common-frame terms),

        and moves its frame by a consensus step over the ``m`` neighbours it knows,

            d offset_i / dt = sum_j e_ij / ((m + 1) tau)         (tau = frame_consensus_tau_s),

        which drives every pair's e_ij to zero over any connected observation graph (a GAP
        cycle: each drone knows its target and its observer). One drone holds its frame: the
        lowest-indexed one that is heard and has a frame (see :meth:`_is_frame_anchor`).
        Without it the swarm's mean frame would integrate every asymmetry of the estimates
        (``x_ij + x_ji != 0`` by a few mm) and walk away from the world (in the simulator
        0.5 m in 3 minutes); with it the common frame follows the anchor's VIO, drift bounded
        by the VIO's own. Only neighbours a camera saw (either way) within ``CONSENSUS_VISION_S`` count:
        without vision x_ij follows VIO and e_ij measures nothing. A neighbour is skipped for
        that long after a VIO reset (its first messages may pair the new origin with the old
        offset). The step is rate-limited to ``frame_consensus_max_mps``.
        """
        cfg = self.cfg.estimator
        if cfg.frame_consensus_tau_s <= 0.0 or self._frame_base is None or dt <= 0.0:
            return
        if inp.own_vio_status is VioStatus.LOST:
            return  # no own common-frame position this frame
        now = inp.t
        for j in self._neighbours:
            if not blocks[j].isdisjoint(_VISION_BLOCKS):  # this frame's blocks of row j
                self._vision_t[j] = now
        if self._is_frame_anchor(now):
            return
        # 3-vectors as Python floats: the same IEEE operations in the same order as the array
        # expressions they replace (numpy call overhead dominates at this size)
        x = self.estimator.estimate().tolist()
        own = [
            a + b + c
            for a, b, c in zip(
                np.asarray(inp.own_vio[0], dtype=np.float64).tolist(),
                self._frame_base.tolist(),
                self._frame_corr.tolist(),
                strict=True,
            )
        ]
        total: list[float] | None = None  # sum_j e_ij, accumulated in order (as np.sum does)
        count = 0
        for j, (vio_j, _) in inp.peer_vio.items():
            snap = self.state.peers[j].latest
            offset_j = None if snap is None else snap.value.frame_offset_ned
            x_j = x[j]
            if (
                offset_j is None
                or now - self._vision_t[j] > CONSENSUS_VISION_S
                or now - self._peer_reset_t[j] <= CONSENSUS_VISION_S
                or not (math.isfinite(x_j[0]) and math.isfinite(x_j[1]) and math.isfinite(x_j[2]))
            ):
                continue
            e_ij = [  # (F_j - F_i) - x_ij
                v + c - f - r
                for v, c, f, r in zip(
                    np.asarray(vio_j, dtype=np.float64).tolist(),
                    np.asarray(offset_j, dtype=np.float64).tolist(),
                    own,
                    x_j,
                    strict=True,
                )
            ]
            total = e_ij if total is None else [a + b for a, b in zip(total, e_ij, strict=True)]
            count += 1
        if total is None:
            return
        step = np.array(total) * (dt / ((count + 1) * cfg.frame_consensus_tau_s))
        limit = cfg.frame_consensus_max_mps * dt
        norm = math.sqrt(step.dot(step))  # == np.linalg.norm(step)
        if norm > limit:
            step *= limit / norm
        self._frame_corr = self._frame_corr + step
        self.state.frame.publish(
            FrameOffset(now, "consensus", self._frame_base + self._frame_corr), now
        )

    def _is_frame_anchor(self, now: float) -> bool:
        """True when no lower-indexed drone is heard (within ``peer_timeout_s``) with a common
        frame: this drone then holds the swarm's frame. Drone 0 normally; the next one takes over
        when it falls silent, from a frame already in consensus."""
        timeout = self.cfg.safety.peer_timeout_s
        for j in range(self.i):
            snap = self.state.peers[j].latest
            if snap is None:
                continue
            rep = snap.value
            if rep.frame_offset_ned is not None and now - rep.t <= timeout:
                return False
        return True

    def _detection_links(self, frames: Sequence[EstimatorInput]) -> dict[int, set[int]]:
        """Who-saw-whom over ``frames``, both ways (own, peers' and relayed detections)."""
        links: dict[int, set[int]] = {}
        for w in frames:
            pairs = [(self.i, j) for j in w.detections]
            pairs += [(j, self.i) for j in w.peer_detections]
            pairs += list(w.relayed_detections)
            for a, b in pairs:
                links.setdefault(a, set()).add(b)
                links.setdefault(b, set()).add(a)
        return links

    def _own_vio_reset(self, now: float, vio: VioSample) -> None:
        """Own VIO jumped: keep the common-frame position continuous and re-anchor everyone.

        The jump is the new position minus where the last sample predicted it; the frame
        offset absorbs it, so the controller does not chase a position step that never happened.
        """
        jump = np.zeros(3)
        last = self._last_vio
        if last is not None:
            jump = vio.pos_ned - (last.pos_ned + last.vel_ned * (vio.t - last.t))
        if self._frame_base is not None:
            self._frame_base = self._frame_base - jump
            offset = self._frame_base + self._frame_corr
            self.state.frame.publish(FrameOffset(now, "vio_reset", offset), now)
        log.warning(
            "estimator.own_vio_reset", reset_count=vio.reset_count, jump_ned=jump.round(3).tolist()
        )
        self.estimator.reset_vio_offset(self.i)

    def _check_innovation(self, now: float, x: NDArray[np.float64]) -> None:
        """Compare each estimated distance with the filtered UWB range (see INNOVATION_GATE_M)."""
        if not self.cfg.estimator.use_uwb:
            return
        gate = max(INNOVATION_GATE_M, 5.0 * self.cfg.estimator.uwb_sigma_m)
        checked = bad = 0
        for j, topic in self.state.ranges.items():
            r = topic.fresh(now, 0.3)
            if r is None or r.filtered_m is None:
                continue
            x_j = x[j]
            a, b, c = x_j.tolist()  # == np.isfinite(x_j).all()
            if not (math.isfinite(a) and math.isfinite(b) and math.isfinite(c)):
                continue
            checked += 1
            if abs(math.sqrt(x_j.dot(x_j)) - r.filtered_m) > gate:  # |x_j| as np.linalg.norm
                bad += 1
        if checked and bad == checked:
            if self._inconsistent_since is None:
                self._inconsistent_since = now
            elif now - self._inconsistent_since >= DIVERGED_AFTER_S and not self.diverged:
                self.diverged = True
                reason = f"estimate diverged: all {checked} distances off the UWB ranges by > {gate:.2f} m"
                log.error("estimator.diverged", reason=reason)
                self.events.put_nowait(InternalEvent(Event.FAULT, reason))
        else:
            self._inconsistent_since = None
            self.diverged = False

    def _fail(self, now: float, reason: str) -> None:
        log.error("estimator.init_failed", reason=reason)
        self.events.put_nowait(InternalEvent(Event.INIT_FAILED, reason))
        self._window.clear()
        self._init_started = None
        self._init_retry_t = -math.inf

    def step(self, now: float) -> None:
        inp = self.build_input(now)
        if inp is None:
            return
        self.last_input = inp
        if self.on_input is not None:
            self.on_input(inp)
        if self.estimator.initialized:
            dt = inp.t - self._t_last if self._t_last is not None else 0.0
            self._t_last = inp.t
            x = self.estimator.update(inp)
            datum = self.estimator.as_datum()
            self.state.estimate.publish(datum, now)
            self._check_innovation(now, x)
            self._frame_consensus(inp, dt, datum.blocks_used)
            return
        phase = self.state.phase.value()
        if phase is None or phase.phase != "initializing":
            self._window.clear()
            self._init_started = None
            self._init_retry_t = -math.inf
            return
        if self._init_started is None:
            self._init_started = now
        self._window.append(inp)
        horizon = 2.0 * self.cfg.estimator.init_window_s
        while self._window and now - self._window[0].t > horizon:
            self._window.popleft()
        self._try_initialize(now)

    async def run(self, ctx: TaskContext) -> None:
        self.state.frame.publish(self.provisional_frame(ctx.clock.now()), ctx.clock.now())
        async for now in ticks(ctx.clock, 1.0 / self.cfg.estimator.rate_hz):
            ctx.beat()
            if ctx.stopping.is_set():
                return
            self.step(now)
