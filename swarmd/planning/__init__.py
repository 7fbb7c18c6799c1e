"""Graph-based attention planning (GAP): who observes whom. Pure numpy (+ numba kernels for large swarms), no I/O.

``plan_attention(positions, velocities, gamma1, gamma2) -> AttentionPlan``; see
:mod:`swarmd.planning.gap` for the algorithm and the tie rule.
"""

from swarmd.planning.costs import edge_costs, is_single_cycle, plan_cost
from swarmd.planning.fixed_vision import fixed_vision_neighbours
from swarmd.planning.gap import EXACT_MAX_N, AttentionPlan, PlanCache, plan_attention, prepare

__all__ = [
    "EXACT_MAX_N",
    "AttentionPlan",
    "PlanCache",
    "edge_costs",
    "fixed_vision_neighbours",
    "is_single_cycle",
    "plan_attention",
    "plan_cost",
    "prepare",
]
