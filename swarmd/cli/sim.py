"""``swarmd sim CONFIG``: simulate the swarm -- every drone's real daemon on one virtual clock."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from swarmd.cli.config_cmd import load_or_report
from swarmd.config.loader import issues_from_validation
from swarmd.runtime.logging import LOG_LEVELS, configure_logging
from swarmd.sim.runner import SimOptions, SimReport, configure, run_simulation


def register(sub: Any) -> None:
    p = sub.add_parser(
        "sim",
        help="simulate the swarm flying its formation and print accuracy metrics",
        description="Run every drone's daemon against simulated vehicles, cameras, servos, UWB and "
        "VIO on one virtual clock, faster than real time and deterministic for a seed: "
        "initialize, take off, fly the formation, land; then print the relative-localization "
        "and formation metrics.",
        epilog="examples:\n  swarmd sim configs/circle4.toml\n"
        "  swarmd sim configs/circle4.toml --speed 2.0 --no-uwb --json\n"
        "  swarmd sim configs/circle4.toml --sweep --plot out/\n"
        "  swarmd sim configs/circle4.toml --log flight.mcap && swarmd replay flight.mcap",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("config", help="swarm config TOML")
    p.add_argument("--speed", type=float, help="formation speed, m/s (default: the config's)")
    p.add_argument(
        "--duration",
        type=float,
        help="time at full speed in formation (formation.hold_s), s; a translating formation "
        "(formation.path_length_m > 0) flies its path instead",
    )
    p.add_argument("--vision", choices=["active", "fixed"], help="camera pointing mode")
    p.add_argument("--no-uwb", action="store_true", help="ablation: do not fuse UWB ranges")
    p.add_argument("--no-vision", action="store_true", help="ablation: do not fuse detections")
    p.add_argument("--camera", choices=["geometric", "rendered"], default="geometric")
    p.add_argument("--seed", type=int, default=0, help="random seed (same seed, same result)")
    p.add_argument(
        "--camera-workers",
        type=int,
        default=1,
        help="processes making the camera frames beside the simulation (0: in its process)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--log", type=Path, help="record the flight to an MCAP file")
    p.add_argument("--plot", type=Path, help="write figures (PNG) into this folder")
    p.add_argument("--sweep", action="store_true", help="reproduce the paper's Table II")
    p.add_argument("--seeds", type=int, default=6, help="seeds per sweep cell (default 6)")
    p.add_argument("--workers", type=int, default=2, help="sweep worker processes")
    p.add_argument(
        "--log-level", choices=LOG_LEVELS, default="error", help="daemon log level (default error)"
    )
    p.set_defaults(func=_run)


def _options(args: argparse.Namespace) -> SimOptions:
    return SimOptions(
        speed_mps=args.speed,
        hold_s=args.duration,
        vision=args.vision,
        use_uwb=not args.no_uwb,
        use_vision=not args.no_vision,
        camera=args.camera,
        seed=args.seed,
        log_path=args.log,
        camera_workers=args.camera_workers,
    )


def _summary(r: SimReport) -> str:
    m = r.metrics
    o = r.options

    def f(key: str, fmt: str = ".3f") -> str:
        v = m.get(key)
        return "n/a" if v is None else format(v, fmt)

    lines = [
        f"simulated {r.sim_seconds:.1f} s in {r.wall_seconds:.1f} s wall "
        f"({r.sim_seconds / max(r.wall_seconds, 1e-9):.1f}x real time); mission "
        + ("completed" if r.completed else "DID NOT COMPLETE"),
        f"formation at {o['speed_mps']} m/s, vision {o['vision']}, uwb {'on' if o['use_uwb'] else 'off'}, "
        f"detections {'on' if o['use_vision'] else 'off'}, {o['camera']} camera, seed {o['seed']}",
        "",
        f"{'metric':<34} {'value':>10}",
        f"{'relative position RMSE x / y (m)':<34} {f('rmse_x'):>5} / {f('rmse_y')}",
        f"{'relative position STD x / y (m)':<34} {f('std_x'):>5} / {f('std_y')}",
        f"{'formation angle error mean (deg)':<34} {f('angle_error_deg_mean', '.2f'):>10}",
        f"{'formation angle error max (deg)':<34} {f('angle_error_deg_max', '.2f'):>10}",
        f"{'tracking RMS in hold (m)':<34} {f('tracking_rms_m'):>10}",
        f"{'minimum separation (m)':<34} {f('min_separation_m'):>10}",
        f"{'detection fraction':<34} {f('detection_fraction', '.2f'):>10}",
    ]
    if r.faults:
        lines += ["", "task faults:", *[f"  {x}" for x in r.faults]]
    if not r.completed:  # where each drone ended, and why it got there
        lines += ["", "final phases:"]
        for i, history in enumerate(r.phases):
            t, phase, reason = history[-1] if history else (0.0, "idle", "never left idle")
            lines.append(f"  drone {i}: {phase} since {t:.1f} s ({reason})")
    return "\n".join(lines)


def _run(args: argparse.Namespace) -> int:
    cfg = load_or_report(args.config)
    if cfg is None:
        return 2
    configure_logging(fmt="console" if sys.stderr.isatty() else "json", level=args.log_level)
    opts = _options(args)
    try:
        configure(cfg, opts)  # what the options make of the config, checked before any run
    except ValidationError as exc:
        for issue in issues_from_validation(exc):
            print(f"{args.config} with these options: {issue}", file=sys.stderr)
        return 2
    if args.duration is not None and cfg.formation.path_length_m > 0:
        print(
            f"note: --duration has no effect on {args.config}: its formation translates "
            f"{cfg.formation.path_length_m:g} m (formation.path_length_m) instead of holding",
            file=sys.stderr,
        )
    if args.log is not None and not Path(args.log).resolve().parent.is_dir():
        print(f"--log {args.log}: no such directory", file=sys.stderr)
        return 2
    if args.sweep:
        from swarmd.sim.sweep import aggregate, format_table, progress_bar, run_sweep

        results = run_sweep(
            cfg, opts, seeds=range(args.seeds), workers=args.workers, progress=progress_bar
        )
        table = aggregate(results)
        if args.json:
            print(json.dumps({"table": table}, indent=2))
        else:
            print(format_table(table))
        if args.plot is not None:
            from swarmd.sim.plots import sweep_figures

            for path in sweep_figures(results, args.plot):
                print(f"wrote {path}", file=sys.stderr)
        return 0 if all(r["completed"] for _, r in results) else 1
    report = run_simulation(cfg, opts, trace=args.plot is not None)
    if args.json:
        print(json.dumps(report.as_json(), indent=2))
    else:
        print(_summary(report))
    if args.plot is not None:
        from swarmd.sim.plots import flight_figures

        for path in flight_figures(report, args.plot):
            print(f"wrote {path}", file=sys.stderr)
    return 0 if report.completed else 1
