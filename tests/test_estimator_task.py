"""EstimatorTask: what it hands the estimator (report ages, own VIO status and time), and the
initialization window (restarts on VIO origin changes, connectivity over the solved frames)."""

from __future__ import annotations

import asyncio
from collections.abc import Callable

import numpy as np
import pytest

from swarmd.config import SwarmConfig, load_config
from swarmd.daemon.estimator_task import EstimatorTask
from swarmd.daemon.state import DetectionFrame, DroneState, PhaseDatum
from swarmd.estimation import EstimatorInput
from swarmd.flight.phases import Event
from swarmd.runtime.datums import Detection, PeerReport, RangeSample, VioSample, VioStatus

from .conftest import REPO

CFG = load_config(REPO / "configs" / "circle4.toml")
N = CFG.n_drones
DT = 0.02
Z = np.zeros(3)
# drone 0 (this one) at the origin of its frame, the others around it (NED, m)
START = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 3.0, 0.0], [3.0, 3.0, 0.0]])


def _task(cfg: SwarmConfig = CFG) -> tuple[DroneState, EstimatorTask]:
    state = DroneState(self_index=0, n_drones=N)
    return state, EstimatorTask(cfg, state, asyncio.Queue())


def _initialize_exact(task: EstimatorTask) -> None:
    """J_init on 2 s of exact static detections, every VIO at its origin."""
    task.estimator.initialize(
        [
            EstimatorInput(
                t=k * DT,
                own_vio=(Z, Z),
                peer_vio={j: (Z, Z) for j in range(1, N)},
                detections={j: START[j] for j in range(1, N)},
            )
            for k in range(100)
        ]
    )


def _events(task: EstimatorTask) -> list[Event]:
    out = []
    while not task.events.empty():
        out.append(task.events.get_nowait().event)
    return out


def test_own_vio_is_carried_to_the_frame_time() -> None:
    state, task = _task()
    state.vio.publish(
        VioSample(1.0, "vio", np.array([1.0, 2.0, 0.0]), np.array([2.0, -1.0, 0.5])), 1.0
    )
    inp = task.build_input(1.05)
    assert inp is not None
    np.testing.assert_allclose(np.asarray(inp.own_vio[0]), [1.1, 1.95, 0.025], atol=1e-12)
    assert inp.own_vio_status is VioStatus.OK


def test_peer_vio_carries_its_report_time() -> None:
    state, task = _task()
    state.vio.publish(VioSample(2.0, "vio", Z, Z), 2.0)
    state.peers[1].publish(PeerReport(1.2, "radio", 1, 1, Z, np.array([1.0, 0.0, 0.0]), 0.0), 1.2)
    inp = task.build_input(2.0)
    assert inp is not None
    np.testing.assert_allclose(np.asarray(inp.peer_vio[1][0]), [0.8, 0.0, 0.0], atol=1e-12)
    assert inp.peer_vio_times == {1: 1.2}


def test_silent_peers_extrapolated_vio_neither_outweighs_detections_nor_keeps_it_fresh() -> None:
    """Drones 1 and 3 fall silent at t = 3 (the task extrapolates their last report for up to
    peer_timeout_s = 2 s). Drone 1 brakes from 1 m/s to a stop (2 m/s^2) and is still seen by
    the camera; drone 3 is static and seen by nothing. The old estimator took the extrapolation
    as 5 cm VIO: drone 1 off by 1.7 m at t = 5, drone 3 never stale."""
    state, task = _task()
    _initialize_exact(task)
    pos, vel = START.copy(), np.zeros((N, 3))
    errors, stale3 = {}, {}
    for k in range(1, 200):
        t = 2.0 + k * DT
        vel[1, 0] = 1.0 if t <= 3.0 else max(0.0, 1.0 - 2.0 * (t - 3.0))
        pos[1] = pos[1] + vel[1] * DT
        state.vio.publish(VioSample(t, "vio", Z, Z), t)
        for j in range(1, N):
            if t <= 3.0 or j == 2:
                rep = PeerReport(t, "radio", j, k, pos[j] - START[j], vel[j].copy(), 0.0)
                state.peers[j].publish(rep, t)
        det = Detection(t, "cam", 1, pos[1] - pos[0], 0.02 * float(np.linalg.norm(pos[1])))
        state.detections.publish(DetectionFrame(t, "cam", {1: det}), t)
        task.step(t)
        errors[round(t, 2)] = float(np.linalg.norm(task.estimator.estimate()[1] - pos[1]))
        stale3[round(t, 2)] = task.estimator.quality(3).stale
    assert max(v for t, v in errors.items() if t >= 3.5) < 0.02  # old: 0.24 at 3.5, 1.7 at 5
    assert max(errors.values()) < 0.06  # the first 0.2 s of braking (old: 0.04, then growing)
    assert not stale3[3.9] and stale3[4.1]  # last report at 3.0 + stale_after_s 1 s
    assert task.estimator.quality(3).age_s == pytest.approx(5.98 - 3.0, abs=1e-9)
    assert not task.estimator.quality(2).stale  # still reporting


def test_lost_own_vio_is_not_fused_and_the_offsets_reanchor_when_it_is_back() -> None:
    """Own VIO LOST from t = 2.4 (T265 confidence 0, position wandering 1.5 m off), back at
    t = 3.2 one metre from where it was (same reset count): UWB and the prior carry the
    estimate through the loss, VIO is re-anchored on recovery. Old: 1.3 m error."""
    state, task = _task()
    _initialize_exact(task)
    for k in range(1, 100):
        t = 2.0 + k * DT
        lost = 2.4 < t <= 3.2
        pos = np.array([1.5, 0.0, 0.0]) if lost else (Z if t <= 2.4 else np.array([1.0, 0, 0]))
        status = VioStatus.LOST if lost else VioStatus.OK
        state.vio.publish(
            VioSample(t, "t265", pos, Z, confidence=0.0 if lost else 1.0, status=status), t
        )
        for j in range(1, N):
            state.peers[j].publish(PeerReport(t, "radio", j, k, Z, Z, 0.0), t)
            d = float(np.linalg.norm(START[j]))
            state.ranges[j].publish(RangeSample(t, "uwb", j, d, None), t)
        task.step(t)
        x = task.estimator.estimate()
        assert np.abs(x[1:] - START[1:]).max() < 0.01, t
        if lost:
            assert task.last_input is not None
            assert task.last_input.own_vio_status is VioStatus.LOST
            assert np.isnan(np.asarray(task.last_input.own_vio[0])).all()
            assert "vio" not in task.estimator.quality(1).blocks_used
    for j in range(1, N):  # re-anchored on the new VIO position, then fused again
        q = task.estimator.quality(j)
        assert q.vio_anchored and "vio" in q.blocks_used
        np.testing.assert_allclose(task.estimator._vio_offset[j], START[j] + [1.0, 0, 0], atol=1e-9)


def test_degraded_own_vio_is_handed_on_with_its_status() -> None:
    state, task = _task()
    pos = np.array([0.5, 0.0, 0.0])
    state.vio.publish(
        VioSample(1.0, "t265", pos, Z, confidence=0.2, status=VioStatus.DEGRADED), 1.0
    )
    inp = task.build_input(1.0)
    assert inp is not None and inp.own_vio_status is VioStatus.DEGRADED
    np.testing.assert_array_equal(np.asarray(inp.own_vio[0]), pos)


Own = Callable[[float], VioSample]
Peer = Callable[[float, int], tuple[np.ndarray, bool, int]]


def _run_init(
    task: EstimatorTask,
    state: DroneState,
    until: float,
    *,
    own: Own | None = None,
    peer: Peer | None = None,
    detected: Callable[[float, int], bool] | None = None,
) -> float | None:
    """Feed a static scene in phase ``initializing`` from t = 0 until INIT_DONE (returns its
    time) or ``until``: ``own(t)`` the own VIO sample, ``peer(t, j) -> (pos, vio_ok,
    reset_count)`` j's report, ``detected(t, j)`` whether the camera sees j (exact), ranges."""
    state.phase.publish(PhaseDatum(0.0, "test", "initializing", "test"), 0.0)
    k = 0
    while (t := k * DT) <= until:
        k += 1
        state.vio.publish(own(t) if own is not None else VioSample(t, "vio", Z, Z), t)
        dets = {}
        for j in range(1, N):
            p_j, ok, r_j = peer(t, j) if peer is not None else (Z, True, 0)
            rep = PeerReport(t, "radio", j, k, p_j, Z, 0.0, vio_ok=ok, vio_reset_count=r_j)
            state.peers[j].publish(rep, t)
            d_j = float(np.linalg.norm(START[j]))
            state.ranges[j].publish(RangeSample(t, "uwb", j, d_j, None), t)
            if detected is None or detected(t, j):
                dets[j] = Detection(t, "cam", j, START[j].copy(), 0.05)
        state.detections.publish(DetectionFrame(t, "cam", dets), t)
        task.step(t)
        events = _events(task)
        assert Event.INIT_FAILED not in events, t
        if Event.INIT_DONE in events:
            return t
    return None


SHIFT = np.array([1.0, 0.0, 0.0])


@pytest.mark.parametrize("change", ["peer_reset", "peer_vio_ok_back", "own_reset", "own_lost_back"])
def test_vio_origin_change_during_the_init_window_restarts_it(change: str) -> None:
    """At t = 1.0 (half-way through the 2 s window) a VIO origin moves by 1 m: the window
    restarts, so initialization comes 2 s after the change and the VIO offsets are those of the
    new origin. Old: initialized at t = 2.0 with offsets averaged over both origins (0.5 m).
    ``*_back``: the VIO was unusable (peer vio_ok False, own LOST) from 0.6 s to 1.0 s."""
    state, task = _task()
    own_after = {"own_reset": SHIFT, "own_lost_back": -SHIFT}.get(change, Z)

    def own(t: float) -> VioSample:
        if change == "own_reset" and t >= 1.0:
            return VioSample(t, "vio", SHIFT, Z, reset_count=1)
        if change == "own_lost_back" and 0.6 <= t < 1.0:
            return VioSample(t, "vio", 5.0 * SHIFT, Z, confidence=0.0, status=VioStatus.LOST)
        return VioSample(t, "vio", own_after if t >= 1.0 else Z, Z)

    def peer(t: float, j: int) -> tuple[np.ndarray, bool, int]:
        if j != 1 or change.startswith("own"):
            return Z, True, 0
        if change == "peer_reset":
            return (SHIFT, True, 1) if t >= 1.0 else (Z, True, 0)
        return (SHIFT, True, 0) if t >= 1.0 else (Z, t < 0.6, 0)

    t_done = _run_init(task, state, 5.0, own=own, peer=peer)
    assert t_done is not None and 3.0 - 1e-9 <= t_done <= 3.0 + 2 * DT
    est = task.estimator
    np.testing.assert_allclose(est.estimate(), START, atol=1e-9)
    for j in range(1, N):
        peer_after = SHIFT if (j == 1 and change.startswith("peer")) else Z
        # c_j = x_0j - (vio_j - vio_0) on the new origins only
        np.testing.assert_allclose(
            est._vio_offset[j], START[j] - (peer_after - own_after), atol=1e-9
        )


def test_init_waits_for_a_neighbour_seen_only_before_the_solved_window() -> None:
    """Drone 3 is seen only in the first 0.4 s, drones 1 and 2 only from t = 2.5: the 4 s
    buffer links everyone, but the solved 2 s window no longer holds drone 3. The task keeps
    collecting (old: INIT_FAILED at once) and initializes once drone 3 is seen again at 5 s."""
    state, task = _task()

    def detected(t: float, j: int) -> bool:
        return t < 0.4 or t >= 5.0 if j == 3 else t >= 2.5

    t_done = _run_init(task, state, 8.0, detected=detected)
    assert t_done == pytest.approx(5.0)
    np.testing.assert_allclose(task.estimator.estimate(), START, atol=1e-9)


def test_init_retries_a_neighbour_left_unknown_then_fails_at_the_timeout() -> None:
    """Drone 3's detections are all rejected by the estimator (farther than max_detection_m),
    so the links pass but J_init leaves it unknown: no INIT_FAILED before init_timeout_s (here
    3 s), then one; the task's estimator is never left initialized with an unknown row."""
    cfg = CFG.model_copy(
        update={"estimator": CFG.estimator.model_copy(update={"init_timeout_s": 3.0})}
    )
    state, task = _task(cfg)
    state.phase.publish(PhaseDatum(0.0, "test", "initializing", "test"), 0.0)
    far = np.array([9.0, 0.0, 0.0])
    failed_at = []
    for k in range(250):
        t = k * DT
        state.vio.publish(VioSample(t, "vio", Z, Z), t)
        dets = {j: Detection(t, "cam", j, START[j].copy(), 0.05) for j in (1, 2)}
        dets[3] = Detection(t, "cam", 3, far, 0.05)
        state.detections.publish(DetectionFrame(t, "cam", dets), t)
        task.step(t)
        if Event.INIT_FAILED in _events(task):
            failed_at.append(t)
        assert not task.estimator.initialized
    assert failed_at and failed_at[0] == pytest.approx(3.0 + DT, abs=DT + 1e-9)
