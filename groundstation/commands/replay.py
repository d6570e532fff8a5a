"""``groundstation replay``: re-run estimator and planner on a logged mission and redraw its figures."""

from __future__ import annotations

import argparse
import functools
import json
from pathlib import Path
from typing import Any


def register(sub: Any) -> None:
    p = sub.add_parser("replay", help="re-run estimator and planner on a logged mission and redraw its figures", description="Re-run estimator and planner on a logged mission and redraw its figures.")

    p.add_argument("log", metavar="LOG.mcap")
    p.add_argument("--algorithm", default=None, choices=["reciprocity", "gradient", "bayes"])
    p.add_argument("--out", default=None, help="folder for the redrawn figures")
    p.add_argument("--json", action="store_true", help="print the replay's summary as JSON")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from groundstation.errors import UsageError as CliError
    from groundstation.eval.report import jsonable, write_mission_report
    from groundstation.mission.replay import replay

    if not Path(args.log).is_file():
        raise CliError(f"{args.log}: file not found")
    out = args.out or str(Path(args.log).with_suffix("")) + "-replay"
    try:
        summary = replay(args.log, algorithm=args.algorithm,
                         report=functools.partial(write_mission_report, out),
                         say=(lambda s: None) if args.json else print)
    except OSError as exc:
        raise CliError(f"{exc.filename or args.log}: cannot read or write "
                       f"({exc.strerror or exc})") from None
    if args.json:
        print(json.dumps(jsonable(summary), indent=2))
    else:
        est = summary["estimate"]
        err = summary.get("error_cm")
        print(f"replay: estimate ({est[0]:.2f}, {est[1]:.2f}) cm"
              + (f", error {err:.2f} cm" if err is not None else "")
              + f", {summary['stops']} stops; figures in {out}/")
    return 0
