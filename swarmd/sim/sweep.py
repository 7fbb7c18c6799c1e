"""The paper's Table II as a sweep: speeds x {proposed, w/o UWB, w/o active vision, fixed vision}
x seeds, each trial a full simulation, run in parallel worker processes."""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from typing import Any

import numpy as np

from swarmd.config import SwarmConfig
from swarmd.sim.runner import SimOptions, run_simulation

SPEEDS_MPS = (0.5, 1.0, 1.5, 2.0)
VARIANTS: dict[str, dict[str, Any]] = {
    "proposed": {},
    "without_uwb": {"use_uwb": False},
    "without_active_vision": {"use_vision": False},
    "fixed_vision": {"vision": "fixed"},
}
#: Paper, Table II: RMSE (x, y) in metres per speed and variant.
PAPER_RMSE: dict[str, dict[float, tuple[float, float]]] = {
    "proposed": {0.5: (0.060, 0.066), 1.0: (0.059, 0.077), 1.5: (0.055, 0.055), 2.0: (0.071, 0.056)},
    "without_uwb": {0.5: (0.066, 0.083), 1.0: (0.083, 0.091), 1.5: (0.057, 0.060), 2.0: (0.082, 0.070)},
    "without_active_vision": {
        0.5: (0.136, 0.132), 1.0: (0.133, 0.146), 1.5: (0.120, 0.115), 2.0: (0.104, 0.092)
    },
    "fixed_vision": {0.5: (0.096, 0.097), 1.0: (0.106, 0.095), 1.5: (0.114, 0.115), 2.0: (0.151, 0.127)},
}  # fmt: skip


@dataclass(frozen=True)
class Trial:
    variant: str
    speed_mps: float
    seed: int


def _run_trial(args: tuple[dict[str, Any], Trial, SimOptions]) -> tuple[Trial, dict[str, Any]]:
    cfg_data, trial, base = args
    cfg = SwarmConfig.model_validate(cfg_data)
    opts = SimOptions(
        speed_mps=trial.speed_mps,
        hold_s=base.hold_s,
        camera=base.camera,
        seed=trial.seed,
        **VARIANTS[trial.variant],
    )
    report = run_simulation(cfg, opts)
    return trial, report.as_json()


def run_sweep(
    cfg: SwarmConfig,
    base: SimOptions,
    *,
    seeds: Sequence[int] = range(6),
    speeds: Sequence[float] = SPEEDS_MPS,
    variants: Sequence[str] = tuple(VARIANTS),
    workers: int = 2,
    progress: Callable[[int, int], None] | None = None,
) -> list[tuple[Trial, dict[str, Any]]]:
    """Every (variant, speed, seed) trial; results in a stable order."""
    trials = [Trial(v, s, k) for v in variants for s in speeds for k in seeds]
    data = cfg.model_dump(mode="json")
    results: list[tuple[Trial, dict[str, Any]]] = []
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = [pool.submit(_run_trial, (data, t, base)) for t in trials]
        for k, fut in enumerate(as_completed(futures), 1):
            results.append(fut.result())
            if progress is not None:
                progress(k, len(trials))
    order = {t: n for n, t in enumerate(trials)}
    return sorted(results, key=lambda r: order[r[0]])


def progress_bar(done: int, total: int) -> None:
    width = 30
    filled = round(width * done / total)
    sys.stderr.write(f"\r[{'#' * filled}{'.' * (width - filled)}] {done}/{total} trials")
    if done == total:
        sys.stderr.write("\n")
    sys.stderr.flush()


def aggregate(results: Sequence[tuple[Trial, dict[str, Any]]]) -> dict[str, Any]:
    """Mean over seeds per (variant, speed): RMSE/STD per axis, angle error, and the paper's RMSE."""
    table: dict[str, Any] = {}
    for variant in VARIANTS:
        for speed in SPEEDS_MPS:
            rows = [r for t, r in results if t.variant == variant and t.speed_mps == speed]
            if not rows:
                continue

            def mean(key: str, rows: list[dict[str, Any]] = rows) -> float:
                vals = [r[key] for r in rows if r.get(key) is not None and math.isfinite(r[key])]
                return float(np.mean(vals)) if vals else math.nan

            paper = PAPER_RMSE[variant][speed]
            table.setdefault(variant, {})[str(speed)] = {
                "rmse_x": mean("rmse_x"),
                "rmse_y": mean("rmse_y"),
                "std_x": mean("std_x"),
                "std_y": mean("std_y"),
                "angle_error_deg_mean": mean("angle_error_deg_mean"),
                "angle_error_deg_max": mean("angle_error_deg_max"),
                "min_separation_m": min((r["min_separation_m"] or math.inf) for r in rows),
                "detection_fraction": mean("detection_fraction"),
                "completed": sum(bool(r["completed"]) for r in rows),
                "trials": len(rows),
                "paper_rmse_x": paper[0],
                "paper_rmse_y": paper[1],
            }
    return table


def format_table(table: dict[str, Any]) -> str:
    """The sweep as the paper's Table II, ours beside theirs, and the angle error per speed."""
    names = {
        "proposed": "Proposed",
        "without_uwb": "w/o UWB",
        "without_active_vision": "w/o active vision",
        "fixed_vision": "Fixed vision",
    }
    lines = [
        "Relative localization RMSE x / y (m), swarmd simulation vs the paper (Table II)",
        f"{'variant':<18} {'speed':>5}  {'swarmd rmse':>15}  {'swarmd std':>15}  {'paper rmse':>13}  {'done':>5}",
    ]
    for variant, by_speed in table.items():
        for speed, row in by_speed.items():
            lines.append(
                f"{names[variant]:<18} {float(speed):>5.1f}  "
                f"{row['rmse_x']:>7.3f} / {row['rmse_y']:<5.3f}  {row['std_x']:>7.3f} / {row['std_y']:<5.3f}  "
                f"{row['paper_rmse_x']:>5.3f} / {row['paper_rmse_y']:<5.3f}  {row['completed']:>2}/{row['trials']:<2}"
            )
    lines += ["", "Formation angle error (deg) per speed, proposed: mean / max over the hold phase"]
    for speed, row in table.get("proposed", {}).items():
        lines.append(
            f"  {float(speed):.1f} m/s: {row['angle_error_deg_mean']:.2f} / {row['angle_error_deg_max']:.2f}"
            f"   min separation {row['min_separation_m']:.2f} m"
        )
    return "\n".join(lines)
