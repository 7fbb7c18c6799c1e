"""GAP: exact solver against brute force, ties, circles, the heuristic, fixed vision, CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from swarmd.planning import (
    EXACT_MAX_N,
    AttentionPlan,
    PlanCache,
    edge_costs,
    fixed_vision_neighbours,
    is_single_cycle,
    plan_attention,
    plan_cost,
)
from swarmd.planning.costs import quantise
from swarmd.planning.heuristic import assignment_bound
from tests.gap_oracle import brute_force


def circle(
    n: int, chord_m: float = 1.0, speed: float = 1.0, direction: int = 1, phase: float = 0.3
):
    """n drones on a circle with neighbour spacing ``chord_m``, flying tangentially.

    ``direction = +1``: angle (from North towards East) increasing, so drone i+1 is next ahead.
    """
    radius = chord_m / (2.0 * math.sin(math.pi / n))
    th = phase + 2.0 * math.pi * np.arange(n) / n
    pos = np.stack([radius * np.cos(th), radius * np.sin(th), np.full(n, -1.5)], axis=1)
    vel = direction * speed * np.stack([-np.sin(th), np.cos(th), np.zeros(n)], axis=1)
    return pos, vel


def random_swarm(rng: np.random.Generator, n: int):
    side = 2.0 * math.sqrt(n)
    pos = np.c_[rng.uniform(0, side, (n, 2)), rng.normal(-1.5, 0.1, n)]
    vel = np.r_[1.0, 0.0, 0.0] + rng.normal(0.0, 0.3, (n, 3)) * [1, 1, 0]
    return pos, vel


def test_two_drones_are_the_mutual_pair() -> None:
    pos = np.array([[0.0, 0.0, 0.0], [2.0, 1.0, 0.0]])
    vel = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    plan = plan_attention(pos, vel)
    assert plan.targets == (1, 0)
    assert plan.optimal and plan.method == "pair" and plan.gap == 0.0
    # f = 2 * |d|^2 - v_0 . d - v_1 . (-d) = 2 * 5 - 2
    assert plan.cost == pytest.approx(8.0)


@pytest.mark.parametrize(
    ("pos", "vel", "message"),
    [
        (np.zeros((1, 3)), np.zeros((1, 3)), "at least 2 drones"),
        (np.zeros((0, 3)), np.zeros((0, 3)), "at least 2 drones"),
        (np.zeros((3, 2)), np.zeros((3, 2)), r"\(N, 3\)"),
        (np.zeros((3, 3)), np.zeros((4, 3)), "shape of positions"),
        ([[0, 0, 0], [1, np.nan, 0], [2, 0, 0]], np.zeros((3, 3)), r"positions of drone\(s\) 1"),
        (np.eye(3), [[0, 0, 0], [0, 0, 0], [np.inf, 0, 0]], r"velocities of drone\(s\) 2"),
    ],
)
def test_bad_input_raises_clear_value_error(pos, vel, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        plan_attention(pos, vel)


@pytest.mark.parametrize("gamma", [0.0, -1.0, math.nan, math.inf])
def test_bad_weights_raise(gamma: float) -> None:
    pos, vel = circle(4)
    with pytest.raises(ValueError, match="gamma1"):
        plan_attention(pos, vel, gamma1=gamma)
    with pytest.raises(ValueError, match="gamma2"):
        plan_attention(pos, vel, gamma2=gamma)


def test_cost_is_the_papers_f() -> None:
    rng = np.random.default_rng(7)
    pos, vel = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    plan = plan_attention(pos, vel, gamma1=0.7, gamma2=1.9)
    d = pos[list(plan.targets)] - pos
    f = 0.7 * np.sum(d * d) - 1.9 * np.sum(vel * d)
    assert plan.cost == pytest.approx(f, rel=1e-12)
    assert plan.cost == plan_cost(edge_costs(pos, vel, 0.7, 1.9), plan.targets)


@pytest.mark.parametrize("n", [3, 4, 5, 6, 7, 8, 9])
def test_exact_matches_brute_force(n: int) -> None:
    rng = np.random.default_rng(100 + n)
    for _ in range(15):
        pos, vel = rng.uniform(-4, 4, (n, 3)), rng.normal(0, 1.5, (n, 3))
        plan = plan_attention(pos, vel, gamma1=1.3, gamma2=0.8)
        targets, cost, _ = brute_force(pos, vel, 1.3, 0.8)
        assert plan.targets == targets
        assert plan.cost == pytest.approx(cost, rel=1e-12, abs=1e-12)
        assert plan.optimal and plan.lower_bound == plan.cost and plan.method == "held-karp"


@pytest.mark.parametrize("n", [3, 5, 6, 8])
def test_ties_pick_the_lexicographically_smallest_cycle(n: int) -> None:
    # Hovering circle: both directions cost the same; all drones in one point: every cycle does.
    pos, _ = circle(n, phase=0.0)
    for p, v in ((pos, np.zeros((n, 3))), (np.zeros((n, 3)), np.zeros((n, 3)))):
        expected, _, count = brute_force(p, v)
        assert count >= 2
        assert plan_attention(p, v).targets == expected
    assert plan_attention(pos, np.zeros((n, 3))).targets == (*range(1, n), 0)
    assert plan_attention(np.zeros((n, 3)), np.zeros((n, 3))).targets == (*range(1, n), 0)


def test_ties_within_the_rounding_tolerance() -> None:
    # Two mirror-image optima whose float costs differ only in the last bits.
    pos, _ = circle(6, phase=0.1)
    vel = np.zeros((6, 3))
    nudged = pos.copy()
    nudged[3, 0] += 1e-15
    assert (
        plan_attention(nudged, vel).targets
        == plan_attention(pos, vel).targets
        == (1, 2, 3, 4, 5, 0)
    )


@pytest.mark.parametrize("n", [3, 4, 5, 7, 10, 13, 16, 17, 24, 40, 100])
@pytest.mark.parametrize("direction", [1, -1])
@pytest.mark.parametrize("speed", [0.5, 2.0])
def test_circle_plan_observes_the_next_drone_in_flight_direction(
    n: int, direction: int, speed: float
) -> None:
    pos, vel = circle(n, chord_m=1.0, speed=speed, direction=direction)
    plan = plan_attention(pos, vel)
    assert plan.targets == tuple((i + direction) % n for i in range(n))
    assert plan.optimal
    assert plan.gap == 0.0


@pytest.mark.parametrize("speed", [0.5, 1.0, 1.5, 2.0])
def test_paper_circle_of_four(speed: float) -> None:
    th = 2.0 * math.pi * np.arange(4) / 4
    pos = np.stack([np.cos(th), np.sin(th), np.zeros(4)], axis=1)  # radius 1 m
    vel = -speed * np.stack([-np.sin(th), np.cos(th), np.zeros(4)], axis=1)
    assert plan_attention(pos, vel).targets == (3, 0, 1, 2)


def test_dense_circle_looks_further_ahead() -> None:
    # With the look-ahead gamma2 v / (2 gamma1) long against the spacing, drone i observes the
    # drone nearest the point it flies towards: on 101 drones 1 m apart at 12 m/s, 7 ahead.
    pos, vel = circle(101, chord_m=1.0, speed=12.0)
    plan = plan_attention(pos, vel)
    ahead = {(t - i) % 101 for i, t in enumerate(plan.targets)}
    assert ahead == {6} or ahead == {7} or ahead == {5}
    assert plan.optimal and is_single_cycle(plan.targets)


def test_plans_are_deterministic_and_plain_values() -> None:
    rng = np.random.default_rng(3)
    for n in (7, 14, 30):
        pos, vel = random_swarm(rng, n)
        first = plan_attention(pos, vel)
        again = plan_attention(pos.copy(), vel.copy())
        assert first == again
        assert isinstance(first, AttentionPlan)
        assert all(type(t) is int for t in first.targets)
        assert json.dumps(first.targets)


def test_heuristic_against_exact_on_medium_swarms() -> None:
    rng = np.random.default_rng(11)
    for n in (10, 12, 14, 17, 18):
        pos, vel = random_swarm(rng, n)
        exact = plan_attention(pos, vel, method="exact")
        heur = plan_attention(pos, vel, method="heuristic")
        assert heur.method == "heuristic" and is_single_cycle(heur.targets)
        assert heur.cost == pytest.approx(exact.cost, rel=1e-12)  # the heuristic finds the optimum
        assert heur.lower_bound <= exact.cost + 1e-9
        assert heur.gap == pytest.approx(heur.cost - heur.lower_bound)
        assert heur.gap >= 0.0


def test_large_swarm_uses_the_heuristic_with_a_valid_bound() -> None:
    rng = np.random.default_rng(5)
    pos, vel = random_swarm(rng, 60)
    plan = plan_attention(pos, vel)
    assert plan.method == "heuristic"
    assert is_single_cycle(plan.targets)
    rounded, q = quantise(edge_costs(pos, vel, 1.0, 1.0))
    bound, _ = assignment_bound(rounded)
    assert plan.lower_bound == pytest.approx(bound * q)
    assert plan.lower_bound <= plan.cost
    assert plan.optimal is False


@pytest.mark.parametrize(("cols", "rows"), [(6, 4), (10, 10)])
def test_translating_grid_is_solved_to_proven_optimality(cols: int, rows: int) -> None:
    # Common velocity: its term vanishes on every cycle; an even grid has a cycle of unit steps,
    # which meets the assignment bound (every drone observes an adjacent one).
    pos = np.array([(i, j, -1.5) for j in range(rows) for i in range(cols)], dtype=float)
    vel = np.tile([1.0, 0.0, 0.0], (len(pos), 1))
    plan = plan_attention(pos, vel)
    assert plan.method == "heuristic" and plan.optimal and plan.gap == 0.0
    assert plan.cost == pytest.approx(float(len(pos)))
    assert all(
        np.sum((pos[t] - pos[i]) ** 2) == pytest.approx(1.0) for i, t in enumerate(plan.targets)
    )


def test_switch_size() -> None:
    rng = np.random.default_rng(1)
    pos, vel = random_swarm(rng, EXACT_MAX_N)
    assert plan_attention(pos, vel).method == "held-karp"
    pos, vel = random_swarm(rng, EXACT_MAX_N + 1)
    assert plan_attention(pos, vel).method == "heuristic"


def test_cycle_and_observers() -> None:
    plan = AttentionPlan((2, 0, 3, 1), 0.0, True, 0.0, 0.0, "held-karp")
    assert plan.cycle == (0, 2, 3, 1)
    assert plan.observers == (1, 3, 0, 2)


# -- fixed vision ---------------------------------------------------------------------------------

HFOV = math.radians(150.0)


def test_fixed_vision_sees_what_is_inside_the_mounted_fov() -> None:
    pos = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    seen = fixed_vision_neighbours(pos, 0.0, 0.0, HFOV)
    # All face North: 0 sees 1 ahead; 1 sees nobody; 2 sees 1 at -45 deg; 3 sees all three.
    assert seen == (frozenset({1}), frozenset(), frozenset({1}), frozenset({0, 1, 2}))
    # Cameras mounted to the right (+90 deg, East) instead.
    seen_right = fixed_vision_neighbours(pos, 0.0, math.pi / 2, HFOV)
    assert seen_right == (frozenset({2}), frozenset({2}), frozenset(), frozenset({2}))
    # Yawing drone 1 to face South turns its camera onto the others.
    seen_yaw = fixed_vision_neighbours(pos, [0.0, math.pi, 0.0, 0.0], 0.0, HFOV)
    assert seen_yaw[1] == frozenset({0, 2, 3})


def test_fixed_vision_fov_edge_range_and_validation() -> None:
    pos = np.array([[0.0, 0.0, 0.0], [1.0, math.tan(math.radians(74.0)), 0.0], [5.0, 0.0, 0.0]])
    assert fixed_vision_neighbours(pos, 0.0, 0.0, HFOV)[0] == frozenset({1, 2})
    assert fixed_vision_neighbours(pos, 0.0, 0.0, math.radians(140.0))[0] == frozenset({2})
    assert fixed_vision_neighbours(pos, 0.0, 0.0, HFOV, max_range_m=4.0)[0] == frozenset({1})
    with pytest.raises(ValueError, match="finite"):
        fixed_vision_neighbours(pos, [0.0, math.nan, 0.0], 0.0, HFOV)
    with pytest.raises(ValueError, match="hfov"):
        fixed_vision_neighbours(pos, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="one value or 3"):
        fixed_vision_neighbours(pos, [0.0, 0.0], 0.0, HFOV)


def test_fixed_vision_on_the_papers_circle_misses_neighbours() -> None:
    # Four drones on the 1 m circle facing North with forward cameras: the one at the northern
    # tip sees nobody, so fixed vision cannot realise the GAP cycle (the paper's baseline).
    th = 2.0 * math.pi * np.arange(4) / 4
    pos = np.stack([np.cos(th), np.sin(th), np.zeros(4)], axis=1)
    seen = fixed_vision_neighbours(pos, 0.0, 0.0, HFOV)
    assert seen[0] == frozenset()
    assert seen[2] == frozenset({0, 1, 3})


def test_plan_cache_solves_each_distinct_input_once() -> None:
    rng = np.random.default_rng(8)
    cache = PlanCache(maxsize=2)
    a, b, c = (random_swarm(rng, 9) for _ in range(3))
    first = cache.plan(*a)
    assert cache.plan(a[0].copy(), a[1].copy()) is first and cache.hits == 1
    assert first == plan_attention(*a)
    assert cache.plan(*a, gamma1=2.0) is not first  # the weights are part of the key
    cache.plan(*b)
    cache.plan(*c)  # evicts the least recently used
    assert cache.plan(*a) is not first and cache.hits == 1
