"""``groundstation``: one entry point, one module per subcommand in ``groundstation.commands``.

Each command module defines ``register(subparsers)`` (adds its parser, cheap imports only, so
that ``--help`` is fast) and ``run(args) -> int`` (does the work, imports what it needs).
"""

from __future__ import annotations

import argparse
import importlib
import sys

#: Subcommand modules, in the order ``--help`` lists them.
COMMANDS = (
    "demo",
    "run",
    "camera_latency",
    "sim",
    "plan",
    "arena",
    "replay",
    "bench_discovery",
)


class CliError(Exception):
    """A user error: printed as one line, exit code 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="groundstation",
        description="Ground station of the source-discovery testbed: tracks the car, "
        "calibrates its ADC samples, decides where to measure and drives it there.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        module = importlib.import_module(f"groundstation.commands.{name}")
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.run(args))
    except CliError as exc:
        print(f"groundstation {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
