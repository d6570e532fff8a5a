"""``groundstation plan``: one HJ value-function solve and the optimal path from each start."""

from __future__ import annotations

import argparse
import sys
from typing import Any


def register(sub: Any) -> None:
    p = sub.add_parser("plan", help="one HJ value-function solve and the optimal path from each start", description="One HJ value-function solve and the optimal path from each start.")

    p.add_argument("--arena", required=True, metavar="A.toml")
    p.add_argument("--target", required=True, metavar="X,Y")
    p.add_argument("--start", required=True, action="append", metavar="X,Y,THETA_DEG")
    p.add_argument("--rho", type=float, default=15.0, metavar="R", help="min turning radius, cm")
    p.add_argument("--grid", default="1,5", metavar="H,DTHETA_DEG")
    p.add_argument("--scheme", default=None, metavar="NAME")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    print("groundstation plan: not implemented yet", file=sys.stderr)
    return 2
