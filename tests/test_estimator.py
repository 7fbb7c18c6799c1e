"""RelativeEstimator: API, frames, missing data, bad input, VIO anchoring, determinism."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace as _replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError
from structlog.testing import capture_logs

from swarmd.estimation import (
    EstimatorConfig,
    EstimatorInput,
    NotInitializedError,
    RelativeEstimator,
)
from swarmd.runtime.datums import RelativeEstimate, VioStatus

DT = 0.02
ZERO = np.zeros(3)

# drone 0 at the origin, 1 North-East and 0.5 m *below* (NED z down), 2 West and above
START_NED = np.array([[0.0, 0.0, 0.0], [2.0, 1.0, 0.5], [-1.5, 0.0, -0.3]])


def static_frame(
    t: float,
    i: int = 0,
    pos: np.ndarray = START_NED,
    vio_pos: np.ndarray | None = None,
    vel: np.ndarray | None = None,
    det: tuple[int, ...] = (0, 1, 2),
    peer: tuple[int, ...] = (0, 1, 2),
    rng: tuple[int, ...] = (0, 1, 2),
) -> EstimatorInput:
    """Exact measurements of the scene ``pos`` (common NED) as drone i receives them."""
    n = len(pos)
    vio = pos - START_NED if vio_pos is None else vio_pos  # VIO frames start at each drone
    vel = np.zeros((n, 3)) if vel is None else vel
    return EstimatorInput(
        t=t,
        own_vio=(vio[i], vel[i]),
        peer_vio={j: (vio[j], vel[j]) for j in range(n) if j != i},
        detections={j: pos[j] - pos[i] for j in det if j != i},
        peer_detections={j: pos[i] - pos[j] for j in peer if j != i},
        ranges={j: float(np.linalg.norm(pos[j] - pos[i])) for j in rng if j != i},
    )


def initialized(i: int = 0, **kw: object) -> RelativeEstimator:
    est = RelativeEstimator(self_index=i, n_drones=3, config=EstimatorConfig(**kw))  # type: ignore[arg-type]
    est.initialize([static_frame(k * DT, i) for k in range(100)])
    return est


def test_public_api_shapes_and_frames() -> None:
    est = RelativeEstimator(self_index=0, n_drones=3)
    x0 = est.initialize([static_frame(k * DT) for k in range(100)])
    assert x0.shape == (3, 3)
    np.testing.assert_array_equal(x0[0], ZERO)
    np.testing.assert_allclose(x0, START_NED, atol=1e-9)  # x_0j = pos_j - pos_0, NED
    x = est.update(static_frame(100 * DT))
    np.testing.assert_allclose(x, START_NED, atol=1e-9)


def test_estimate_is_expressed_in_the_estimating_drones_frame() -> None:
    est = initialized(i=1)
    x = est.estimate()
    np.testing.assert_array_equal(x[1], ZERO)
    np.testing.assert_allclose(x[0], START_NED[0] - START_NED[1], atol=1e-9)
    np.testing.assert_allclose(x[2], START_NED[2] - START_NED[1], atol=1e-9)
    assert x[0, 2] == pytest.approx(-0.5)  # drone 0 is 0.5 m *above* drone 1: negative z (NED)


def test_peer_detection_alone_initializes_with_the_right_sign() -> None:
    est = RelativeEstimator(self_index=0, n_drones=3)
    x0 = est.initialize([static_frame(k * DT, det=(), rng=()) for k in range(20)])
    np.testing.assert_allclose(x0, START_NED, atol=1e-9)


def test_initialization_warns_when_a_drone_moved_during_the_window() -> None:
    frames = []
    for k in range(100):
        pos = START_NED.copy()
        pos[1, 0] += 1.0 * k / 100  # drone 1 drifts a metre North
        frames.append(static_frame(k * DT, pos=pos))
    with capture_logs() as logs:
        RelativeEstimator(self_index=0, n_drones=3).initialize(frames)
    warned = [e["peer"] for e in logs if e["event"] == "estimator_init_inconsistent"]
    assert warned == [1]


def test_initialization_uses_only_the_configured_window() -> None:
    frames = [static_frame(k * DT, pos=START_NED + np.array([3.0, 0.0, 0.0])) for k in range(50)]
    frames += [static_frame(1.0 + k * DT) for k in range(100)]  # the last 2 s: the real scene
    x0 = RelativeEstimator(self_index=0, n_drones=3).initialize(frames)
    np.testing.assert_allclose(x0, START_NED, atol=1e-9)


def test_update_before_initialize_is_a_clear_error() -> None:
    est = RelativeEstimator(self_index=0, n_drones=3)
    with pytest.raises(NotInitializedError):
        est.update(static_frame(0.0))
    with pytest.raises(NotInitializedError):
        est.as_datum()


def test_constructor_and_initialize_validate() -> None:
    with pytest.raises(ValueError, match="outside"):
        RelativeEstimator(self_index=3, n_drones=3)
    with pytest.raises(ValueError, match="no usable frame"):
        RelativeEstimator(self_index=0, n_drones=3).initialize([])
    with pytest.raises(ValidationError):
        EstimatorConfig(min_detection_m=9.0, max_detection_m=8.0)


def test_vio_motion_moves_the_estimate_in_ned() -> None:
    """Only VIO after init: j flies 1 m North, i flies 1 m East -> x_ij changes by (+1, -1, 0)."""
    est = initialized()
    steps = 100
    vel = np.zeros((3, 3))
    vel[1] = [1.0 / (steps * DT), 0.0, 0.0]
    vel[0] = [0.0, 1.0 / (steps * DT), 0.0]
    for k in range(1, steps + 1):
        pos = START_NED + vel * k * DT
        x = est.update(static_frame(2.0 + k * DT, pos=pos, vel=vel, det=(), peer=(), rng=()))
    np.testing.assert_allclose(x[1], START_NED[1] + [1.0, -1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(x[2], START_NED[2] + [0.0, -1.0, 0.0], atol=1e-6)
    assert est.quality(1).blocks_used == frozenset({"vio", "prior"})


BLOCK_KINDS = ("detection", "peer_detection", "range", "vio")


@pytest.mark.parametrize(
    "present",
    [c for r in range(5) for c in itertools.combinations(BLOCK_KINDS, r)],
    ids=lambda c: "+".join(c) or "nothing",
)
def test_every_missing_data_combination(present: tuple[str, ...]) -> None:
    """A moving scene with exact data: every subset of blocks keeps the estimate on the truth."""
    est = initialized(stale_after_s=0.5)
    vel = np.array([[0.3, 0.0, 0.0], [0.0, -0.4, 0.1], [0.2, 0.2, 0.0]])
    x = est.estimate()
    for k in range(1, 41):
        pos = START_NED + vel * k * DT
        frame = static_frame(
            2.0 + k * DT,
            pos=pos,
            vel=vel,
            det=(1, 2) if "detection" in present else (),
            peer=(1, 2) if "peer_detection" in present else (),
            rng=(1, 2) if "range" in present else (),
        )
        if "vio" not in present:
            frame = EstimatorInput(
                t=frame.t,
                own_vio=(ZERO + math.nan, frame.own_vio[1]),  # own position lost, velocity kept
                peer_vio=frame.peer_vio,
                detections=frame.detections,
                peer_detections=frame.peer_detections,
                ranges=frame.ranges,
            )
        x = est.update(frame)
    truth = START_NED + vel * 40 * DT - (START_NED[0] + vel[0] * 40 * DT)
    assert x.shape == (3, 3)
    np.testing.assert_array_equal(x[0], ZERO)
    # without VIO position and velocity the prior holds; here velocities still arrive
    np.testing.assert_allclose(x[1:], truth[1:], atol=1e-3)
    q = est.quality(1)
    assert q.blocks_used == set(present) | {"prior"}  # the range filter was primed at init
    assert np.isfinite(q.cov_ned).all()
    assert q.sigma_m > 0.0
    # last measurement: this frame, or the end of the init window (1.98 s) when nothing came
    assert q.age_s == pytest.approx(0.0 if present else 2.0 + 40 * DT - 1.98)
    assert q.stale == (not present)  # 0.82 s of prior only > the 0.5 s timeout


def test_nothing_at_all_predicts_then_flags_stale() -> None:
    est = initialized(stale_after_s=0.3)
    x = est.estimate()
    stale_seen = []
    for k in range(1, 31):
        inp = EstimatorInput(t=2.0 + k * DT, own_vio=(ZERO + math.nan, ZERO + math.nan))
        x = est.update(inp)
        stale_seen.append(est.quality(1).stale)
    np.testing.assert_allclose(x, START_NED, atol=1e-9)  # holding: no velocity known
    # last measurement at 1.98 s (end of the window): stale once 0.3 s old, at k = 14 (+-1 ulp)
    assert not any(stale_seen[:12]) and all(stale_seen[14:])
    assert est.quality(1).blocks_used == frozenset({"prior"})
    datum = est.as_datum("est0")
    assert isinstance(datum, RelativeEstimate)
    assert datum.stale == (False, True, True)
    assert datum.rel_pos_ned.shape == (3, 3)


BAD_ITEMS = [
    ("detection_nonfinite", {"detections": {1: np.array([np.nan, 0.0, 0.0])}}),
    ("detection_out_of_range", {"detections": {1: np.array([9.0, 0.0, 0.0])}}),
    ("detection_out_of_range", {"detections": {1: np.array([0.01, 0.0, 0.0])}}),
    ("detection_malformed", {"detections": {1: np.array([1.0, 2.0])}}),
    ("detection_malformed", {"detections": {1: "north"}}),
    ("detection_unknown_peer", {"detections": {7: np.array([1.0, 0.0, 0.0])}}),
    ("detection_self", {"detections": {0: np.array([1.0, 0.0, 0.0])}}),
    ("detection_sigma_invalid", {"detection_sigmas": {1: -0.1}, "detections": {1: START_NED[1]}}),
    ("peer_detection_nonfinite", {"peer_detections": {2: np.array([np.inf, 0.0, 0.0])}}),
    ("range_nonfinite", {"ranges": {1: math.nan}}),
    ("range_out_of_range", {"ranges": {1: -1.0}}),
    ("range_out_of_range", {"ranges": {1: 31.0}}),
    ("range_malformed", {"ranges": {1: "2.2"}}),
    ("peer_vio_pos_nonfinite", {"peer_vio": {1: (np.array([math.nan, 0, 0]), ZERO)}}),
    ("peer_vio_vel_absurd", {"peer_vio": {1: (ZERO, np.array([50.0, 0, 0]))}}),
    ("peer_vio_pos_absurd", {"peer_vio": {1: (np.array([1e5, 0, 0]), ZERO)}}),
    ("peer_vio_malformed", {"peer_vio": {1: ZERO}}),
    ("own_vio_vel_nonfinite", {"own_vio": (ZERO, np.array([0.0, math.inf, 0.0]))}),
    (
        "detection_time_out_of_window",
        {"detections": {1: START_NED[1]}, "detection_times": {1: 1.0}},  # 1 s old
    ),
    (
        "detection_time_out_of_window",
        {"detections": {1: START_NED[1]}, "detection_times": {1: 2.5}},  # from the future
    ),
    (
        "peer_detection_time_invalid",
        {"peer_detections": {2: -START_NED[2]}, "peer_detection_times": {2: math.nan}},
    ),
]


@pytest.mark.parametrize(
    ("kind", "bad"), BAD_ITEMS, ids=[f"{k}-{n}" for n, (k, _) in enumerate(BAD_ITEMS)]
)
def test_bad_items_are_rejected_counted_logged_and_never_propagated(
    kind: str, bad: dict[str, object]
) -> None:
    good = initialized()
    victim = initialized()
    base = static_frame(2.0, det=(2,), peer=(1,), rng=(2,))
    fields = {
        "t": base.t,
        "own_vio": base.own_vio,
        "peer_vio": dict(base.peer_vio),
        "detections": dict(base.detections),
        "peer_detections": dict(base.peer_detections),
        "ranges": dict(base.ranges),
    }
    expected = good.update(EstimatorInput(**fields))  # type: ignore[arg-type]
    for key, value in bad.items():
        if isinstance(value, dict) and isinstance(fields.get(key), dict):
            merged = dict(fields[key])  # type: ignore[call-overload]
            merged.update(value)
            fields[key] = merged
        else:
            fields[key] = value
    with capture_logs() as logs:
        got = victim.update(EstimatorInput(**fields))  # type: ignore[arg-type]
    assert victim.rejections.get(kind) == 1
    assert any(e["event"] == "estimator_input_rejected" and e["kind"] == kind for e in logs)
    assert np.isfinite(got).all()
    if kind.startswith(("peer_vio", "own_vio")):
        np.testing.assert_allclose(got, expected, atol=1e-3)  # VIO block dropped, data exact
    else:
        np.testing.assert_array_equal(got, expected)


def test_frame_with_bad_time_is_rejected_whole() -> None:
    est = initialized()
    before = est.estimate()
    shifted = START_NED + np.array([1.0, 0.0, 0.0])
    for t in (math.nan, 1.0):  # non-finite, and earlier than the last frame (2 s)
        x = est.update(static_frame(t, pos=shifted))
        np.testing.assert_array_equal(x, before)
    assert est.rejections["frame_time_nonfinite"] == 1
    assert est.rejections["frame_time_backwards"] == 1


def test_rejection_logging_is_rate_limited() -> None:
    est = initialized()
    with capture_logs() as logs:
        for k in range(1, 10):
            est.update(EstimatorInput(t=2.0 + k * DT, own_vio=(ZERO, ZERO), ranges={1: -1.0}))
    counts = [e["count"] for e in logs if e["event"] == "estimator_input_rejected"]
    assert counts == [1, 2, 4, 8]
    assert est.rejections["range_out_of_range"] == 9


def test_neighbour_unseen_at_init_is_initialized_by_its_first_detection() -> None:
    est = RelativeEstimator(self_index=0, n_drones=3)
    window = [static_frame(k * DT, det=(1,), peer=(1,)) for k in range(100)]
    x0 = est.initialize(window)
    assert np.isnan(x0[2]).all()
    assert est.quality(2).stale
    x = est.update(static_frame(2.0, det=(1,), peer=(1,)))  # range and VIO of 2 only
    assert np.isnan(x[2]).all()
    x = est.update(static_frame(2.02, det=(1, 2), peer=(1,)))
    np.testing.assert_allclose(x[2], START_NED[2], atol=1e-9)
    assert not est.quality(2).vio_anchored
    est.update(static_frame(2.04, det=(1,), peer=(1,)))
    assert est.quality(2).vio_anchored
    vel = np.zeros((3, 3))
    vel[2] = [0.0, 0.5, 0.0]
    for k in range(1, 51):
        pos = START_NED + vel * k * DT
        x = est.update(static_frame(2.04 + k * DT, pos=pos, vel=vel, det=(1,), peer=(1,), rng=()))
    # 1e-3: the velocity steps from 0 to 0.5 m/s at k = 1, which the trapezoid prior halves once
    np.testing.assert_allclose(x[2], START_NED[2] + [0.0, 0.5, 0.0], atol=1e-3)


@pytest.mark.parametrize("reanchor", [True, False])
def test_vio_jump_is_absorbed_after_reset_vio_offset(reanchor: bool) -> None:
    est = initialized()
    jumped = START_NED - START_NED  # VIO positions at rest
    jumped = jumped.copy()
    jumped[1] += [5.0, -3.0, 0.0]  # drone 1's VIO re-initialised somewhere else
    if reanchor:
        est.reset_vio_offset(1)
    x = est.estimate()
    for k in range(1, 51):
        x = est.update(static_frame(2.0 + k * DT, vio_pos=jumped, det=(), peer=(), rng=(1, 2)))
    err = float(np.linalg.norm(x[1] - START_NED[1]))
    if reanchor:
        assert err < 1e-6
        assert est.quality(1).vio_anchored
    else:
        assert err > 1.0  # the stale offset drags the estimate: the reset is what saves it


def test_own_vio_reset_reanchors_every_neighbour() -> None:
    est = initialized()
    vio = np.zeros((3, 3))
    vio[0] = [10.0, 10.0, -1.0]
    est.reset_vio_offset(0)
    assert not est.quality(1).vio_anchored and not est.quality(2).vio_anchored
    for k in range(1, 31):
        x = est.update(static_frame(2.0 + k * DT, vio_pos=vio, det=(), peer=(), rng=()))
    np.testing.assert_allclose(x, START_NED, atol=1e-9)
    assert est.quality(1).vio_anchored and est.quality(2).vio_anchored
    with pytest.raises(ValueError, match="outside"):
        est.reset_vio_offset(5)


def test_ablation_switches_drop_their_blocks() -> None:
    no_vision = initialized(use_vision=False)
    no_uwb = initialized(use_uwb=False)
    for k in range(1, 30):
        no_vision.update(static_frame(2.0 + k * DT))
        no_uwb.update(static_frame(2.0 + k * DT))
    assert no_vision.quality(1).blocks_used == frozenset({"range", "vio", "prior"})
    assert no_uwb.quality(1).blocks_used == frozenset(
        {"detection", "peer_detection", "vio", "prior"}
    )


def test_detection_outlier_is_down_weighted_by_huber() -> None:
    est = initialized()
    wrong = START_NED.copy()
    wrong[1] += [1.0, 0.0, 0.0]  # one detection a metre off; peer detection, range, VIO agree
    frame = static_frame(2.02)
    frame = EstimatorInput(
        t=frame.t,
        own_vio=frame.own_vio,
        peer_vio=frame.peer_vio,
        detections={1: wrong[1], 2: frame.detections[2]},
        peer_detections=frame.peer_detections,
        ranges=frame.ranges,
    )
    x = est.update(frame)
    assert float(np.linalg.norm(x[1] - START_NED[1])) < 0.01


def test_per_item_detection_sigma_changes_the_weight() -> None:
    def shifted(sigma: float | None) -> float:
        est = initialized()
        off = START_NED[1] + [0.1, 0.0, 0.0]
        inp = static_frame(2.02, det=(), peer=(), rng=())
        inp = EstimatorInput(
            t=inp.t,
            own_vio=inp.own_vio,
            peer_vio=inp.peer_vio,
            detections={1: off},
            detection_sigmas={} if sigma is None else {1: sigma},
        )
        return float(est.update(inp)[1, 0] - START_NED[1, 0])

    assert 0.0 < shifted(1.0) < shifted(None) < shifted(0.005) <= 0.1


@pytest.mark.parametrize("stamped", [True, False])
def test_late_detections_are_moved_to_the_frame_time(stamped: bool) -> None:
    """Detections 0.1 s old (capture + radio latency) of a scene closing at 1 m/s."""
    est = initialized()
    vel = np.zeros((3, 3))
    vel[1] = [-1.0, 0.0, 0.0]
    age = 0.1
    x = est.estimate()
    for k in range(1, 51):
        t = 2.0 + k * DT
        frame = static_frame(t, pos=START_NED + vel * k * DT, vel=vel, rng=())
        captured = START_NED + vel * (k * DT - age)
        x = est.update(
            EstimatorInput(
                t=t,
                own_vio=(ZERO + math.nan, ZERO),  # no VIO position: vision and prior only
                peer_vio={j: (ZERO + math.nan, vel[j]) for j in (1, 2)},
                detections={j: captured[j] for j in (1, 2)},
                peer_detections={j: -captured[j] for j in (1, 2)},
                detection_times=dict.fromkeys((1, 2), t - age) if stamped else {},
                peer_detection_times=dict.fromkeys((1, 2), t - age) if stamped else {},
            )
        )
        assert frame.t == t
    truth = START_NED[1] + vel[1] * 50 * DT
    err = float(np.linalg.norm(x[1] - truth))
    if stamped:
        assert err < 1e-6
    else:
        assert err > 0.05  # ~ v * age = 0.1 m behind


def test_deterministic() -> None:
    from swarmd.estimation.synthetic import CircleScenario, circle_flight

    flight = circle_flight(CircleScenario(flight_s=2.0, seed=7))
    runs = []
    for _ in range(2):
        est = RelativeEstimator(self_index=2, n_drones=4)
        out = [est.initialize(flight.inputs[2][: flight.n_static])]
        out += [est.update(inp) for inp in flight.inputs[2][flight.n_static :]]
        runs.append(np.array(out))
    assert np.array_equal(runs[0], runs[1], equal_nan=True)


@settings(max_examples=25, deadline=None)
@given(
    st.lists(
        st.lists(st.floats(-4.0, 4.0), min_size=3, max_size=3).filter(
            lambda v: 0.3 < float(np.linalg.norm(v)) < 3.5
        ),
        min_size=1,
        max_size=5,
    ),
    st.integers(0, 5),
)
def test_initialization_recovers_any_static_geometry(
    rel: list[list[float]], self_index: int
) -> None:
    pos = np.vstack([np.zeros(3), np.array(rel)])
    n = len(pos)
    i = self_index % n
    pos_rel = pos - pos[i]
    if any(np.linalg.norm(pos_rel[j]) < 0.3 for j in range(n) if j != i):
        return
    window = [
        EstimatorInput(
            t=k * DT,
            own_vio=(ZERO, ZERO),
            peer_vio={j: (ZERO, ZERO) for j in range(n) if j != i},
            detections={j: pos_rel[j] for j in range(n) if j != i and k % 2 == 0},
            peer_detections={j: -pos_rel[j] for j in range(n) if j != i and k % 3 == 0},
            ranges={j: float(np.linalg.norm(pos_rel[j])) for j in range(n) if j != i},
        )
        for k in range(12)
    ]
    x0 = RelativeEstimator(self_index=i, n_drones=n).initialize(window)
    np.testing.assert_allclose(x0, pos_rel, atol=1e-7)


# -- VIO report age, own VIO status --------------------------------------------------------------


def _one_vio_frame(
    age_s: float, shift: float, status: VioStatus = VioStatus.OK
) -> tuple[RelativeEstimator, np.ndarray]:
    """Static scene after init, one frame 20 ms later with only VIO + prior: drone 1's VIO
    position ``shift`` m North of the truth, its report ``age_s`` old. Returns (est, x)."""
    est = initialized()
    vio = np.zeros((3, 3))
    vio[1, 0] = shift
    frame = static_frame(2.0, vio_pos=vio, det=(), peer=(), rng=())
    frame = _replace(frame, peer_vio_times={1: 2.0 - age_s}, own_vio_status=status)
    return est, est.update(frame)


def _vio_prior_mean(shift: float, sigma_vio: float) -> float:
    """The minimiser of the two linear blocks: the prior at 0 (sigma 0.6 m/s * 20 ms, nothing
    moves) and the VIO target at ``shift``: ``shift w_vio / (w_vio + w_prior)``."""
    w_vio, w_prior = 1.0 / sigma_vio**2, 1.0 / (0.6 * DT) ** 2
    return shift * w_vio / (w_vio + w_prior)


@pytest.mark.parametrize("age_s", [0.0, 0.1, 0.2])
def test_extrapolated_peer_vio_sigma_grows_with_the_report_age(age_s: float) -> None:
    """sigma_vio = hypot(0.05, 0.5 a_max age^2), a_max = 4 m/s^2: 0.05, 0.0539, 0.0943 m."""
    shift = 0.5
    est, x = _one_vio_frame(age_s, shift)
    sigma = math.hypot(0.05, 0.5 * 4.0 * age_s**2)
    expected = START_NED[1, 0] + _vio_prior_mean(shift, sigma)
    assert x[1, 0] == pytest.approx(expected, abs=1e-9)
    assert est.quality(1).blocks_used == frozenset({"vio", "prior"})
    np.testing.assert_allclose(x[2], START_NED[2], atol=1e-12)  # drone 2's report is fresh
    if age_s == 0.2:  # the old code weighted every report as fresh (sigma 0.05): 3.4x the pull
        assert x[1, 0] - START_NED[1, 0] < 0.3 * _vio_prior_mean(shift, 0.05)


def test_degraded_own_vio_scales_the_vio_sigma() -> None:
    """Own VIO DEGRADED: sigma_vio = vio_degraded_sigma_scale (3) * 0.05 m."""
    shift = 0.5
    est, x = _one_vio_frame(0.0, shift, VioStatus.DEGRADED)
    assert x[1, 0] == pytest.approx(START_NED[1, 0] + _vio_prior_mean(shift, 0.15), abs=1e-9)
    ok = _one_vio_frame(0.0, shift)[1]
    assert ok[1, 0] - START_NED[1, 0] > 5.0 * (x[1, 0] - START_NED[1, 0])
    assert est.quality(1).blocks_used == frozenset({"vio", "prior"})


def test_lost_own_vio_is_not_fused() -> None:
    """A LOST own sample (finite, 1.5 m off) gives no VIO block and no own velocity: every row
    holds on the prior, and nothing is counted as a rejection (the value was never offered)."""
    est = initialized()
    vio = np.zeros((3, 3))
    vio[0] = [1.5, 0.0, 0.0]
    vel = np.zeros((3, 3))
    vel[0] = [2.0, 0.0, 0.0]  # would move the prior too
    for k in range(1, 21):
        frame = static_frame(2.0 + k * DT, vio_pos=vio, vel=vel, det=(), peer=(), rng=())
        x = est.update(_replace(frame, own_vio_status=VioStatus.LOST))
    np.testing.assert_allclose(x, START_NED, atol=1e-12)
    assert est.quality(1).blocks_used == frozenset({"prior"})
    assert est.rejections == {}
    # the same samples with status OK drag both rows by the own 1.5 m
    ok = initialized()
    for k in range(1, 21):
        x = ok.update(static_frame(2.0 + k * DT, vio_pos=vio, vel=vel, det=(), peer=(), rng=()))
    assert abs(x[1, 0] - START_NED[1, 0]) > 1.0


def test_vio_counts_as_a_measurement_at_its_report_time() -> None:
    """Drone 1 last reported at t = 2.0 and is carried on by extrapolation (only VIO): its row
    goes stale 1 s after the report, not 1 s after the last frame that carried it."""
    est = initialized()
    ages, stale = [], []
    for k in range(1, 61):
        frame = static_frame(2.0 + k * DT, det=(), peer=(), rng=())
        est.update(_replace(frame, peer_vio_times={1: 2.0}))
        ages.append(est.quality(1).age_s)
        stale.append(est.quality(1).stale)
    assert ages[0] == pytest.approx(DT, abs=1e-12)  # report at 2.0, frame at 2.02
    assert ages[-1] == pytest.approx(60 * DT, abs=1e-9)
    assert not any(stale[:49]) and all(stale[51:])  # stale past 2.0 + 1 s (k = 50 +- 1 ulp)
    assert est.quality(1).blocks_used == frozenset({"vio", "prior"})  # still used, widened
    assert not est.quality(2).stale and est.quality(2).age_s == 0.0  # fresh reports
    assert est.stale() == (False, True, False)


def test_peer_velocity_hold_runs_from_the_report_time() -> None:
    """j's 1 m/s North report at t = 2.0, carried in every frame: the prior uses it while the
    report is at most peer_velocity_hold_s (0.25 s) old, then holds: x moves 0.02 (the first
    dt is 40 ms from the window's end at 1.98 s, trapezoid from the init velocity 0) + 11 * 0.02
    = 0.24 m, not the 0.60 m of a velocity used for as long as the report is carried."""
    est = initialized()
    vel = np.zeros((3, 3))
    vel[1] = [1.0, 0.0, 0.0]
    for k in range(1, 31):
        frame = static_frame(2.0 + k * DT, vel=vel, det=(), peer=(), rng=())
        own_lost = (ZERO + math.nan, ZERO)  # no VIO blocks: the prior alone
        x = est.update(_replace(frame, own_vio=own_lost, peer_vio_times={1: 2.0}))
    assert x[1, 0] == pytest.approx(START_NED[1, 0] + 0.24, abs=1e-9)
    np.testing.assert_allclose(x[2], START_NED[2], atol=1e-12)


def test_vio_offset_is_not_anchored_on_a_long_extrapolated_report() -> None:
    """A pending re-anchor waits for a report whose extrapolation bound 0.5 a_max age^2 is
    within vio_sigma_m (age <= 0.158 s): an old report would bake its error into c_j."""
    est = initialized()
    est.reset_vio_offset(1)
    est.update(_replace(static_frame(2.02), peer_vio_times={1: 2.02 - 0.3}))
    assert not est.quality(1).vio_anchored
    est.update(_replace(static_frame(2.04), peer_vio_times={1: 2.04 - 0.1}))
    assert est.quality(1).vio_anchored


def test_invalid_peer_vio_time_drops_that_vio() -> None:
    est = initialized()
    est.update(_replace(static_frame(2.02, det=(), peer=(), rng=()), peer_vio_times={1: math.nan}))
    assert est.quality(1).blocks_used == frozenset({"prior"})
    assert est.quality(2).blocks_used == frozenset({"vio", "prior"})
    assert est.rejections == {"peer_vio_time_invalid": 1}


@pytest.mark.parametrize("sigma", [1e-155, 1e-170, 1e-300])
def test_a_tiny_detection_sigma_is_floored_not_fused_as_infinite_weight(sigma: float) -> None:
    """A per-item sigma below ``detection_sigma_min_m`` weighs as the floor: the weight
    1 / sigma^2 would overflow to inf (NaN estimate) or divide by zero."""
    floor = EstimatorConfig().detection_sigma_min_m
    results = []
    for s in (sigma, floor):
        est = initialized()
        f = static_frame(100 * DT)
        x = est.update(_replace(f, detection_sigmas={1: s}))
        assert np.isfinite(x).all()
        results.append(x)
    np.testing.assert_array_equal(results[0], results[1])
