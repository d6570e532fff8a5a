"""``groundstation bench-discovery``: the discovery scorecard: arenas x seeds x algorithms."""

from __future__ import annotations

import argparse
import sys
from typing import Any


def register(sub: Any) -> None:
    p = sub.add_parser("bench-discovery", help="the discovery scorecard: arenas x seeds x algorithms", description="The discovery scorecard: arenas x seeds x algorithms.")

    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--out", default="docs", help="folder for the table and figure")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    print("groundstation bench-discovery: not implemented yet", file=sys.stderr)
    return 2
