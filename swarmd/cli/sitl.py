"""``swarmd sitl up CONFIG``: a whole SITL swarm on this machine, by hand.

Starts the vehicles, the sensor-emulation service and one daemon per drone
(:class:`swarmd.sitl.harness.SitlSwarm`), prints every process with its PID and log, and keeps
them running until Ctrl-C / SIGTERM -- or until one of them dies, which tears everything down
and exits 1. The operator CLI talks to the daemons from another terminal.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from types import FrameType
from typing import Any

from swarmd.config.loader import ConfigError
from swarmd.runtime.logging import LOG_LEVELS, configure_logging
from swarmd.sitl.harness import SitlError, SitlSwarm
from swarmd.sitl.setup import load_sitl_setup


def register(sub: Any) -> None:
    p = sub.add_parser(
        "sitl",
        help="run a SITL swarm (vehicles, sensor service, daemons) on this machine",
        description="Software-in-the-loop swarm on loopback: PX4-behaving vehicles, the sensor "
        "emulation service and one `swarmd run` daemon per drone.",
        epilog="examples:\n  swarmd sitl up configs/sitl4.toml\n"
        "  swarmd sitl up configs/sitl4.toml --drones 2 --free-ports --seed 3",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    actions = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    up = actions.add_parser(
        "up",
        help="start the swarm and keep it running until Ctrl-C",
        description="Start N vehicles, the sensor service and N daemons; print their PIDs, logs "
        "and the operator commands; stop them all (by PID) on Ctrl-C/SIGTERM or when one dies.",
        epilog="examples:\n  swarmd sitl up configs/sitl4.toml\n"
        "  # then, in another terminal (with the SWARMD_KEY it printed):\n"
        "  swarmd takeoff --config configs/sitl4.toml\n"
        "  swarmd sitl up configs/sitl4.toml --free-ports --run-dir /tmp/sitl-run\n"
        "  # logs and the run config stay in --run-dir (a temporary one is removed on exit\n"
        "  # unless SWARMD_SITL_KEEP=1)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    up.add_argument("config", help="SITL swarm config TOML (with a [sitl] section)")
    up.add_argument("--drones", type=int, default=None, help="use the first N drones (default all)")
    up.add_argument(
        "--free-ports",
        action="store_true",
        help="pick free ports for everything (the CLI then needs the printed run config)",
    )
    up.add_argument("--seed", type=int, default=None, help="sensor noise seed (default sitl.seed)")
    up.add_argument(
        "--run-dir", default=None, help="directory for the run config, logs, PIDs (kept)"
    )
    up.add_argument("--param", action="append", default=[], help="NAME=VALUE for every vehicle")
    up.add_argument("--no-daemons", action="store_true", help="vehicles and sensor service only")
    up.add_argument("--timeout", type=float, default=60.0, help="readiness timeout, s")
    up.add_argument(
        "--log-level", choices=LOG_LEVELS, default="warning", help="harness log level (stderr)"
    )
    up.set_defaults(func=_up)


def _params(pairs: list[str]) -> dict[str, float] | None:
    out: dict[str, float] = {}
    for text in pairs:
        name, _, value = text.partition("=")
        try:
            out[name.strip().upper()] = float(value)
        except ValueError:
            print(f"--param wants NAME=VALUE, got {text!r}", file=sys.stderr)
            return None
    return out


def _raise_interrupt(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt  # SIGTERM tears down like Ctrl-C


def _up(args: argparse.Namespace) -> int:
    try:
        setup = load_sitl_setup(args.config)
    except ConfigError as exc:
        print(f"{exc.path}: invalid SITL config ({len(exc.issues)} problem(s))", file=sys.stderr)
        for issue in exc.issues:
            print(f"  {issue}", file=sys.stderr)
        return 2
    params = _params(args.param)
    if params is None:
        return 2
    configure_logging(fmt="console", level=args.log_level)
    swarm = SitlSwarm(
        setup,
        n=args.drones,
        run_dir=args.run_dir,
        free_ports=args.free_ports,
        daemons=not args.no_daemons,
        seed=args.seed,
        vehicle_params=params,
        ready_timeout_s=args.timeout,
    )
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        print(
            f"starting {swarm.source.swarm.n_drones if args.drones is None else args.drones} "
            f"drone(s), run directory {swarm.run_dir} ...",
            flush=True,
        )
        swarm.start()
        _print_table(swarm, args)
        while True:
            dead = swarm.dead()
            if dead:
                p = dead[0]
                print(
                    f"\n{p.name} (pid {p.pid}) exited with code {p.returncode}; stopping.\n"
                    f"{p.log_path}:\n{p.log_tail()}",
                    file=sys.stderr,
                )
                return 1
            time.sleep(0.5)
    except SitlError as exc:
        print(f"SITL start failed: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("\nstopping ...", flush=True)
        return 0
    finally:
        signal.signal(signal.SIGTERM, previous)
        swarm.close()
        print(f"stopped {len(swarm.pids)} process(es)", flush=True)


def _print_table(swarm: SitlSwarm, args: argparse.Namespace) -> None:
    plan = swarm.plan
    assert plan is not None
    print(f"{'process':<11} {'pid':>7}  ports / log")
    for i, v in enumerate(swarm.vehicles):
        ports = f"mavlink {plan.mavlink_ports[i]}, truth {plan.truth_ports[i]}"
        print(f"{v.name:<11} {v.pid:>7}  {ports}  {v.log_path}")
    if swarm.service is not None:
        print(
            f"{'sensors':<11} {swarm.service.pid:>7}  udp {swarm.sitl.service_port}  "
            f"{swarm.service.log_path}"
        )
    for d in swarm.daemons:
        print(f"{d.name:<11} {d.pid:>7}  {d.log_path}")
    as_written = not args.free_ports and args.drones in (None, swarm.source.swarm.n_drones)
    config = args.config if as_written else str(swarm.config_path)
    print("\nready. Operator commands, from another terminal:")
    if swarm.key_generated:
        print(f"  export SWARMD_KEY={swarm.key}")
    print(f"  swarmd status --config {config}\n  swarmd takeoff --config {config}")
    print("Ctrl-C stops everything.", flush=True)
