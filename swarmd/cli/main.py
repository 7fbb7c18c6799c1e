"""``swarmd``: entry point. Each subcommand lives in its own module with a ``register`` function."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from swarmd import __version__

# Modules under swarmd.cli, each exposing ``register(subparsers)``; the parser it adds sets
# ``func(args) -> int`` as its default. Order is the order of ``swarmd --help``.
_COMMAND_MODULES: tuple[str, ...] = (
    "sim",
    "replay",
    "run",
    "config_cmd",
    "operator",
    "formation",
    "bench",
    "servo",
    "plan",
    "sitl",
)


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser (all subcommands registered)."""
    parser = argparse.ArgumentParser(
        prog="swarmd",
        description="Flight daemon for GPS-free drone formations with active-vision relative "
        "localization on PX4.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Run 'swarmd COMMAND --help' for a command's options and examples.",
    )
    parser.add_argument("--version", action="version", version=f"swarmd {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _COMMAND_MODULES:
        importlib.import_module(f"swarmd.cli.{name}").register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` and run the chosen subcommand; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 2
    from swarmd.config.loader import ConfigError  # here: `swarmd --help` needs no schema

    try:
        code: int = func(args)
    except ConfigError as exc:  # e.g. a config made from the arguments that does not validate
        print(f"swarmd {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0
    return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
