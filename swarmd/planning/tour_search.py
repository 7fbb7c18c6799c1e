"""Compiled iterated local search for the asymmetric observation cycle (numba kernels).

A cycle is held as the visiting order ``t`` with positions ``pos`` and prefix sums ``F[k]`` /
``R[k]`` of its first ``k`` edges taken forwards / backwards, so reversing any segment is priced
in O(1) despite the asymmetric costs; an applied move rebuilds them in O(N). Moves, searched
around one drone ``a`` at a time over neighbour lists (the ``k`` cheapest successors and
predecessors of every drone) with "don't look bits", first improvement:

* **2-opt**: reverse a segment so that a new edge leaves ``a`` towards one of its cheapest
  successors (``a`` before the segment, or ``a`` its first drone).
* **Or-opt**: move the segment of 1-3 drones starting at ``a`` elsewhere, either way round.
* **Or-3opt** (segment exchange, the 3-opt move that keeps every edge's direction):
  ``a -> b..c -> d..e -> f`` becomes ``a -> d..e -> b..c -> f``, with ``d`` among ``a``'s
  cheapest successors and ``e`` among ``b``'s cheapest predecessors.

The iterated search kicks the best cycle with a double bridge (``A B C D -> A C B D``, three
random cuts within a window of at most ``2 * window`` drones), descends from the six drones
around the cuts and keeps the result only if it is strictly cheaper. The generator is
SplitMix64 and the effort is a fixed number of kicks, so the result depends on the costs and
the seed alone: on the integer-valued costs of :func:`~swarmd.planning.costs.quantise` every sum
is exact in float64 and every drone computes the same cycle.
"""

from __future__ import annotations

from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

from swarmd.jit import jit as _jit
from swarmd.planning.costs import FloatMatrix

IntArray = NDArray[np.int64]


@_jit
def _w(x: int, n: int) -> int:
    """``x mod n`` for ``-n <= x < 2n`` (every index here), without a division."""
    if x >= n:
        return x - n
    if x < 0:
        return x + n
    return x


@_jit
def _rebuild(c: Any, t: Any, pos: Any, fwd: Any, rev: Any) -> None:
    n = t.shape[0]
    fwd[0] = 0.0
    rev[0] = 0.0
    for p in range(n):
        a = t[p]
        b = t[_w(p + 1, n)]
        pos[a] = p
        fwd[p + 1] = fwd[p] + c[a, b]
        rev[p + 1] = rev[p] + c[b, a]


@_jit
def _span(prefix: Any, n: int, lo: int, hi: int) -> float:
    """Sum of the edges from position ``lo`` up to (not including) ``hi``, cyclically."""
    if lo <= hi:
        return prefix[hi] - prefix[lo]  # type: ignore[no-any-return]
    return prefix[n] - prefix[lo] + prefix[hi]  # type: ignore[no-any-return]


@_jit
def _reverse_delta(c: Any, t: Any, fwd: Any, rev: Any, i: int, j: int) -> float:
    """Cost change of reversing positions ``i+1 .. j`` (cyclic)."""
    n = t.shape[0]
    a, b, y, d = t[i], t[_w(i + 1, n)], t[j], t[_w(j + 1, n)]
    lo = _w(i + 1, n)
    inner = _span(rev, n, lo, j) - _span(fwd, n, lo, j)
    return c[a, y] + c[b, d] - c[a, b] - c[y, d] + inner  # type: ignore[no-any-return]


@_jit
def _apply_reverse(t: Any, scratch: Any, i: int, j: int) -> None:
    n = t.shape[0]
    length = _w(j - i, n)
    for k in range(n):
        scratch[k] = t[_w(i + 1 + k, n)]
    for k in range(length // 2):
        scratch[k], scratch[length - 1 - k] = scratch[length - 1 - k], scratch[k]
    t[:] = scratch


@_jit
def _apply_exchange(t: Any, scratch: Any, p: int, l1: int, l2: int, reverse1: bool) -> None:
    """From position ``p`` (drone ``a``): ``a, S1 (l1), S2 (l2), rest -> a, S2, S1, rest``.

    ``reverse1`` reverses ``S1`` on the way (used by Or-opt's reversed insertion).
    """
    n = t.shape[0]
    scratch[0] = t[p]
    for k in range(l2):
        scratch[1 + k] = t[_w(p + 1 + l1 + k, n)]
    for k in range(l1):
        src = l1 - 1 - k if reverse1 else k
        scratch[1 + l2 + k] = t[_w(p + 1 + src, n)]
    for k in range(1 + l1 + l2, n):
        scratch[k] = t[_w(p + k, n)]
    t[:] = scratch


@_jit
def _improve(
    c: Any, out_nb: Any, in_nb: Any, t: Any, pos: Any, fwd: Any, rev: Any, scratch: Any, a: int
) -> int:
    """Apply the first improving move found around drone ``a``: 1 2-opt, 2 Or-opt, 3 Or-3opt,
    0 none (``t`` is then unchanged). The caller rebuilds ``pos`` and the prefix sums."""
    n = t.shape[0]
    k = out_nb.shape[1]
    p = pos[a]
    b = t[_w(p + 1, n)]
    # 2-opt, a before the reversed segment: new edge a -> y, reverse p+1 .. pos[y]
    for q in range(k):
        y = out_nb[a, q]
        if c[a, y] >= c[a, b]:  # gain criterion: the new edge must be cheaper than a -> b
            break
        j = pos[y]
        if 2 <= _w(j - p, n) <= n - 2 and _reverse_delta(c, t, fwd, rev, p, j) < 0.0:
            _apply_reverse(t, scratch, p, j)
            return 1
    # 2-opt, a first in the reversed segment: new edge a -> d, reverse p .. pos[d]-1
    i = _w(p - 1, n)
    prev = t[i]
    for q in range(k):
        d = out_nb[a, q]
        if c[a, d] >= c[prev, a]:
            break
        j = _w(pos[d] - 1, n)
        if 2 <= _w(j - i, n) <= n - 2 and _reverse_delta(c, t, fwd, rev, i, j) < 0.0:
            _apply_reverse(t, scratch, i, j)
            return 1
    # Or-opt: the segment a .. s_l (1-3 drones) goes between u and w, either way round
    fwd_inner = 0.0
    rev_inner = 0.0
    for length in range(1, 4):
        if length > n - 3:
            break
        s_l = t[_w(p + length - 1, n)]
        if length > 1:
            s_prev = t[_w(p + length - 2, n)]
            fwd_inner += c[s_prev, s_l]
            rev_inner += c[s_l, s_prev]
        after = t[_w(p + length, n)]
        removed = c[prev, a] + c[s_l, after] - c[prev, after]
        for way in range(2 if length > 1 else 1):
            first, last = (a, s_l) if way == 0 else (s_l, a)
            base = (rev_inner - fwd_inner if way == 1 else 0.0) - removed
            for side in range(2):
                for q in range(k):
                    if side == 0:
                        u = in_nb[first, q]
                        if c[u, first] + base >= 0.0:
                            break
                        ru = _w(pos[u] - p, n)
                        if ru < length or (u == prev and way == 0):
                            continue
                        w = after if u == prev else t[_w(pos[u] + 1, n)]
                    else:
                        w = out_nb[last, q]
                        if c[last, w] + base >= 0.0:
                            break
                        rw = _w(pos[w] - p, n)
                        if rw < length or (w == after and way == 0):
                            continue
                        u = prev if w == after else t[_w(pos[w] - 1, n)]
                    if c[u, first] + c[last, w] - c[u, w] + base < 0.0:
                        # rotate so that the segment follows prev: prev, seg, rest .. u, w ..
                        rp = _w(p - 1, n)
                        ru = _w(pos[u] - rp, n)  # u's offset from prev
                        if ru == 0:  # u is prev: reversed in place
                            _apply_exchange(t, scratch, rp, length, 0, True)
                        else:  # prev, seg, mid (..u), rest  ->  prev, mid, seg, rest
                            _apply_exchange(t, scratch, rp, length, ru - length, way == 1)
                        return 2
    # Or-3opt: a -> b..c -> d..e -> f  becomes  a -> d..e -> b..c -> f
    for q in range(k):
        d = out_nb[a, q]
        if c[a, d] >= c[a, b]:
            break
        rd = _w(pos[d] - p, n)
        if rd < 2:
            continue
        cc = t[_w(pos[d] - 1, n)]
        gain_ad = c[a, d] - c[a, b] - c[cc, d]
        if gain_ad >= 0.0:
            continue
        for r in range(k):
            e = in_nb[b, r]
            if gain_ad + c[e, b] >= 0.0:
                break
            re = _w(pos[e] - p, n)
            if re < rd:
                continue
            f = t[_w(pos[e] + 1, n)]
            if gain_ad + c[e, b] + c[cc, f] - c[e, f] < 0.0:
                _apply_exchange(t, scratch, p, rd - 1, re - rd + 1, False)
                return 3
    return 0


@_jit
def _descend(
    c: Any,
    out_nb: Any,
    in_nb: Any,
    t: Any,
    pos: Any,
    fwd: Any,
    rev: Any,
    scratch: Any,
    queue: Any,
    queued: Any,
    count: int,
) -> None:
    """Apply improving moves until none starts at a queued drone (``queue[:count]``)."""
    n = t.shape[0]
    old = np.empty(n, dtype=np.int64)
    while count > 0:
        count -= 1
        a = queue[count]
        queued[a] = False
        old[:] = t
        if _improve(c, out_nb, in_nb, t, pos, fwd, rev, scratch, a) == 0:
            continue
        _rebuild(c, t, pos, fwd, rev)
        # re-queue the drones around every cut (edges that are only reversed do not count)
        for p in range(n):
            u = old[p]
            v = old[_w(p + 1, n)]
            if t[_w(pos[u] + 1, n)] != v and t[_w(pos[u] - 1, n)] != v:
                for x in (u, v, t[_w(pos[u] + 1, n)], t[_w(pos[v] - 1, n)]):
                    if not queued[x]:
                        queued[x] = True
                        queue[count] = x
                        count += 1


@_jit
def _next_random(state: Any, bound: int) -> int:
    """SplitMix64 step, reduced below ``bound`` (same stream on every platform)."""
    state[0] = state[0] + np.uint64(0x9E3779B97F4A7C15)
    z = state[0]
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return int(z % np.uint64(bound))


@_jit
def _search(
    c: Any, out_nb: Any, in_nb: Any, starts: Any, kicks: int, window: int, seed: int
) -> Any:
    n = c.shape[0]
    t = np.empty(n, dtype=np.int64)
    pos = np.empty(n, dtype=np.int64)
    fwd = np.empty(n + 1)
    rev = np.empty(n + 1)
    scratch = np.empty(n, dtype=np.int64)
    queue = np.empty(n, dtype=np.int64)
    queued = np.zeros(n, dtype=np.bool_)
    best = starts[0].copy()
    best_cost = np.inf
    for s in range(starts.shape[0]):
        t[:] = starts[s]
        _rebuild(c, t, pos, fwd, rev)
        for x in range(n):
            queue[x] = n - 1 - x
            queued[x] = True
        _descend(c, out_nb, in_nb, t, pos, fwd, rev, scratch, queue, queued, n)
        if fwd[n] < best_cost:
            best_cost = fwd[n]
            best[:] = t
    state = np.empty(1, dtype=np.uint64)
    state[0] = np.uint64(seed)
    span = max(1, min(window, (n - 2) // 2))
    t[:] = best
    for _ in range(kicks):
        # double bridge from position p: p, B (lb), C (lc), rest -> p, C, B, rest
        lb = 1 + _next_random(state, span)
        lc = 1 + _next_random(state, span)
        p = _next_random(state, n)
        _apply_exchange(t, scratch, p, lb, lc, False)
        _rebuild(c, t, pos, fwd, rev)
        count = 0
        for off in (0, 1, lc, lc + 1, lb + lc, lb + lc + 1):
            x = t[off % n]
            if not queued[x]:
                queued[x] = True
                queue[count] = x
                count += 1
        _descend(c, out_nb, in_nb, t, pos, fwd, rev, scratch, queue, queued, count)
        if fwd[n] < best_cost:
            best_cost = fwd[n]
            best[:] = t
        else:
            t[:] = best
    return best


def warm_up() -> None:
    """Compile the kernels now (or load them from the disk cache): seconds when cold."""
    costs = np.array(
        [[np.inf if i == j else float((3 * i + 5 * j) % 7) for j in range(6)] for i in range(6)]
    )
    iterated_local_search(costs, [np.arange(6, dtype=np.int64)], 1)


def neighbour_lists(costs: FloatMatrix, k: int) -> tuple[IntArray, IntArray]:
    """``(out, in)``: each drone's ``k`` cheapest successors / predecessors, cheapest first."""
    k = min(k, costs.shape[0] - 1)
    out_nb = np.argsort(costs, axis=1, kind="stable")[:, :k]
    in_nb = np.argsort(costs, axis=0, kind="stable")[:k, :].T
    return np.ascontiguousarray(out_nb, np.int64), np.ascontiguousarray(in_nb, np.int64)


def iterated_local_search(
    costs: FloatMatrix,
    starts: list[IntArray],
    kicks: int,
    *,
    neighbours: int = 10,
    window: int = 50,
    seed: int = 0x6A9,
) -> IntArray:
    """Best visiting order found: every start descended, then ``kicks`` kicks of the best.

    ``costs`` must be integer-valued (exact sums; see the module docstring), diagonal ignored.
    """
    n = costs.shape[0]
    if n < 5:  # no move exists: the cheapest start
        return min(starts, key=lambda s: float(costs[s, np.roll(s, -1)].sum()))
    c = np.ascontiguousarray(costs, np.float64)
    out_nb, in_nb = neighbour_lists(c, neighbours)
    block = np.ascontiguousarray(np.stack(starts), np.int64)
    return cast(IntArray, _search(c, out_nb, in_nb, block, int(kicks), int(window), int(seed)))
