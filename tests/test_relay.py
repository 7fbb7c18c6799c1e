"""Initialization through other drones' cameras: the detection-graph least squares."""

from __future__ import annotations

import numpy as np
import pytest

from swarmd.estimation import EstimatorInput, RelativeEstimator
from swarmd.estimation.estimator import RELAYED
from swarmd.estimation.relay import compose_positions, connected

# a line of four drones, 2 m apart along North, drone 3 also 1 m East (common NED)
POS = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, -0.2], [4.0, 0.0, 0.1], [6.0, 1.0, 0.0]])


def _edge(a: int, b: int, sigma: float = 0.05) -> tuple[int, int, np.ndarray, float]:
    return a, b, POS[b] - POS[a], sigma


def test_chain_is_composed_exactly_with_growing_sigma() -> None:
    x, sigma = compose_positions(1, 4, [_edge(1, 0), _edge(1, 2), _edge(3, 2)])
    np.testing.assert_allclose(x, POS - POS[1], atol=1e-12)
    assert sigma[1] == 0.0
    assert sigma[0] == pytest.approx(0.05) and sigma[2] == pytest.approx(0.05)
    assert sigma[3] == pytest.approx(0.05 * np.sqrt(2.0))  # two edges in series


def test_redundant_paths_are_weighted_and_reduce_the_sigma() -> None:
    rng = np.random.default_rng(0)
    edges = []
    for a, b in [(0, 1), (1, 2), (0, 2)]:
        for _ in range(200):
            _, _, p, s = _edge(a, b, 0.1)
            edges.append((a, b, p + rng.normal(0.0, 0.1, 3), s))
    x, sigma = compose_positions(0, 3, edges)
    np.testing.assert_allclose(x, POS[:3], atol=0.03)
    direct = 0.1 / np.sqrt(200)
    assert sigma[2] < direct  # the path through 1 adds information to the direct edge
    assert sigma[2] == pytest.approx(direct * np.sqrt(2.0 / 3.0))


def test_drones_the_graph_does_not_reach_stay_unknown() -> None:
    x, sigma = compose_positions(0, 4, [_edge(0, 1), _edge(2, 3)])
    np.testing.assert_allclose(x[1], POS[1])
    assert np.isnan(x[2:]).all() and np.isinf(sigma[2:]).all()
    assert connected(0, {0: {1}, 1: {0}, 2: {3}, 3: {2}}) == {0, 1}


def _frame(t: float, pos: np.ndarray = POS) -> EstimatorInput:
    """Drone 0's view: it sees 1, 1 sees 2, 2 sees 3 (relayed); ranges to everyone."""
    return EstimatorInput(
        t=t,
        own_vio=(np.zeros(3), np.zeros(3)),
        peer_vio={j: (np.zeros(3), np.zeros(3)) for j in (1, 2, 3)},
        detections={1: pos[1] - pos[0]},
        relayed_detections={(1, 2): pos[2] - pos[1], (2, 3): pos[3] - pos[2]},
        ranges={j: float(np.linalg.norm(pos[j] - pos[0])) for j in (1, 2, 3)},
    )


def test_estimator_initializes_neighbours_only_reachable_through_others() -> None:
    est = RelativeEstimator(self_index=0, n_drones=4)
    x0 = est.initialize([_frame(0.02 * k) for k in range(100)])
    np.testing.assert_allclose(x0, POS, atol=1e-6)
    assert est.quality(1).blocks_used == frozenset({"detection", "range"})
    assert est.quality(3).blocks_used == frozenset({RELAYED, "range"})
    # afterwards the unseen neighbours are tracked by VIO and range like any other
    x = est.update(_frame(2.0))
    np.testing.assert_allclose(x[3], POS[3], atol=1e-3)


def test_a_wrong_relayed_chain_is_pulled_towards_the_ranges() -> None:
    bad = {(1, 2): POS[2] - POS[1] + [0.5, 0.0, 0.0], (2, 3): POS[3] - POS[2]}
    window = []
    for k in range(100):
        f = _frame(0.02 * k)
        window.append(
            EstimatorInput(
                t=f.t,
                own_vio=f.own_vio,
                peer_vio=f.peer_vio,
                detections=f.detections,
                relayed_detections=bad,
                ranges=f.ranges,
            )
        )
    x0 = RelativeEstimator(self_index=0, n_drones=4).initialize(window)
    # the composed position is 0.5 m off along the range direction: the ranges take most of it
    assert abs(float(np.linalg.norm(x0[2])) - 4.0) < 0.1


@pytest.mark.parametrize(
    ("pair", "value", "kind"),
    [
        ((1, 1), [1.0, 0.0, 0.0], "relayed_detection_self"),
        ((1, 9), [1.0, 0.0, 0.0], "relayed_detection_unknown_peer"),
        ((0, 2), [1.0, 0.0, 0.0], "relayed_detection_self"),  # about this drone: not relayed
        ((1, 2), [np.nan, 0.0, 0.0], "relayed_detection_nonfinite"),
        ((1, 2), [50.0, 0.0, 0.0], "relayed_detection_out_of_range"),
        ((1,), [1.0, 0.0, 0.0], "relayed_detection_malformed"),
    ],
)
def test_bad_relayed_detections_are_rejected_and_counted(
    pair: tuple[int, ...], value: list[float], kind: str
) -> None:
    est = RelativeEstimator(self_index=0, n_drones=4)
    f = _frame(0.0)
    est.initialize(
        [
            EstimatorInput(
                t=0.0,
                own_vio=f.own_vio,
                detections=f.detections,
                relayed_detections={pair: value},  # type: ignore[dict-item]
                ranges=f.ranges,
            )
        ]
    )
    assert est.rejections.get(kind) == 1
