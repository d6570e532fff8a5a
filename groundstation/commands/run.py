"""``groundstation run``: the ground station against the real testbed."""

from __future__ import annotations

import argparse
import sys
from typing import Any


def register(sub: Any) -> None:
    p = sub.add_parser("run", help="the ground station against the real testbed", description="The ground station against the real testbed.")

    p.add_argument("--link", required=True, metavar="URL")
    p.add_argument("--camera", required=True, metavar="URL")
    p.add_argument("--arena", required=True, metavar="A.toml")
    p.add_argument("--calibration", required=True, metavar="CAL.toml")
    p.add_argument("--floor", required=True, metavar="floor.toml")
    p.add_argument("--key", metavar="FILE")
    p.add_argument("--log", metavar="OUT.mcap")
    p.add_argument("--algorithm", default="bayes", choices=["reciprocity", "gradient", "bayes"])
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    print("groundstation run: not implemented yet", file=sys.stderr)
    return 2
