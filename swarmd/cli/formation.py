"""``swarmd formation preview CONFIG``: the formation reference's phases and per-drone peaks."""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

import numpy as np

from swarmd.cli.config_cmd import load_or_report
from swarmd.cli.operator import add_common, positive_number, run_command
from swarmd.comms.messages import CommandKind
from swarmd.control.formation import FormationError, FormationReference, reference_from_config


def register(sub: Any) -> None:
    p = sub.add_parser(
        "formation",
        help="preview the formation reference, or start/stop it on a running swarm",
        description="Formation reference trajectories (and, on a running swarm, its operation).",
        epilog="examples:\n  swarmd formation preview configs/circle4.toml\n"
        "  swarmd formation preview configs/circle4.toml --json",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    actions = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    preview = actions.add_parser(
        "preview",
        help="print the phases with their times and each drone's slot and peak speed/acceleration",
        description="Build the formation reference from the config (start positions: each drone's "
        "start_ned raised by flight.takeoff_altitude_m) and print its phases and per-drone peaks.",
        epilog="examples:\n  swarmd formation preview configs/circle4.toml\n"
        "  swarmd formation preview configs/circle4.toml --json --dt 0.005",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    preview.add_argument("file", help="swarm config TOML")
    preview.add_argument("--json", action="store_true", help="JSON instead of tables")
    preview.add_argument(
        "--dt", type=float, default=0.01, help="sampling step for the peaks, s (default 0.01)"
    )
    preview.set_defaults(func=_preview)
    for action, text in (
        ("start", "start the formation on a running swarm (drones must hold after take-off)"),
        ("stop", "stop the formation: every drone holds where it is"),
    ):
        op = actions.add_parser(
            action,
            help=f"operator: {text}",
            description=f"Operator command: {text}. Needs the swarm key.",
            epilog=f"examples:\n  swarmd formation {action} --config configs/circle4.toml"
            + (
                "\n  swarmd formation start --config configs/circle4.toml --speed 1.5"
                if action == "start"
                else ""
            ),
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        add_common(op)
        if action == "start":
            op.add_argument(
                "--speed",
                type=positive_number("speed in m/s"),  # 0 is a mistake, not "the config's speed"
                help="formation speed, m/s (default: the config's)",
            )
        op.set_defaults(func=_operate, action_name=action)


def _operate(args: argparse.Namespace) -> int:
    cfg = load_or_report(args.config)
    if cfg is None:
        return 2
    if args.action_name == "start":
        speed = getattr(args, "speed", None) or 0.0
        if speed > cfg.safety.max_speed_mps:  # every drone would refuse it: say so here
            print(
                f"--speed {speed:g}: above safety.max_speed_mps {cfg.safety.max_speed_mps:g} m/s",
                file=sys.stderr,
            )
            return 2
        return run_command(cfg, CommandKind.FORMATION_START, args.drone, args.timeout, speed)
    return run_command(cfg, CommandKind.FORMATION_STOP, args.drone, args.timeout)


def preview_data(ref: FormationReference, names: list[str], dt: float) -> dict[str, Any]:
    """Phases, slots and sampled per-drone peaks of ``ref`` as plain data."""
    times = np.arange(0.0, ref.t_end_s + dt, dt)
    _, vel, acc = ref.sample(times)
    speed = np.linalg.norm(vel, axis=2).max(axis=0)
    accel = np.linalg.norm(acc, axis=2).max(axis=0)
    f = ref.formation
    drones = []
    for i in range(ref.n):
        drones.append(
            {
                "index": i,
                "name": names[i],
                "slot": int(ref.slot_of[i]),
                "start_ned": [round(float(x), 4) for x in ref.starts_ned[i]],
                "slot_ned": [round(float(x), 4) for x in ref.goals_ned[i]],
                "assemble_travel_m": round(float(ref.assemble_length_m[i]), 4),
                "peak_speed_mps": round(float(speed[i]), 4),
                "peak_accel_mps2": round(float(accel[i]), 4),
            }
        )
    return {
        "formation": {
            "shape": f.shape,
            "size_m": f.size_m,
            "speed_mps": f.speed_mps,
            "peak_path_speed_mps": ref.peak_speed_mps,
            "altitude_m": f.altitude_m,
            "phase_deg": round(math.degrees(ref.phase0_rad), 4) if f.shape == "circle" else None,
            "direction": f.circle_direction if f.shape == "circle" else None,
        },
        "phases": [
            {
                "phase": str(s.phase),
                "t_start_s": round(s.t_start_s, 4),
                "t_end_s": None if math.isinf(s.t_end_s) else round(s.t_end_s, 4),
                "duration_s": None if math.isinf(s.t_end_s) else round(s.duration_s, 4),
            }
            for s in ref.phases
        ],
        "t_end_s": round(ref.t_end_s, 4),
        "drones": drones,
        "sample_dt_s": dt,
    }


def preview_text(data: dict[str, Any]) -> str:
    """Human tables for :func:`preview_data`."""
    f = data["formation"]
    head = f"formation {f['shape']}, size {f['size_m']} m, {len(data['drones'])} drones at "
    head += f"{f['speed_mps']} m/s, altitude {f['altitude_m']} m"
    if f["shape"] == "circle":
        head += f"; slot 0 at {f['phase_deg']:.1f} deg, {f['direction']}"
    elif f["peak_path_speed_mps"] < f["speed_mps"]:
        head += f" (path too short: peak {f['peak_path_speed_mps']:.2f} m/s)"
    lines = [head, "", f"{'phase':<10} {'start s':>8} {'end s':>8} {'duration s':>11}"]
    for p in data["phases"]:
        end = "-" if p["t_end_s"] is None else f"{p['t_end_s']:.2f}"
        dur = "-" if p["duration_s"] is None else f"{p['duration_s']:.2f}"
        lines.append(f"{p['phase']:<10} {p['t_start_s']:>8.2f} {end:>8} {dur:>11}")
    lines += [
        "",
        f"{'idx':>3} {'name':<10} {'slot':>4}  {'start N,E,D m':<20} {'slot N,E,D m':<20} "
        f"{'travel m':>8} {'peak m/s':>8} {'peak m/s^2':>10}",
    ]
    for d in data["drones"]:
        start = ",".join(f"{x:.2f}" for x in d["start_ned"])
        slot = ",".join(f"{x:.2f}" for x in d["slot_ned"])
        lines.append(
            f"{d['index']:>3} {d['name']:<10} {d['slot']:>4}  {start:<20} {slot:<20} "
            f"{d['assemble_travel_m']:>8.2f} {d['peak_speed_mps']:>8.2f} "
            f"{d['peak_accel_mps2']:>10.2f}"
        )
    return "\n".join(lines)


def _preview(args: argparse.Namespace) -> int:
    if not (args.dt > 0 and math.isfinite(args.dt)):
        print(f"--dt must be a positive number of seconds, got {args.dt}", file=sys.stderr)
        return 2
    cfg = load_or_report(args.file)
    if cfg is None:
        return 2
    try:
        ref = reference_from_config(cfg)
    except FormationError as exc:
        print(f"{args.file}: cannot build the formation reference: {exc}", file=sys.stderr)
        return 2
    data = preview_data(ref, [d.name for d in cfg.drones], args.dt)
    print(json.dumps(data, indent=2) if args.json else preview_text(data))
    return 0
