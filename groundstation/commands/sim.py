"""``groundstation sim``: a whole mission in lockstep with the emulated car on a virtual clock."""

from __future__ import annotations

import argparse
import sys
from typing import Any


def register(sub: Any) -> None:
    p = sub.add_parser("sim", help="a whole mission in lockstep with the emulated car on a virtual clock", description="A whole mission in lockstep with the emulated car on a virtual clock.")

    p.add_argument("--arena", required=True, metavar="A.toml")
    p.add_argument("--source", required=True, metavar="X,Y")
    p.add_argument("--strength", type=float, default=1.0, metavar="C")
    p.add_argument("--start", required=True, metavar="X,Y,THETA_DEG")
    p.add_argument("--algorithm", default="bayes", choices=["reciprocity", "gradient", "bayes"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--faults", metavar="F.toml")
    p.add_argument("--json", metavar="OUT", help="write the result as JSON ('-' for stdout)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    print("groundstation sim: not implemented yet", file=sys.stderr)
    return 2
