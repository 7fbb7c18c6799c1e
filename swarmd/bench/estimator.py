"""``swarmd bench estimator``: update time of the fusion estimator, and its accuracy (Table II).

Timing: one drone's :meth:`RelativeEstimator.update` on a synthetic circular formation of N drones
where every block is present every frame (own and peer detections of every neighbour, UWB, VIO,
motion prior), after a 2 s static initialization. Targets: median <= 1 ms for N = 4 and <= 5 ms
for N = 16.

Solver: the batched Gauss-Newton of :mod:`swarmd.estimation.residuals` on one frame's blocks
against ``scipy.optimize.least_squares`` (analytic Jacobian, Huber loss) solving the same rows one
by one -- the reason the estimator carries its own solver.

Accuracy: the paper's experiment on :mod:`swarmd.estimation.synthetic` -- 4 drones on a 1 m
circle at each speed, detection noise 2 % of the distance, UWB sigma 0.1 m with 5 % NLOS outliers,
VIO drift 1 % of the distance, 40 ms camera and 40 ms radio latency (detections stamped with
their capture time) -- every drone running its own estimator; RMSE per axis over all
ordered pairs and the whole flight phase, for the columns of the paper's Table II: Proposed (all
sensors, active camera aimed at the next drone), Without UWB, Without Active Vision (no
detections), Fixed Vision (camera fixed to the body, looking North). Targets: Proposed <= 0.05 m
per axis; initialization error <= 0.05 m after the 2 s static window.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from dataclasses import replace
from typing import Any

import numpy as np
import scipy.optimize

from swarmd.estimation import EstimatorConfig, RelativeEstimator, prepare
from swarmd.estimation.residuals import BlockStack, solve
from swarmd.estimation.synthetic import CircleScenario, circle_flight, evaluate
from swarmd.runtime.logging import configure_logging

NAME = "estimator"
HELP = "relative-localization update time (N=4 <= 1 ms, N=16 <= 5 ms) and accuracy (Table II)"
TARGETS_MS = {4: 1.0, 16: 5.0}
RMSE_TARGET_M = 0.05
COLUMNS = ("Proposed", "Without UWB", "Without Active Vision", "Fixed Vision")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--drones", type=int, nargs="+", default=[4, 8, 16], help="swarm sizes to time"
    )
    parser.add_argument("--timing-s", type=float, default=20.0, help="timed flight length, s")
    parser.add_argument(
        "--speeds", type=float, nargs="+", default=[0.5, 1.0, 1.5, 2.0], help="circle speeds, m/s"
    )
    parser.add_argument("--flight-s", type=float, default=20.0, help="accuracy flight length, s")
    parser.add_argument("--seed", type=int, default=1, help="noise seed of the synthetic flights")
    parser.add_argument(
        "--camera-latency-ms", type=float, default=40.0, help="capture -> own detection, ms"
    )
    parser.add_argument(
        "--radio-latency-ms", type=float, default=40.0, help="peer detection radio delay, ms"
    )
    parser.add_argument(
        "--solver-repeats", type=int, default=200, help="frames in the solver comparison"
    )
    parser.add_argument("--no-timing", action="store_true", help="skip the timing rows")
    parser.add_argument("--no-accuracy", action="store_true", help="skip the accuracy table")
    parser.add_argument("--json", action="store_true", help="print JSON instead of tables")
    parser.add_argument(
        "--log-level", default="error", help="log level of the estimator's events (stderr)"
    )


def _timing_row(n: int, flight_s: float) -> dict[str, Any]:
    radius = max(1.0, 0.19 * n)  # neighbours >= 1.1 m apart, all within camera range
    sc = CircleScenario(
        n_drones=n,
        radius_m=radius,
        speed_mps=1.0,
        flight_s=flight_s,
        camera="omni",
        camera_rate_hz=50.0,
        uwb_rate_hz=50.0,
        detection_prob=1.0,
        max_detection_m=7.9,
        uwb_outlier_prob=0.0,
        seed=n,
    )
    flight = circle_flight(sc)
    est = RelativeEstimator(self_index=0, n_drones=n)
    window = flight.inputs[0][: flight.n_static]
    start = time.perf_counter()
    est.initialize(window)
    init_ms = (time.perf_counter() - start) * 1e3
    times_ms = []
    all_blocks = 0
    for inp in flight.inputs[0][flight.n_static :]:
        start = time.perf_counter()
        est.update(inp)
        times_ms.append((time.perf_counter() - start) * 1e3)
        all_blocks += sum(len(est.quality(j).blocks_used) == 5 for j in range(1, n))
    times_ms.sort()
    median = statistics.median(times_ms)
    target = TARGETS_MS.get(n)
    return {
        "drones": n,
        "neighbours": n - 1,
        "updates": len(times_ms),
        "all_blocks_fraction": all_blocks / (len(times_ms) * (n - 1)),
        "median_ms": median,
        "p90_ms": times_ms[int(0.9 * (len(times_ms) - 1))],
        "p99_ms": times_ms[int(0.99 * (len(times_ms) - 1))],
        "max_ms": times_ms[-1],
        "init_ms": init_ms,
        "init_frames": len(window),
        "target_ms": target,
        "meets_target": None if target is None else median <= target,
    }


def _solver_stack(m: int, rng: np.random.Generator) -> tuple[np.ndarray, BlockStack]:
    """A typical frame: m rows with detections both ways, VIO, prior and one range."""
    truth = rng.uniform(-3.0, 3.0, (m, 3))
    sign = np.array([-1.0, 1.0, -1.0, -1.0])
    targets = truth[:, None, :] + rng.normal(0.0, 0.03, (m, 4, 3))
    offset = np.where(sign[None, :, None] < 0, targets, -targets)
    inv_var = np.tile(1.0 / np.array([0.04, 0.04, 0.1, 0.012]) ** 2, (m, 1))
    ranges = np.linalg.norm(truth, axis=1)[:, None] + rng.normal(0.0, 0.1, (m, 1))
    stack = BlockStack(
        sign, offset, inv_var, np.array([True, True, False, False]), ranges, np.full((m, 1), 100.0)
    )
    return truth + rng.normal(0.0, 0.02, (m, 3)), stack


def _scipy_solve(x0: np.ndarray, stack: BlockStack, huber_k: float) -> np.ndarray:
    """The same rows solved one by one with scipy.optimize.least_squares (analytic Jacobian)."""
    out = np.empty_like(x0)
    for m in range(x0.shape[0]):
        w_lin = np.sqrt(stack.lin_inv_var[m])
        w_rng = np.sqrt(stack.range_inv_var[m])

        def fun(
            x: np.ndarray, m: int = m, w_lin: np.ndarray = w_lin, w_rng: np.ndarray = w_rng
        ) -> np.ndarray:
            r_lin = (stack.lin_sign[:, None] * x[None, :] + stack.lin_offset[m]) * w_lin[:, None]
            r_rng = (np.linalg.norm(x) - stack.range_m[m]) * w_rng
            return np.concatenate([r_lin.ravel(), r_rng])

        def jac(x: np.ndarray, w_lin: np.ndarray = w_lin, w_rng: np.ndarray = w_rng) -> np.ndarray:
            j_lin = (stack.lin_sign[:, None, None] * np.eye(3)[None]) * w_lin[:, None, None]
            j_rng = (x / np.linalg.norm(x))[None, :] * w_rng[:, None]
            return np.vstack([j_lin.reshape(-1, 3), j_rng])

        res = scipy.optimize.least_squares(
            fun, x0[m], jac=jac, loss="huber", f_scale=huber_k, xtol=1e-6, method="trf"
        )
        out[m] = res.x
    return out


def _solver_rows(sizes: list[int], repeats: int) -> list[dict[str, Any]]:
    rng = np.random.default_rng(0)
    cfg = EstimatorConfig()
    rows = []
    for n in sizes:
        ours, theirs = [], []
        for _ in range(repeats):
            x0, stack = _solver_stack(n - 1, rng)
            start = time.perf_counter()
            solve(
                x0,
                stack,
                huber_k=cfg.huber_k,
                max_iterations=cfg.max_iterations,
                tolerance_m=cfg.tolerance_m,
            )
            ours.append((time.perf_counter() - start) * 1e3)
            start = time.perf_counter()
            _scipy_solve(x0, stack, cfg.huber_k)
            theirs.append((time.perf_counter() - start) * 1e3)
        rows.append(
            {
                "drones": n,
                "batched_gauss_newton_median_ms": statistics.median(ours),
                "scipy_least_squares_median_ms": statistics.median(theirs),
            }
        )
    return rows


def _accuracy_rows(args: argparse.Namespace) -> list[dict[str, Any]]:
    rows = []
    for speed in args.speeds:
        sc = CircleScenario(
            speed_mps=speed,
            flight_s=args.flight_s,
            seed=args.seed,
            camera_latency_s=args.camera_latency_ms / 1e3,
            radio_latency_s=args.radio_latency_ms / 1e3,
        )
        active = circle_flight(sc)
        fixed = circle_flight(replace(sc, camera="fixed"))
        runs = {
            "Proposed": evaluate(active, EstimatorConfig()),
            "Without UWB": evaluate(active, EstimatorConfig(use_uwb=False)),
            "Without Active Vision": evaluate(active, EstimatorConfig(use_vision=False)),
            "Fixed Vision": evaluate(fixed, EstimatorConfig()),
        }
        rows.append(
            {
                "speed_mps": speed,
                "rmse_m": {c: dict(zip("xyz", runs[c].rmse_axis_m, strict=True)) for c in COLUMNS},
                "max_error_m": {c: runs[c].max_error_m for c in COLUMNS},
                "detection_fraction": {
                    "active": runs["Proposed"].detection_fraction,
                    "fixed": runs["Fixed Vision"].detection_fraction,
                },
                "init_error_max_m": runs["Proposed"].init_error_max_m,
                "meets_target": max(runs["Proposed"].rmse_axis_m) <= RMSE_TARGET_M
                and runs["Proposed"].init_error_max_m <= RMSE_TARGET_M,
            }
        )
    return rows


def _print_timing(rows: list[dict[str, Any]]) -> None:
    print("update time, one drone, every block present every frame (50 Hz)")
    head = f"{'drones':>6} {'median':>8} {'p90':>8} {'p99':>8} {'max':>8} {'target':>7} {'ok':>4}"
    head += f"  {'all-blocks':>10} {'init (2 s window)':>18}"
    print(head)
    for r in rows:
        target = "" if r["target_ms"] is None else f"{r['target_ms']:.1f}"
        ok = "" if r["meets_target"] is None else ("yes" if r["meets_target"] else "NO")
        print(
            f"{r['drones']:>6} {r['median_ms']:>6.3f}ms {r['p90_ms']:>6.3f}ms {r['p99_ms']:>6.3f}ms"
            f" {r['max_ms']:>6.2f}ms {target:>7} {ok:>4}  {r['all_blocks_fraction']:>10.0%}"
            f" {r['init_ms']:>15.1f} ms"
        )


def _print_solver(rows: list[dict[str, Any]]) -> None:
    print("\nsolver alone, one frame (detections both ways, VIO, prior, range per neighbour)")
    print(f"{'drones':>6} {'batched GN':>11} {'scipy least_squares':>20} {'speed-up':>9}")
    for r in rows:
        ours = r["batched_gauss_newton_median_ms"]
        theirs = r["scipy_least_squares_median_ms"]
        print(f"{r['drones']:>6} {ours:>9.3f}ms {theirs:>18.3f}ms {theirs / ours:>8.0f}x")


def _print_accuracy(rows: list[dict[str, Any]], args: argparse.Namespace) -> None:
    print("\nrelative position RMSE per axis, m -- synthetic 4-drone circle, R = 1 m (Table II)")
    print(
        f"(all 12 ordered pairs, whole {args.flight_s:g} s flight phase, seed {args.seed};"
        f" latency camera {args.camera_latency_ms:g} ms + radio {args.radio_latency_ms:g} ms)"
    )
    widths = [max(len(c), 8) for c in COLUMNS]
    print(
        f"{'speed':>6} {'axis':>4}  "
        + "  ".join(f"{c:>{w}}" for c, w in zip(COLUMNS, widths, strict=True))
    )
    for r in rows:
        for axis in "xyz":
            cells = "  ".join(
                f"{r['rmse_m'][c][axis]:>{w}.3f}" for c, w in zip(COLUMNS, widths, strict=True)
            )
            print(f"{r['speed_mps']:>6.1f} {axis:>4}  {cells}")
    print(f"\n{'speed':>6}  {'init err max':>12}  {'detected (active/fixed)':>24}  {'ok':>3}")
    for r in rows:
        det = r["detection_fraction"]
        print(
            f"{r['speed_mps']:>6.1f}  {r['init_error_max_m']:>10.3f} m"
            f"  {det['active']:>11.0%} / {det['fixed']:<10.0%}"
            f"  {'yes' if r['meets_target'] else 'NO':>3}"
        )
    print(f"targets: Proposed <= {RMSE_TARGET_M} m per axis, init error <= {RMSE_TARGET_M} m")


def run(args: argparse.Namespace) -> int:
    configure_logging(fmt="console", level=args.log_level)
    prepare()  # the solver kernel is compiled before READY in flight: not part of any timing
    timing = [] if args.no_timing else [_timing_row(n, args.timing_s) for n in args.drones]
    solver = [] if args.no_timing else _solver_rows(args.drones, args.solver_repeats)
    accuracy = [] if args.no_accuracy else _accuracy_rows(args)
    if args.json:
        print(json.dumps({"timing": timing, "solver": solver, "accuracy": accuracy}, indent=2))
    else:
        print(
            "swarmd bench estimator (times are wall clock on a shared, possibly loaded machine)\n"
        )
        if timing:
            _print_timing(timing)
            _print_solver(solver)
        if accuracy:
            _print_accuracy(accuracy, args)
    ok = all(r["meets_target"] is not False for r in timing) and all(
        r["meets_target"] for r in accuracy
    )
    return 0 if ok else 1
