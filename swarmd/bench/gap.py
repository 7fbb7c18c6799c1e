"""``swarmd bench gap``: attention-planning time against the paper's exhaustive enumeration.

For each swarm size and formation, ``plan_attention`` is timed (median of ``--repeat`` runs on
each of the instances, after one warm-up call that also builds the per-N index tables) beside:

* the brute-force enumeration of all ``(N-1)!`` cycles (vectorised numpy, as the paper's MATLAB
  does it) for ``N <= --brute-max`` (default 10), in the same run, with the speed-up ratio;
* the Held-Karp solve itself for ``N <= --exact-max`` (default 18), which is how the exact /
  heuristic switch (``EXACT_MAX_N``) was chosen;
* for heuristic rows, the cost against a reference tour: LKH-3 (``elkai`` package, 10 runs; a
  bench-only tool, ``pip install elkai``) when installed, else the best of 2 long iterated local
  searches (16 starts, ``20 N`` kicks each).

Formations: ``circle`` (neighbours 1 m apart, 1 m/s tangential), ``grid`` (1 m spacing,
``ceil(sqrt N)`` columns, translating at 1 m/s) and ``random`` (uniform in a square of side
``2 sqrt(N)`` m, common 1 m/s plus 0.3 m/s noise per drone; seeded).
"""

from __future__ import annotations

import argparse
import functools
import importlib
import itertools
import json
import math
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from swarmd.planning import EXACT_MAX_N, edge_costs, plan_attention, plan_cost, tour_search
from swarmd.planning import heuristic as gap_heuristic
from swarmd.planning.costs import quantise, tour_to_targets

NAME = "gap"
HELP = "graph-based attention planning time vs the paper's enumeration (N = 4..100)"
SIZES = (4, 6, 8, 10, 12, 16, 17, 18, 20, 50, 100)
PAPER_MS = {4: 0.4, 6: 1.0, 8: 24.0, 10: 1655.3}
TARGET_MS = {10: 1.0, 16: 50.0, 100: 50.0}

FloatArray = NDArray[np.float64]


def _sizes(text: str) -> tuple[int, ...]:
    """``--sizes 4,10,16``: swarm sizes of at least 2."""
    try:
        sizes = tuple(int(s) for s in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"not comma-separated integers: {text!r}") from None
    if any(n < 2 for n in sizes):
        raise argparse.ArgumentTypeError(f"a swarm has at least 2 drones, got {text}")
    return sizes


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--sizes",
        type=_sizes,
        default=SIZES,
        help="comma-separated swarm sizes N >= 2 (default: %(default)s)",
    )
    parser.add_argument("--repeat", type=int, default=21, help="timed runs per instance")
    parser.add_argument("--instances", type=int, default=3, help="random instances per N")
    parser.add_argument("--brute-max", type=int, default=10, help="largest N enumerated")
    parser.add_argument("--exact-max", type=int, default=18, help="largest N timed exactly")
    parser.add_argument(
        "--reference",
        choices=("auto", "lkh", "ils", "none"),
        default="auto",
        help="reference tours for heuristic rows (auto: LKH-3 via elkai if installed, else ILS)",
    )
    parser.add_argument("--seed", type=int, default=2024, help="seed of the random formations")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")


def circle_formation(
    n: int, chord_m: float = 1.0, speed: float = 1.0
) -> tuple[FloatArray, FloatArray]:
    radius = chord_m / (2.0 * math.sin(math.pi / n))
    th = 2.0 * math.pi * np.arange(n) / n
    pos = np.stack([radius * np.cos(th), radius * np.sin(th), np.full(n, -1.5)], axis=1)
    vel = speed * np.stack([-np.sin(th), np.cos(th), np.zeros(n)], axis=1)
    return pos, vel


def grid_formation(n: int, spacing_m: float = 1.0) -> tuple[FloatArray, FloatArray]:
    """``ceil(sqrt n)`` columns, rows filled in order, translating North at 1 m/s."""
    cols = math.ceil(math.sqrt(n))
    k = np.arange(n)
    pos = np.stack([(k % cols) * spacing_m, (k // cols) * spacing_m, np.full(n, -1.5)], axis=1)
    return pos, np.tile([1.0, 0.0, 0.0], (n, 1))


def random_formation(rng: np.random.Generator, n: int) -> tuple[FloatArray, FloatArray]:
    side = 2.0 * math.sqrt(n)
    pos = np.c_[rng.uniform(0.0, side, (n, 2)), rng.normal(-1.5, 0.1, n)]
    vel = np.array([1.0, 0.0, 0.0]) + rng.normal(0.0, 0.3, (n, 3)) * np.array([1.0, 1.0, 0.0])
    return pos, vel


def brute_force(pos: FloatArray, vel: FloatArray) -> float:
    """Exhaustive minimum over all (N-1)! cycles from drone 0 (the paper's method)."""
    costs = edge_costs(pos, vel, 1.0, 1.0)
    n = len(pos)
    best = math.inf
    perms = itertools.permutations(range(1, n))
    chunk = 50_000
    while True:
        block = np.array(list(itertools.islice(perms, chunk)), dtype=np.int64)
        if block.size == 0:
            return best
        tours = np.concatenate([np.zeros((len(block), 1), np.int64), block], axis=1)
        total = costs[tours, np.roll(tours, -1, axis=1)].sum(axis=1)
        best = min(best, float(total.min()))


def _median_ms(fn: Callable[[], Any], repeat: int) -> list[float]:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return times


def _lkh_tour(costs: FloatArray) -> tuple[int, ...] | None:
    try:
        elkai = importlib.import_module("elkai")
    except ImportError:
        return None
    off = np.isfinite(costs)
    shifted = costs - costs[off].min()
    shifted[~off] = 0.0
    scaled = np.rint(shifted / max(float(shifted.max()), 1e-300) * 1e6).astype(np.int64)
    tour = elkai.DistanceMatrix(scaled.tolist()).solve_tsp(runs=10)[:-1]
    return tour_to_targets([int(t) for t in tour])


def _ils_tour(costs: FloatArray) -> tuple[int, ...]:
    rounded, _ = quantise(costs)
    _, succ = gap_heuristic.assignment_bound(rounded)
    n = len(costs)
    starts = [gap_heuristic._tour_from_succ(gap_heuristic.patch_cycles(rounded, succ))]
    starts += [
        gap_heuristic.nearest_neighbour_tour(rounded, s) for s in range(0, n, max(1, n // 16))
    ]
    best: tuple[int, ...] | None = None
    for seed in range(2):
        tour = tour_search.iterated_local_search(rounded, starts, 20 * n, seed=1000 + seed)
        targets = tour_to_targets(tour.tolist())
        if best is None or plan_cost(costs, targets) < plan_cost(costs, best):
            best = targets
    assert best is not None
    return best


def _reference(costs: FloatArray, mode: str) -> tuple[str, tuple[int, ...]] | None:
    if mode in ("auto", "lkh"):
        tour = _lkh_tour(costs)
        if tour is not None:
            return "LKH-3", tour
        if mode == "lkh":
            raise SystemExit("--reference lkh needs the elkai package (pip install elkai)")
    if mode in ("auto", "ils"):
        return "long ILS", _ils_tour(costs)
    return None


def measure(args: argparse.Namespace) -> list[dict[str, Any]]:
    rng = np.random.default_rng(args.seed)
    rows = []
    for n in args.sizes:
        for kind in ("circle", "grid", "random"):
            if kind == "circle":
                instances = [circle_formation(n)]
            elif kind == "grid":
                instances = [grid_formation(n)]
            else:
                instances = [random_formation(rng, n) for _ in range(args.instances)]
            times: list[float] = []
            exact_times: list[float] = []
            brute_times: list[float] = []
            optimal = 0
            worst_gap: float | None = None
            ref_name = None
            for pos, vel in instances:
                plan = plan_attention(pos, vel)  # warm-up (per-N tables)
                times += _median_ms(functools.partial(plan_attention, pos, vel), args.repeat)
                optimal += plan.optimal
                method = plan.method
                if n <= args.exact_max and plan.method != "held-karp":
                    plan_attention(pos, vel, method="exact")
                    exact_times += _median_ms(
                        functools.partial(plan_attention, pos, vel, method="exact"),
                        max(3, args.repeat // 7),
                    )
                if n <= args.brute_max:
                    reps = 3 if n >= 10 else args.repeat
                    brute_times += _median_ms(functools.partial(brute_force, pos, vel), reps)
                    assert math.isclose(
                        brute_force(pos, vel), plan.cost, rel_tol=1e-9, abs_tol=1e-9
                    )
                if not plan.optimal and args.reference != "none":
                    costs = edge_costs(pos, vel, 1.0, 1.0)
                    ref = _reference(costs, args.reference)
                    if ref is not None:
                        ref_name, tour = ref
                        best = min(plan_cost(costs, tour), plan.cost)
                        gap = (plan.cost - best) / abs(best) * 100.0
                        worst_gap = gap if worst_gap is None else max(worst_gap, gap)
            med = statistics.median(times)
            row: dict[str, Any] = {
                "n": n,
                "formation": kind,
                "method": method,
                "median_ms": med,
                "optimal": f"{optimal}/{len(instances)}",
                "held_karp_ms": statistics.median(exact_times) if exact_times else None,
                "brute_ms": statistics.median(brute_times) if brute_times else None,
                "paper_ms": PAPER_MS.get(n),
                "target_ms": TARGET_MS.get(n),
                "reference": ref_name,
                "gap_to_reference_pct": worst_gap,
            }
            if row["method"] == "held-karp":
                row["held_karp_ms"] = med
            rows.append(row)
    return rows


def _fmt(value: float | None, spec: str = ".3f") -> str:
    return "-" if value is None else format(value, spec)


def table(rows: list[dict[str, Any]]) -> str:
    head = (
        f"{'N':>4} {'formation':<9} {'method':<10} {'median ms':>10} {'optimal':>7} "
        f"{'HK ms':>9} {'brute ms':>10} {'speed-up':>9} {'paper ms':>9} {'target':>7} "
        f"{'vs ref':>8}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        speedup = r["brute_ms"] / r["median_ms"] if r["brute_ms"] else None
        ref = "-" if r["gap_to_reference_pct"] is None else f"{r['gap_to_reference_pct']:+.2f}%"
        lines.append(
            f"{r['n']:>4} {r['formation']:<9} {r['method']:<10} {r['median_ms']:>10.3f} "
            f"{r['optimal']:>7} {_fmt(r['held_karp_ms']):>9} {_fmt(r['brute_ms']):>10} "
            f"{_fmt(speedup, '.1f') + ('x' if speedup else ''):>9} {_fmt(r['paper_ms'], '.1f'):>9} "
            f"{_fmt(r['target_ms'], '.0f'):>7} {ref:>8}"
        )
    refs = sorted({r["reference"] for r in rows if r["reference"]})
    lines += [
        "",
        f"exact up to N = {EXACT_MAX_N} (Held-Karp, proven optimal), heuristic above; "
        "HK ms: Held-Karp forced; brute: all (N-1)! cycles; paper: MATLAB enumeration.",
        "vs ref: worst heuristic cost above the reference tour"
        + (f" ({', '.join(refs)})" if refs else "")
        + "; '-' where every plan was proven optimal.",
    ]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    rows = measure(args)
    print(json.dumps(rows, indent=2) if args.json else table(rows))
    return 0
