"""``groundstation``: one entry point, one module per subcommand in ``groundstation.commands``.

Each command module defines ``register(subparsers)`` (adds its parser, cheap imports only, so
that ``--help`` is fast) and ``run(args) -> int`` (does the work, imports what it needs).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from groundstation.errors import GroundStationError, UsageError

#: Subcommand modules, in the order ``--help`` lists them.
COMMANDS = (
    "demo",
    "run",
    "stop",
    "sim",
    "plan",
    "arena",
    "replay",
    "bench_discovery",
)


#: A bad flag or flag value (exit status 2); the commands raise it.
CliError = UsageError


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
    _shipped_arenas(args)
    try:
        return int(args.run(args))
    except GroundStationError as exc:
        return _report(args.command, exc, exc.exit_status)
    except Exception as exc:
        if _is_input_error(exc):
            return _report(args.command, exc, 2)
        raise
    except KeyboardInterrupt:
        return 130


def _is_input_error(exc: BaseException) -> bool:
    """The input errors of the packages the ground station builds on (bad cal.toml or
    floor.toml, a bad link URL): reported like the ground station's own."""
    from calibration.errors import CalibrationError
    from calibration.floormap import FloorFileError
    from protocol.errors import UsageError as LinkUsageError

    return isinstance(exc, CalibrationError | FloorFileError | LinkUsageError)


def _report(command: str, exc: BaseException, status: int) -> int:
    lines = str(exc).strip().splitlines() or [type(exc).__name__]
    print(f"groundstation {command}: error: {lines[0]}", file=sys.stderr)
    return status


def _shipped_arenas(args: argparse.Namespace) -> None:
    """``--arena NAME`` (and ``--arenas``) may name an arena the package ships
    (``paper-like``, ``maze``, ...) instead of a file."""
    from groundstation.resources import resolve_arena

    if isinstance(getattr(args, "arena", None), str):
        args.arena = str(resolve_arena(args.arena))
    if isinstance(getattr(args, "arenas", None), list):
        args.arenas = [str(resolve_arena(a)) for a in args.arenas]
