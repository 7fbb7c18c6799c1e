"""``plan_attention``: whom each drone's camera observes (the paper's GAP).

The paper's constraints (each drone observes exactly one neighbour and is observed by exactly
one; the observation graph is connected) make the feasible plans exactly the Hamiltonian
cycles of the drones, and the cost :mod:`swarmd.planning.costs` is a sum of asymmetric edge
costs: GAP is an asymmetric travelling-salesman problem.

* ``N = 2``: the mutual pair, the only plan.
* ``3 <= N <= EXACT_MAX_N``: Held-Karp (:mod:`swarmd.planning.held_karp`), proven optimal.
  ``EXACT_MAX_N = 16`` comes from ``swarmd bench gap`` on the 2-core target machine: the exact
  solve takes ~11-15 ms at N = 16, ~28-50 ms at 17 and ~80-140 ms at 18 (x2.5-3 per drone),
  while the heuristic takes ~1 ms there and matched the exact optimum on every benchmark
  instance of N = 17-20; up to 16 the proof of optimality is worth its time.
* larger ``N``: assignment bound + patching + iterated local search
  (:mod:`swarmd.planning.heuristic`); ``optimal`` is True only when the cost meets the bound.

**Tie rule** (every drone computes the plan itself, so all must agree without talking): edge
costs are rounded to a relative resolution of 2^-40 of the largest |edge cost| (see
:func:`~swarmd.planning.costs.quantise`); plans whose rounded costs are equal are ties, and the
exact solver returns the one whose ``cycle`` (visiting order from drone 0: ``0, targets[0],
targets[targets[0]], ...``) is lexicographically smallest. The heuristic is deterministic (fixed
seed, fixed effort, no time limit); of a cycle and its reverse with equal rounded cost it
returns the one with the smaller ``cycle``.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from swarmd.planning import held_karp, heuristic, tour_search
from swarmd.planning.costs import (
    edge_costs,
    plan_cost,
    quantise,
    targets_to_tour,
    tour_to_targets,
    validate_inputs,
)

#: Largest swarm solved exactly when ``method="auto"`` (measured, see the module docstring).
EXACT_MAX_N = 16

Method = Literal["auto", "exact", "heuristic"]


@dataclass(frozen=True)
class AttentionPlan:
    """An observation plan: drone ``i`` points its camera at drone ``targets[i]``.

    ``cost`` is the paper's ``f`` of this plan. ``lower_bound`` is a bound on every plan's cost
    (equal to ``cost`` when ``optimal``; the assignment bound otherwise, in the rounded costs),
    ``gap = cost - lower_bound >= 0``. ``method`` is ``"pair"``, ``"held-karp"`` or
    ``"heuristic"``. Contains no timing, so equal inputs give equal plans.
    """

    targets: tuple[int, ...]
    cost: float
    optimal: bool
    lower_bound: float
    gap: float
    method: str

    @property
    def cycle(self) -> tuple[int, ...]:
        """The observation cycle as a visiting order from drone 0: ``0 -> targets[0] -> ...``."""
        return tuple(targets_to_tour(self.targets))

    @property
    def observers(self) -> tuple[int, ...]:
        """``observers[j]`` = the drone that observes ``j``."""
        out = [0] * len(self.targets)
        for i, t in enumerate(self.targets):
            out[t] = i
        return tuple(out)


def plan_attention(
    positions: ArrayLike,
    velocities: ArrayLike,
    gamma1: float = 1.0,
    gamma2: float = 1.0,
    *,
    method: Method = "auto",
) -> AttentionPlan:
    """Plan whom each drone observes: the minimum-cost observation cycle.

    ``positions`` and ``velocities`` are (N, 3) arrays in one common frame (any frame, the same
    for all drones; metres and m/s). ``gamma1``, ``gamma2`` > 0 weight the squared observation
    distance and the velocity/observation alignment. ``method`` forces the exact solver (any
    ``N``, exponential time) or the heuristic; ``"auto"`` picks by ``N`` (``EXACT_MAX_N``).

    Raises ``ValueError`` for fewer than 2 drones, non-finite inputs or bad weights.
    """
    x, v = validate_inputs(positions, velocities)
    for name, g in (("gamma1", gamma1), ("gamma2", gamma2)):
        if not (np.isfinite(g) and g > 0):
            raise ValueError(f"{name} must be a positive finite number, got {g!r}")
    n = x.shape[0]
    costs = edge_costs(x, v, float(gamma1), float(gamma2))
    if n == 2:
        cost = plan_cost(costs, (1, 0))
        return AttentionPlan((1, 0), cost, True, cost, 0.0, "pair")
    rounded, q = quantise(costs)
    exact = method == "exact" or (method == "auto" and n <= EXACT_MAX_N)
    if exact:
        targets, _ = held_karp.solve(rounded)
        cost = plan_cost(costs, targets)
        return AttentionPlan(targets, cost, True, cost, 0.0, "held-karp")
    tour, bound = heuristic.solve(rounded)
    targets = _canonical_orientation(rounded, tour_to_targets(tour.tolist()))
    cost = plan_cost(costs, targets)
    optimal = plan_cost(rounded, targets) <= bound
    lower = cost if optimal else min(bound * q, cost)
    return AttentionPlan(targets, cost, optimal, lower, cost - lower, "heuristic")


class PlanCache:
    """:func:`plan_attention` remembered by its exact inputs (the last ``maxsize`` of them).

    Several drones in one process (the simulator) plan from the same formation reference at the
    same instants: they share one cache and solve once. Same inputs, same plan, so sharing
    changes nothing but the CPU time; a daemon on a real drone has no use for it.
    """

    def __init__(self, maxsize: int = 64) -> None:
        self.maxsize = maxsize
        self.hits = 0
        self._plans: OrderedDict[bytes, AttentionPlan] = OrderedDict()

    def plan(
        self, positions: ArrayLike, velocities: ArrayLike, gamma1: float = 1.0, gamma2: float = 1.0
    ) -> AttentionPlan:
        x = np.ascontiguousarray(positions, dtype=np.float64)
        v = np.ascontiguousarray(velocities, dtype=np.float64)
        key = b"".join(
            (str(x.shape).encode(), x.tobytes(), v.tobytes(), repr((gamma1, gamma2)).encode())
        )
        plan = self._plans.get(key)
        if plan is not None:
            self.hits += 1
            self._plans.move_to_end(key)
            return plan
        plan = plan_attention(x, v, gamma1, gamma2)
        self._plans[key] = plan
        if len(self._plans) > self.maxsize:
            self._plans.popitem(last=False)
        return plan


def prepare(n_drones: int) -> None:
    """Get the solver ``plan_attention`` will use for ``n_drones`` ready before it is needed:
    the heuristic's compiled kernels take seconds to build on a cold disk cache, which must not
    happen on the event loop in flight (``swarmd run`` calls this in a thread before READY)."""
    if n_drones > EXACT_MAX_N:
        tour_search.warm_up()


def _canonical_orientation(rounded: np.ndarray, targets: tuple[int, ...]) -> tuple[int, ...]:
    """Of ``targets`` and its reverse cycle, the cheaper; if equally cheap, the smaller cycle."""
    reverse = [0] * len(targets)
    for i, t in enumerate(targets):
        reverse[t] = i
    rev = tuple(reverse)
    a, b = plan_cost(rounded, targets), plan_cost(rounded, rev)
    if b < a or (b == a and targets_to_tour(rev) < targets_to_tour(targets)):
        return rev
    return targets
