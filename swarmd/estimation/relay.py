"""Relative positions through other drones' cameras: least squares on the detection graph.

Every detection ``p_ab`` (drone ``b`` minus drone ``a``, in ``a``'s local NED) is an edge of a
graph over the drones. All local NED frames share their orientation (only their origins differ),
so while the swarm is static the positions ``x_k`` relative to drone ``i`` satisfy
``x_b - x_a ~ p_ab`` for every edge, whoever made it. With edge weights ``w = 1 / sigma^2`` and
``x_i = 0`` the weighted least-squares solution solves, per axis,

    L_rr x_r = sum over edges of w (e_b - e_a) p_ab      restricted to the drones r != i,

where ``L`` is the weighted graph Laplacian; ``L_rr^-1`` is the covariance (the same on each
axis). Drones not connected to ``i`` through the graph stay unknown (NaN). This is how a drone
initialises a neighbour that no camera pairs with it directly: through the chain of detections
relayed in the neighbours' state messages.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Set

import numpy as np
from numpy.typing import NDArray

Vec3 = NDArray[np.float64]


def compose_positions(
    self_index: int, n_drones: int, edges: Iterable[tuple[int, int, Vec3, float]]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(x, sigma)``: each drone's position relative to ``self_index`` (``(N, 3)``, NaN where the
    graph does not connect it) and its 1-sigma per axis (``(N,)``, inf where unknown).

    ``edges`` are ``(a, b, p_ab, sigma_m)``: ``b`` minus ``a`` in ``a``'s local NED, metres;
    repeated edges (a window of detections) simply add up.
    """
    n = n_drones
    lap = np.zeros((n, n))
    rhs = np.zeros((n, 3))
    for a, b, p, s in edges:
        w = 1.0 / (s * s)
        lap[a, a] += w
        lap[b, b] += w
        lap[a, b] -= w
        lap[b, a] -= w
        rhs[b] += w * p
        rhs[a] -= w * p
    x = np.full((n, 3), np.nan)
    sigma = np.full(n, np.inf)
    x[self_index] = 0.0
    sigma[self_index] = 0.0
    links = {a: set(np.flatnonzero(row < 0.0).tolist()) for a, row in enumerate(lap)}
    others = sorted(connected(self_index, links) - {self_index})
    if others:
        cov = np.linalg.inv(lap[np.ix_(others, others)])
        x[others] = cov @ rhs[others]
        sigma[others] = np.sqrt(np.diag(cov))
    return x, sigma


def connected(start: int, links: Mapping[int, Set[int]]) -> set[int]:
    """Drones reachable from ``start`` over ``links`` (drone -> drones it shares an edge with;
    the links must be symmetric), ``start`` included."""
    seen = {start}
    todo = [start]
    while todo:
        for b in links.get(todo.pop(), ()):
            if b not in seen:
                seen.add(b)
                todo.append(b)
    return seen
