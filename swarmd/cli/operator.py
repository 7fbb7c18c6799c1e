"""Operator commands for a running swarm: ``swarmd takeoff|land|hold|status`` (and, in
:mod:`swarmd.cli.formation`, ``swarmd formation start|stop``).

Each talks to the daemons over the authenticated command channel, re-sends until every
addressed drone acknowledged or the timeout passed, prints one row per drone (phase, answer,
battery, estimate and link quality) and exits non-zero if any drone refused or did not answer.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import secrets
import sys
from collections.abc import Callable
from typing import Any

from swarmd.cli.config_cmd import load_or_report
from swarmd.comms.command_channel import open_operator_link
from swarmd.comms.messages import ALL_DRONES, Ack, CommandKind, Reason
from swarmd.comms.operator import command_and_collect
from swarmd.config import SecretError, SwarmConfig
from swarmd.flight.phases import Command, Phase, PhaseMachine
from swarmd.runtime.clock import MonotonicClock
from swarmd.runtime.logging import configure_logging

_SIMPLE = {
    "takeoff": (CommandKind.TAKEOFF, "arm, take off to flight.takeoff_altitude_m and hold"),
    "land": (CommandKind.LAND, "land now (PX4 AUTO.LAND)"),
    "hold": (CommandKind.HOLD, "stop the formation and hold position"),
    "status": (CommandKind.STATUS_REQUEST, "show every drone's phase and health"),
}


def add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="swarm config TOML (the drones' own)")
    p.add_argument("--drone", type=int, help="address one drone (default: all)")
    p.add_argument(
        "--timeout",
        type=positive_number("number of seconds"),
        default=3.0,
        help="seconds to wait for the acks (> 0)",
    )


def positive_number(unit: str) -> Callable[[str], float]:
    """An argparse ``type``: a finite number > 0; ``unit`` names it in the error."""

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not (math.isfinite(v) and v > 0.0):
            raise argparse.ArgumentTypeError(f"must be a finite {unit} > 0, got {text}")
        return v

    return parse


def register(sub: Any) -> None:
    for name, (_kind, text) in _SIMPLE.items():
        p = sub.add_parser(
            name,
            help=f"operator: {text}",
            description=f"Operator command: {text}. Needs the swarm key "
            "(swarm.secret_env / swarm.secret_file, as on the drones).",
            epilog=f"examples:\n  swarmd {name} --config configs/circle4.toml\n"
            f"  swarmd {name} --config configs/circle4.toml --drone 2",
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        add_common(p)
        p.set_defaults(func=_simple, command_name=name)


def _simple(args: argparse.Namespace) -> int:
    cfg = load_or_report(args.config)
    if cfg is None:
        return 2
    kind = _SIMPLE[args.command_name][0]
    return run_command(cfg, kind, args.drone, args.timeout)


def run_command(
    cfg: SwarmConfig, kind: CommandKind, drone: int | None, timeout_s: float, speed_mps: float = 0.0
) -> int:
    """Send ``kind`` (a formation start first asks every drone where it is), print the table."""
    if drone is not None and not 0 <= drone < cfg.n_drones:
        print(f"--drone {drone}: this swarm has drones 0..{cfg.n_drones - 1}", file=sys.stderr)
        return 2
    try:
        key = cfg.swarm.read_secret()
    except SecretError as exc:
        print(f"swarm key: {exc}", file=sys.stderr)
        return 2
    configure_logging(fmt="console" if sys.stderr.isatty() else "json", level="warning")
    try:
        acks, note = asyncio.run(_exchange(cfg, key, kind, drone, timeout_s, speed_mps))
    except OSError as exc:
        print(f"cannot open the command channel: {exc}", file=sys.stderr)
        return 1
    expected = range(cfg.n_drones) if drone is None else [drone]
    print(format_acks(cfg, kind, acks, expected))
    if note:
        print(note, file=sys.stderr)
        return 1
    bad = [i for i in expected if i not in acks or not acks[i].accepted]
    return 1 if bad else 0


async def _exchange(
    cfg: SwarmConfig,
    key: bytes,
    kind: CommandKind,
    drone: int | None,
    timeout_s: float,
    speed: float,
) -> tuple[dict[int, Ack], str]:
    clock = MonotonicClock()
    link = await open_operator_link(cfg, clock, key)
    rx = asyncio.create_task(link.run())
    target = ALL_DRONES if drone is None else drone
    try:
        starts = None
        if kind == CommandKind.FORMATION_START:
            status = await command_and_collect(
                link, CommandKind.STATUS_REQUEST, command_id=_cid(), timeout_s=timeout_s
            )
            positions = [status[i].pos_ned if i in status else None for i in range(cfg.n_drones)]
            missing = [i for i, p in enumerate(positions) if p is None]
            if missing:
                return status, f"formation start needs every drone's position; none from {missing}"
            starts = tuple(p for p in positions if p is not None)
        acks = await command_and_collect(
            link, kind, command_id=_cid(), target=target, speed_mps=speed,
            start_positions_ned=starts, timeout_s=timeout_s,
        )  # fmt: skip
        return acks, ""
    finally:
        rx.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await rx
        await link.transport.close()


def _cid() -> int:
    return secrets.randbits(32)


#: What a refusal means for the operator (the drone's log has the details).
_HINTS = {
    Reason.ESTIMATE_NOT_READY: "no fresh relative-position estimate yet (still initializing?)",
    Reason.VIO_UNHEALTHY: "its own VIO is not usable (T265 tracking?)",
    Reason.SAFETY: "a pre-flight check failed (its log lists each one)",
    Reason.BAD_ARGUMENT: "it refused the command's arguments (its log says why)",
    Reason.STOPPING: "its daemon is stopping (it lands first, then exits)",
    Reason.LOW_BATTERY: "battery below flight.min_battery_pct",
    Reason.LINK_DEGRADED: "its links to the others are degraded",
    Reason.BUSY: "another command is being executed",
    Reason.INTERNAL: "an internal error (its log has the traceback)",
}


def refusal_hint(kind: CommandKind, ack: Ack) -> str:
    """Why ``ack`` refused ``kind``, in words: for a wrong phase, the phase machine's own reason
    (the one the drone logged); else what the reason code means."""
    cmd = Command.__members__.get(kind.name)  # the wire's kinds are named as the commands
    if ack.reason == Reason.BAD_PHASE and cmd is not None:
        with contextlib.suppress(ValueError):
            verdict = PhaseMachine(phase=Phase(ack.phase)).refusal(cmd)
            if verdict is not None:
                return verdict.reason
    return _HINTS.get(ack.reason, ack.reason.name.lower())


def format_acks(cfg: SwarmConfig, kind: CommandKind, acks: dict[int, Ack], expected: Any) -> str:
    """One row per addressed drone, then one line per refusal saying why."""
    lines = [
        f"{kind.name.lower()}:",
        f"{'drone':<8} {'phase':<13} {'answer':<22} {'battery':>8} {'estimate':>9} {'link':>6}  position (NED, m)",
    ]
    for i in expected:
        name = cfg.drone(i).name
        a = acks.get(i)
        if a is None:
            lines.append(f"{name:<8} {'?':<13} {'NO ANSWER':<22}")
            continue
        answer = "ok" if a.accepted else f"refused: {a.reason.name.lower()}"
        batt = "n/a" if math.isnan(a.battery_v) else f"{a.battery_v:.2f} V"
        pos = "n/a" if a.pos_ned is None else " ".join(f"{v:+.2f}" for v in a.pos_ned)
        lines.append(
            f"{name:<8} {a.phase:<13} {answer:<22} {batt:>8} {a.estimate_quality:>9.2f} "
            f"{a.link_quality:>6.2f}  {pos}"
        )
    why = [
        f"  {cfg.drone(i).name}: {refusal_hint(kind, a)}"
        for i in expected
        if (a := acks.get(i)) is not None and not a.accepted
    ]
    return "\n".join([*lines, *(["refused because:", *why] if why else [])])
