"""``firmware-sim``: the emulated car as its own process."""

from __future__ import annotations

import argparse
import sys


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="firmware-sim",
        description="Run the emulated car (firmware, vehicle, floor sensor, overhead camera) "
        "as a real-time process on a serial pty, a socket or Zenoh.",
    )
    parser.add_argument("--link", required=True, metavar="URL",
                        help="'pty' (make a pty and print its path), socket://127.0.0.1:PORT "
                        "(listen), zenoh://PREFIX?..., or any pyserial URL")
    parser.add_argument("--arena", required=True, metavar="A.toml")
    parser.add_argument("--floor", required=True, metavar="floor.toml")
    parser.add_argument("--start", required=True, metavar="X,Y,THETA_DEG")
    parser.add_argument("--speedup", type=float, default=1.0, metavar="K")
    parser.add_argument("--faults", metavar="F.toml")
    parser.add_argument("--seed", type=int, default=0, metavar="N")
    parser.add_argument("--key", metavar="FILE", help="32-byte signing key file")
    return parser


def main(argv: list[str] | None = None) -> int:
    build_parser().parse_args(argv)
    print("firmware-sim: not implemented yet", file=sys.stderr)
    return 2
