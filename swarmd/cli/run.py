"""``swarmd run --config FILE --drone N``: the daemon itself (what systemd starts)."""

from __future__ import annotations

import argparse
import asyncio
import sys
from typing import Any

from swarmd.cli.config_cmd import load_or_report
from swarmd.config import SecretError
from swarmd.daemon.main import run_daemon
from swarmd.runtime.logging import LOG_LEVELS, configure_logging


def register(sub: Any) -> None:
    p = sub.add_parser(
        "run",
        help="run the flight daemon for one drone",
        description="Run the swarmd daemon for one drone until SIGTERM/SIGINT. Under systemd "
        "(Type=notify) it reports readiness and pings the watchdog.",
        epilog="examples:\n  swarmd run --config configs/circle4.toml --drone 0\n"
        "  swarmd run --config /etc/swarmd/swarm.toml --drone 2 --log-format json",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--config", required=True, help="swarm config TOML")
    p.add_argument("--drone", type=int, required=True, help="this drone's swarm index")
    p.add_argument("--log-format", choices=["auto", "json", "console"], default="auto")
    p.add_argument("--log-level", choices=LOG_LEVELS, default="info", help=", ".join(LOG_LEVELS))
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    cfg = load_or_report(args.config)
    if cfg is None:
        return 2
    if not 0 <= args.drone < cfg.n_drones:
        print(f"--drone {args.drone}: this swarm has drones 0..{cfg.n_drones - 1}", file=sys.stderr)
        return 2
    if cfg.vio.backend == "sim":
        print(
            "vio.backend 'sim' is the simulator's ('swarmd sim'); swarmd run needs t265, px4 or sitl",
            file=sys.stderr,
        )
        return 2
    try:
        key = cfg.swarm.read_secret()
    except SecretError as exc:
        print(f"swarm key: {exc}", file=sys.stderr)
        return 2
    configure_logging(fmt=args.log_format, level=args.log_level)
    return asyncio.run(run_daemon(cfg, args.drone, key))
