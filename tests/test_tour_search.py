"""The compiled iterated local search behind GAP for large swarms (swarmd.planning.tour_search)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmd.planning import plan_attention, plan_cost
from swarmd.planning import tour_search as ts
from swarmd.planning.costs import edge_costs, quantise

LKH3 = json.loads((Path(__file__).parent / "data" / "gap_lkh3_n100.json").read_text())


def _random_costs(seed: int, n: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    pos = np.c_[rng.uniform(0.0, 2.0 * np.sqrt(n), (n, 2)), np.zeros(n)]
    vel = rng.normal(0.0, 1.0, (n, 3))
    return quantise(edge_costs(pos, vel, 1.0, 1.0))[0]


def _tour_cost(costs: np.ndarray, tour: np.ndarray) -> float:
    return float(costs[tour, np.roll(tour, -1)].sum())


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(5, 40), drone=st.integers(0, 39))
def test_every_applied_move_lowers_the_cost_and_keeps_a_cycle(
    seed: int, n: int, drone: int
) -> None:
    costs = _random_costs(seed, n)
    out_nb, in_nb = ts.neighbour_lists(costs, 10)
    t = np.random.default_rng(seed).permutation(n).astype(np.int64)
    pos, fwd, rev = np.empty(n, np.int64), np.empty(n + 1), np.empty(n + 1)
    scratch = np.empty(n, np.int64)
    ts._rebuild(costs, t, pos, fwd, rev)
    assert fwd[n] == _tour_cost(costs, t)
    for step in range(4 * n):
        a = (drone + 7 * step) % n
        before, old = fwd[n], t.copy()
        kind = ts._improve(costs, out_nb, in_nb, t, pos, fwd, rev, scratch, a)
        if kind == 0:
            assert np.array_equal(t, old)
            continue
        assert sorted(t.tolist()) == list(range(n))
        ts._rebuild(costs, t, pos, fwd, rev)
        assert fwd[n] == _tour_cost(costs, t) < before


def test_search_is_a_descent_and_deterministic() -> None:
    costs = _random_costs(4, 60)
    start = np.arange(60, dtype=np.int64)
    first = ts.iterated_local_search(costs, [start], 300)
    assert sorted(first.tolist()) == list(range(60))
    assert _tour_cost(costs, first) < _tour_cost(costs, start)
    assert np.array_equal(first, ts.iterated_local_search(costs, [start.copy()], 300))
    # kicks only ever keep improvements: more of them never give a worse tour
    fewer = ts.iterated_local_search(costs, [start], 30)
    assert _tour_cost(costs, first) <= _tour_cost(costs, fewer)


def test_tiny_swarms_return_the_cheapest_start() -> None:
    costs = _random_costs(2, 4)
    starts = [np.array(s, dtype=np.int64) for s in ((0, 1, 2, 3), (0, 2, 1, 3), (0, 1, 3, 2))]
    best = ts.iterated_local_search(costs, starts, 10)
    assert _tour_cost(costs, best) == min(_tour_cost(costs, s) for s in starts)


@pytest.mark.parametrize("index", range(len(LKH3["instances"])))
def test_random_100_drone_formations_within_2_percent_of_lkh3(index: int) -> None:
    inst = LKH3["instances"][index]
    pos, vel = np.array(inst["positions_ned"]), np.array(inst["velocities_ned"])
    plan = plan_attention(pos, vel)
    assert plan.method == "heuristic"
    assert plan.cost == pytest.approx(plan_cost(edge_costs(pos, vel, 1.0, 1.0), plan.targets))
    assert plan.cost <= 1.02 * inst["lkh3_cost"]
