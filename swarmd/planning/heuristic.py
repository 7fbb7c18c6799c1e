"""GAP for large swarms: assignment relaxation, patching and iterated local search.

1. **Assignment bound.** Dropping connectivity leaves a linear assignment problem (each drone
   observes one and is observed by one): its optimum, solved exactly, is a lower bound on every
   cycle's cost and its solution is a set of disjoint cycles.
2. **Patching.** While there are several cycles, the two whose merge is cheapest are joined
   (drone ``a`` of one and ``b`` of the other swap successors: ``a -> t(b)``, ``b -> t(a)``).
3. **Iterated local search** (:mod:`swarmd.planning.tour_search`, compiled): the patched cycle
   and nearest-neighbour cycles from a few fixed drones are descended with 2-opt, Or-opt and
   Or-3opt moves; the best is kicked with double bridges ``kicks`` times, keeping improvements.

Squared distances make the local optima of these moves deep (15-25 % above LKH-3 from a single
start at N = 100); the kicks close that: with ``default_kicks`` the random 100-drone formations
of ``swarmd bench gap`` end within 2 % of LKH-3 (most of them equal to it) in ~30 ms.

Everything is deterministic (a fixed-seed generator, a fixed kick count, no time budget), on
exact integer-valued costs, so every drone finds the same cycle.
If the tour's cost equals the assignment bound it is proven optimal.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

from swarmd.planning import tour_search
from swarmd.planning.costs import FloatMatrix
from swarmd.planning.tour_search import IntArray


def assignment_bound(costs: FloatMatrix) -> tuple[float, IntArray]:
    """Optimal assignment: ``(bound, successors)`` (successors may form several cycles)."""
    rows, cols = linear_sum_assignment(costs)
    succ = np.empty(costs.shape[0], dtype=np.int64)
    succ[rows] = cols
    return float(costs[rows, cols].sum()), succ


def _cycle_labels(succ: IntArray) -> IntArray:
    labels = np.full(succ.shape[0], -1, dtype=np.int64)
    label = 0
    for start in range(succ.shape[0]):
        if labels[start] >= 0:
            continue
        node = start
        while labels[node] < 0:
            labels[node] = label
            node = int(succ[node])
        label += 1
    return labels


def patch_cycles(costs: FloatMatrix, succ: IntArray) -> IntArray:
    """Join the cycles of ``succ`` into one, cheapest merge first (ties: smallest ``(a, b)``)."""
    succ = succ.copy()
    labels = _cycle_labels(succ)
    while np.any(labels != labels[0]):
        out = costs[np.arange(len(succ)), succ]
        # patch[a, b]: a -> succ[b] and b -> succ[a] instead of a -> succ[a], b -> succ[b]
        patch = costs[:, succ] + costs[:, succ].T - out[:, None] - out[None, :]
        patch[labels[:, None] == labels[None, :]] = np.inf
        a, b = np.unravel_index(int(np.argmin(patch)), patch.shape)
        succ[a], succ[b] = succ[b], succ[a]
        labels[labels == labels[b]] = labels[a]
    return succ


def _tour_from_succ(succ: IntArray) -> IntArray:
    tour = np.empty(succ.shape[0], dtype=np.int64)
    node = 0
    for pos in range(succ.shape[0]):
        tour[pos] = node
        node = int(succ[node])
    return tour


def nearest_neighbour_tour(costs: FloatMatrix, start: int) -> IntArray:
    """Greedy tour: from ``start``, always observe the cheapest drone not yet in the cycle."""
    n = costs.shape[0]
    tour = np.empty(n, dtype=np.int64)
    free = np.ones(n, dtype=bool)
    node = start
    for pos in range(n):
        tour[pos] = node
        free[node] = False
        if pos < n - 1:
            node = int(np.argmin(np.where(free, costs[node], np.inf)))
    return tour


def default_starts(n: int) -> int:
    """Nearest-neighbour starts beside the patched assignment (fixed, so plans reproduce)."""
    return 3 if n <= 150 else 2


def default_kicks(n: int) -> int:
    """Kicks of the iterated local search: ``5 N``, at most 3000 (fixed, never time-based, so
    plans reproduce; measured in ``swarmd bench gap``: ~30 ms at N = 100)."""
    return min(5 * n, 3000)


def solve(
    costs: FloatMatrix, kicks: int | None = None, nn_starts: int | None = None
) -> tuple[IntArray, float]:
    """Near-optimal cycle for integer-valued ``costs``: ``(visiting order, assignment bound)``."""
    bound, succ = assignment_bound(costs)
    if np.all(_cycle_labels(succ) == 0):  # the relaxation's optimum is already one cycle
        return _tour_from_succ(succ), bound
    n = costs.shape[0]
    starts = [_tour_from_succ(patch_cycles(costs, succ))]
    k = default_starts(n) if nn_starts is None else nn_starts
    starts += [nearest_neighbour_tour(costs, (i * n) // k) for i in range(k)]
    kicks = default_kicks(n) if kicks is None else kicks
    return tour_search.iterated_local_search(costs, starts, kicks), bound
