"""``swarmd bench sim``: how much faster than real time the simulator flies the paper's swarm.

Runs the full mission (initialization, take-off, formation, landing) of ``configs/circle4.toml``
-- or the given config -- with the hold time chosen so that about ``--flight`` seconds are
simulated, and reports simulated seconds per wall second and per CPU second (the simulator's
process and its camera workers; the CPU figure is what a loaded machine distorts least), and
where the CPU goes: each daemon task's CPU (the supervisor meters every task step) in ms per
drone per simulated second. The simulated drivers run inside those tasks; the simulated
camera's own share (projection or rendering, and for geometric frames the PnP of the markers
it reports; made in a worker process, counted for the camera task) is given apart.
``without_camera_model_x`` bounds the speed: what it would be if nothing but the daemon tasks
ran and the simulated camera in them cost nothing (the other simulated drivers -- VIO, UWB,
servo -- are still counted).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

from swarmd.bench import cpu_seconds
from swarmd.config import load_config
from swarmd.runtime.logging import configure_logging
from swarmd.sim.runner import SimOptions, run_simulation

NAME = "sim"
HELP = "simulator speed: simulated seconds per wall/CPU second (4 drones, 60 s)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, default=Path("configs/circle4.toml"))
    parser.add_argument("--flight", type=float, default=60.0, help="simulated seconds to aim for")
    parser.add_argument("--camera", choices=["geometric", "rendered", "both"], default="both")
    parser.add_argument("--json", action="store_true")


def run(args: argparse.Namespace) -> int:
    configure_logging(fmt="json", level="critical")
    cfg = load_config(args.config)
    cameras = ["geometric", "rendered"] if args.camera == "both" else [args.camera]
    rows: list[dict[str, Any]] = []
    for camera in cameras:
        # the mission around the hold takes ~24 s; the rest of --flight is spent in formation
        hold = max(1.0, args.flight - 24.0)
        cpu0, wall0 = cpu_seconds(), time.perf_counter()
        opts = SimOptions(hold_s=hold, camera=camera, seed=0, camera_workers=1)  # type: ignore[arg-type]
        report = run_simulation(cfg, opts)
        cpu, wall = cpu_seconds() - cpu0, time.perf_counter() - wall0
        per_drone_s = report.sim_seconds * cfg.n_drones
        tasks_ms = {k: 1e3 * v / per_drone_s for k, v in report.task_cpu_s.items()}
        camera_ms = 1e3 * report.camera_model_cpu_s / per_drone_s
        rest_ms = sum(tasks_ms.values()) - camera_ms
        rows.append(
            {
                "camera": camera,
                "drones": cfg.n_drones,
                "sim_s": round(report.sim_seconds, 1),
                "wall_s": round(wall, 2),
                "cpu_s": round(cpu, 2),
                "x_real_time_wall": round(report.sim_seconds / wall, 2),
                "x_real_time_cpu": round(report.sim_seconds / cpu, 2),
                "completed": report.completed,
                "task_cpu_ms_per_drone_s": {k: round(v, 2) for k, v in tasks_ms.items()},
                "camera_model_ms_per_drone_s": round(camera_ms, 2),
                "without_camera_model_x": round(1e3 / (cfg.n_drones * max(rest_ms, 1e-9)), 2),
            }
        )
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    print(
        f"{'camera':<10} {'drones':>6} {'sim s':>7} {'wall s':>7} {'cpu s':>7} {'x wall':>7} {'x cpu':>7}"
    )
    for r in rows:
        print(
            f"{r['camera']:<10} {r['drones']:>6} {r['sim_s']:>7} {r['wall_s']:>7} {r['cpu_s']:>7} "
            f"{r['x_real_time_wall']:>7} {r['x_real_time_cpu']:>7}"
        )
    for r in rows:
        tasks = sorted(r["task_cpu_ms_per_drone_s"].items(), key=lambda kv: -kv[1])
        total = sum(v for _, v in tasks)
        print(f"\n{r['camera']}: CPU ms per drone per simulated second, by daemon task")
        for name, ms in tasks:
            print(f"  {name:<18} {ms:7.2f}")
        print(f"  {'all tasks':<18} {total:7.2f}")
        print(f"  of which the simulated camera {r['camera_model_ms_per_drone_s']:.2f}")
        print(
            "  the daemon tasks without the simulated camera allow at most "
            f"{r['without_camera_model_x']}x real time"
        )
    return 0
