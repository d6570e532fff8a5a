"""``groundstation replay``: re-run estimator and planner on a logged mission and redraw its figures."""

from __future__ import annotations

import argparse
import sys
from typing import Any


def register(sub: Any) -> None:
    p = sub.add_parser("replay", help="re-run estimator and planner on a logged mission and redraw its figures", description="Re-run estimator and planner on a logged mission and redraw its figures.")

    p.add_argument("log", metavar="LOG.mcap")
    p.add_argument("--algorithm", default=None, choices=["reciprocity", "gradient", "bayes"])
    p.add_argument("--out", default=None, help="folder for the redrawn figures")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    print("groundstation replay: not implemented yet", file=sys.stderr)
    return 2
