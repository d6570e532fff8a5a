"""``groundstation demo``: the whole mission against the emulator on this machine (no hardware)."""

from __future__ import annotations

import argparse
import sys
from typing import Any


def register(sub: Any) -> None:
    p = sub.add_parser("demo", help="the whole mission against the emulator on this machine (no hardware)", description="The whole mission against the emulator on this machine (no hardware).")

    p.add_argument("--out", default="report", help="report folder (figures, MCAP log, summary)")
    p.add_argument("--link", default="zenoh", choices=["zenoh", "pty"],
                   help="how the emulator process is reached")
    p.add_argument("--algorithm", default="bayes", choices=["reciprocity", "gradient", "bayes"])
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    print("groundstation demo: not implemented yet", file=sys.stderr)
    return 2
