"""``swarmd bench soak``: a long simulated formation flight with faults injected at random.

The 4-drone circle flies for ``--minutes`` of simulated time (the issue's soak is 120) while a
recoverable fault starts every 30-90 s: camera blackouts, UWB outlier bursts, 50 % radio loss
on one drone, corrupted servo replies, a 0.5 m VIO jump. Reported: process memory (RSS) after
the first ten minutes and at the end, task faults (must stay 0), separation, and the relative
error per ten-minute window (must stay flat).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import resource
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from swarmd.bench import cpu_seconds
from swarmd.config import load_config
from swarmd.runtime.logging import configure_logging
from swarmd.sim.faults import Fault, formation_t0
from swarmd.sim.runner import SimOptions, Simulation

NAME = "soak"
HELP = "long simulated flight with random faults: memory, task deaths, metric drift"

_KINDS = ("camera_blackout", "uwb_outliers", "radio_loss", "servo_corrupt", "vio_jump")


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * resource.getpagesize() / 2**20


@dataclass
class RandomFaults:
    """Starts a random recoverable fault every 30-90 s of simulated time."""

    seed: int
    window_s: float = 600.0
    log: list[str] = field(default_factory=list)
    windows: list[dict[str, float]] = field(default_factory=list)
    rss_mb: list[tuple[float, float]] = field(default_factory=list)

    def prepare(self, sim: Simulation) -> None:
        return None

    def hook(self, sim: Simulation) -> Callable[[float], None]:
        rng = np.random.default_rng(self.seed)
        state: dict[str, Any] = {"next": 60.0, "active": None, "window_t": None, "window_n": 0}

        def step(now: float) -> None:
            active: Callable[[float], None] | None = state["active"]
            if active is not None:
                active(now)
            if sim.drones and sim.drones[0].runtime.flight.formation is not None:
                wt = state["window_t"]
                if wt is None:
                    state["window_t"] = now
                elif now - wt >= self.window_s:
                    self._window(sim, now, state)
            if (
                now < state["next"]
                or not sim.drones
                or sim.drones[0].runtime.flight.phase.value != "formation"
            ):
                return
            state["next"] = now + float(rng.uniform(30.0, 90.0))
            kind = _KINDS[int(rng.integers(len(_KINDS)))]
            drone = int(rng.integers(sim.cfg.n_drones))
            if kind == "servo_corrupt":
                sim.drones[drone].servo.corrupt_replies += 5
                self.log.append(f"{now:8.1f} s servo replies corrupted on drone {drone}")
                return
            fault = {
                "camera_blackout": Fault(
                    "camera_blackout", tuple(range(sim.cfg.n_drones)), at_s=-1e9, for_s=3.0
                ),
                "uwb_outliers": Fault(
                    "uwb_outliers",
                    tuple(range(sim.cfg.n_drones)),
                    at_s=-1e9,
                    for_s=2.0,
                    magnitude=0.3,
                ),
                "radio_loss": Fault("radio_loss", (drone,), at_s=-1e9, for_s=5.0, magnitude=0.5),
                "vio_jump": Fault("vio_jump", (drone,), at_s=-1e9, for_s=1.0, magnitude=0.5),
            }[kind]
            fault.at_s = now - (formation_t0(sim) or 0.0)
            state["active"] = fault.hook(sim)
            self.log.append(f"{now:8.1f} s {kind} on {fault.drones}")

        return step

    def _window(self, sim: Simulation, now: float, state: dict[str, Any]) -> None:
        e = sim.metrics.errors
        angle = sim.metrics.formation.angle if sim.metrics.formation is not None else None
        n0 = state.get("n0", 0)
        q0 = state.get("q0", np.zeros(2))
        a0 = state.get("a0", (0, 0.0))
        n = e.n - n0
        if n > 0:
            rmse = np.sqrt((e.sum_sq_ne - q0) / n)
            window: dict[str, float] = {
                "t_s": round(now, 1),
                "rmse_x": float(rmse[0]),
                "rmse_y": float(rmse[1]),
                "samples": n,
            }
            if angle is not None and angle.count > a0[0]:
                window["angle_error_deg_mean"] = (angle.total_abs - a0[1]) / (angle.count - a0[0])
            frames = frame_spread_drift_m(sim)
            if frames is not None:
                window["frame_spread_m"], window["frame_drift_m"] = frames
            self.windows.append(window)
        a_now = (angle.count, angle.total_abs) if angle is not None else (0, 0.0)
        state.update(n0=e.n, q0=e.sum_sq_ne.copy(), a0=a_now, window_t=now)
        self.rss_mb.append((now, _rss_mb()))


def frame_errors_ne(sim: Simulation) -> NDArray[np.float64] | None:
    """``(N, 2)``: each drone's common-frame position minus its true position, North/East,
    metres (truth-based). ``None`` until every drone has a frame and a VIO sample."""
    errors = []
    for i, drone in enumerate(sim.drones):
        frame, vio = drone.runtime.state.frame.value(), drone.runtime.state.vio.value()
        if frame is None or vio is None:
            return None
        errors.append(frame.to_common(vio.pos_ned)[:2] - sim.world.state(i).pos_ned[:2])
    return np.asarray(errors)


def frame_spread_drift_m(sim: Simulation) -> tuple[float, float] | None:
    """How far the drones' common frames disagree, and how far their mean is from the world,
    right now, horizontally, metres (from :func:`frame_errors_ne`). The spread is the largest
    distance of one drone's error from the mean error (0 when every frame is the same translate
    of the world); the drift is the mean error's norm (the formation is flown that far from
    where the configuration puts it: no GPS corrects it, the frame consensus must not add to
    it). ``None`` until every drone has a frame."""
    e = frame_errors_ne(sim)
    if e is None:
        return None
    mean = e.mean(axis=0)
    return float(np.linalg.norm(e - mean, axis=1).max()), float(np.linalg.norm(mean))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, default=Path("configs/circle4.toml"))
    parser.add_argument("--minutes", type=float, default=120.0, help="simulated formation time")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--window-minutes", type=float, default=10.0, help="metrics window")
    parser.add_argument("--json", action="store_true")


def run(args: argparse.Namespace) -> int:
    configure_logging(fmt="json", level="critical")
    cfg = load_config(args.config)
    faults = RandomFaults(args.seed, window_s=args.window_minutes * 60.0)
    opts = SimOptions(
        hold_s=args.minutes * 60.0,
        seed=args.seed,
        faults=(faults,),
        max_sim_s=args.minutes * 60.0 + 120.0,
        camera_workers=1,
    )
    sim = Simulation(cfg, opts)
    wall0, cpu0 = time.perf_counter(), cpu_seconds()
    report = asyncio.run(sim.run())
    out = {
        "sim_minutes": round(report.sim_seconds / 60.0, 1),
        "wall_minutes": round((time.perf_counter() - wall0) / 60.0, 1),
        "cpu_minutes": round((cpu_seconds() - cpu0) / 60.0, 1),  # with the camera worker
        "completed": report.completed,
        "task_faults": report.faults,
        "faults_injected": len(faults.log),
        "min_separation_m": report.metrics["min_separation_m"],
        "angle_error_deg_mean": report.metrics["angle_error_deg_mean"],
        "rmse_x": report.metrics["rmse_x"],
        "rmse_y": report.metrics["rmse_y"],
        "windows": faults.windows,
        "rss_mb": [(round(t, 1), round(m, 1)) for t, m in faults.rss_mb],
        "rss_end_mb": round(_rss_mb(), 1),
    }
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for k, v in out.items():
            if k not in ("windows", "rss_mb"):
                print(f"{k:<22} {v}")
        print("window  rmse_x  rmse_y  rss_mb")
        for w, (_, m) in zip(out["windows"], out["rss_mb"], strict=False):
            print(f"{w['t_s']:>6.0f}  {w['rmse_x']:.3f}   {w['rmse_y']:.3f}   {m:.1f}")
    return 0 if report.completed and not report.faults else 1
