"""``groundstation arena``: arena tools: render the printed floor."""

from __future__ import annotations

import argparse
import sys
from typing import Any


def register(sub: Any) -> None:
    p = sub.add_parser("arena", help="arena tools: render the printed floor", description="Arena tools: render the printed floor.")

    asub = p.add_subparsers(dest="arena_command", required=True, metavar="ARENA_COMMAND")
    r = asub.add_parser("render", help="solve (1) and write the floor image and floor.toml")
    r.add_argument("--arena", required=True, metavar="A.toml")
    r.add_argument("--source", required=True, metavar="X,Y")
    r.add_argument("--strength", type=float, default=1.0, metavar="C")
    r.add_argument("--out", required=True, metavar="floor.png")
    r.add_argument("--dpi", type=float, default=None, metavar="D")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    print("groundstation arena: not implemented yet", file=sys.stderr)
    return 2
