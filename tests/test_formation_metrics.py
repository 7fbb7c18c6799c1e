"""Formation metrics: angle error, tracking error, closest approach, streaming accumulator."""

from __future__ import annotations

import gc
import math
import tracemalloc

import numpy as np
import pytest

from swarmd.control.metrics import (
    FormationMetrics,
    angle_error_stats,
    angle_errors_deg,
    min_pairwise_distance,
    tracking_stats,
)


def circle(
    n: int, radius: float = 1.0, phase_deg: float = 0.0, center: tuple[float, float] = (0.0, 0.0)
) -> np.ndarray:
    th = np.radians(phase_deg) + 2 * np.pi * np.arange(n) / n
    return np.stack(
        [center[0] + radius * np.cos(th), center[1] + radius * np.sin(th), np.full(n, -1.5)], axis=1
    )


def test_perfect_circle_has_zero_angle_error_wherever_it_is() -> None:
    for n in (3, 4, 10):
        err = angle_errors_deg(circle(n, 1.7, 33.0, (2.0, -1.0)), np.arange(n))
        assert np.abs(err).max() < 1e-9


def test_one_drone_moved_by_ten_degrees() -> None:
    pos = circle(4)
    th = math.radians(10.0)
    pos[1, :2] = [math.cos(math.pi / 2 + th), math.sin(math.pi / 2 + th)]
    centre = np.zeros(3)
    err = angle_errors_deg(pos, np.arange(4), centre)
    np.testing.assert_allclose(err, [10.0, -10.0, 0.0, 0.0], atol=1e-9)
    stats = angle_error_stats(pos[None], np.arange(4), centre)
    assert stats.mean_deg == pytest.approx(5.0)
    assert stats.max_deg == pytest.approx(10.0)
    assert stats.std_deg == pytest.approx(np.std([10.0, -10.0, 0.0, 0.0]))


def test_slot_order_not_index_order_defines_consecutive_drones() -> None:
    pos = circle(4)[[2, 0, 3, 1]]  # drone 0 sits in slot 2, drone 1 in slot 0, ...
    order = np.array([1, 3, 0, 2])  # drone_in_slot
    assert np.abs(angle_errors_deg(pos, order)).max() < 1e-9
    assert np.abs(angle_errors_deg(pos, np.arange(4))).max() == pytest.approx(180.0)


def test_bad_slot_order_is_refused() -> None:
    with pytest.raises(ValueError, match="permutation"):
        angle_errors_deg(circle(4), [0, 1, 1, 2])


def test_tracking_and_closest_approach() -> None:
    ref = np.stack([circle(3), circle(3)])
    pos = ref.copy()
    pos[1, 2] += [0.3, 0.4, 0.0]
    stats = tracking_stats(pos, ref)
    assert stats.max_m == pytest.approx(0.5)
    assert stats.per_drone_rms_m[2] == pytest.approx(math.sqrt(0.25 / 2))
    assert stats.per_drone_rms_m[0] == 0.0
    pos[0, 1] = pos[0, 0] + [0.2, 0.0, 0.0]
    closest = min_pairwise_distance(pos)
    assert (closest.distance_m, closest.sample, closest.i, closest.j) == pytest.approx(
        (0.2, 0, 0, 1)
    )
    with pytest.raises(ValueError, match="equal"):
        tracking_stats(pos[:, :2], ref)


def test_accumulator_counts_only_the_hold_phase_for_angles() -> None:
    m = FormationMetrics(np.arange(4))
    bent = circle(4)
    bent[0, :2] = [math.cos(0.2), math.sin(0.2)]
    m.add(bent, circle(4), in_hold=False, vel_ned=np.ones((4, 3)), acc_ned=np.zeros((4, 3)))
    assert m.angle_stats() is None
    m.add(circle(4), circle(4), in_hold=True)
    stats = m.angle_stats()
    assert stats is not None and stats.samples == 1 and stats.max_deg < 1e-9
    summary = m.summary()
    assert summary["max_speed_mps"] == pytest.approx(math.sqrt(3))
    assert summary["tracking_hold_rms_m"] == 0.0
    assert summary["tracking_max_m"] == pytest.approx(2 * math.sin(0.1))
    assert summary["min_distance_m"] == pytest.approx(2 * math.sin((math.pi / 2 - 0.2) / 2))
    assert summary["samples"] == 2


def test_angle_statistics_are_streamed_exactly_in_constant_memory() -> None:
    rng = np.random.default_rng(4)
    m = FormationMetrics(np.arange(4))
    samples = []
    for _ in range(200):
        pos = circle(4) + np.c_[rng.normal(0.0, 0.05, (4, 2)), np.zeros(4)]
        m.add(pos, circle(4), in_hold=True)
        samples.append(angle_errors_deg(pos, np.arange(4)))
    err = np.stack(samples)
    stats = m.angle_stats()
    assert stats is not None and stats.samples == 200
    assert stats.mean_deg == pytest.approx(np.abs(err).mean(), rel=1e-12)
    assert stats.max_deg == np.abs(err).max()
    assert stats.std_deg == pytest.approx(err.std(), rel=1e-9)
    # a long flight must not grow the accumulator (the old one kept every sample: ~150 B each)
    pos, ref = circle(4) + 0.01, circle(4)
    # a full collection empties CPython's free lists, whose objects stay traced; without it the
    # tuple free list (up to 2000 x 56 B) fills or drains with what earlier tests left behind
    tracemalloc.start()
    for _ in range(2000):  # numpy's own first-use caches settle here
        m.add(pos, ref, in_hold=True)
    gc.collect()
    before = tracemalloc.get_traced_memory()[0]
    for _ in range(10_000):
        m.add(pos, ref, in_hold=True)
    gc.collect()
    grown = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    assert grown < 20_000, f"{grown} bytes for 10000 samples"
