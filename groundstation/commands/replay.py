"""``groundstation replay``: re-run estimator and planner on a logged mission and redraw its figures."""

from __future__ import annotations

import argparse
import functools
import json
from pathlib import Path
from typing import Any


def register(sub: Any) -> None:
    p = sub.add_parser("replay", help="re-run estimator and planner on a logged mission and redraw its figures", description="Re-run estimator and planner on a logged mission and redraw its figures. A team's log (sim --cars N --log, demo --cars N) is replayed with the team's shared posterior: a summary per car, mission.png and signal.png of the whole team and team.png with every car's track in its colour; --view plays it with every car.")

    p.add_argument("log", metavar="LOG.mcap")
    p.add_argument("--algorithm", default=None, choices=["reciprocity", "gradient", "bayes"])
    p.add_argument("--out", default=None, help="folder for the redrawn figures")
    p.add_argument("--json", action="store_true", help="print the replay's summary as JSON")
    p.add_argument("--view", type=int, nargs="?", const=0, default=None, metavar="PORT",
                   help="instead of re-running: play the log in the live view's page on "
                        "http://127.0.0.1:PORT/ with a time slider (default 0: a free port; "
                        "the URL is printed; Ctrl-C ends)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from groundstation.errors import UsageError as CliError
    from groundstation.eval.report import jsonable, write_mission_report
    from groundstation.mission.replay import replay

    if not Path(args.log).is_file():
        raise CliError(f"{args.log}: file not found")
    if args.view is not None:
        return _serve(args)
    out = args.out or str(Path(args.log).with_suffix("")) + "-replay"
    try:
        summary = replay(args.log, algorithm=args.algorithm,
                         report=functools.partial(write_mission_report, out),
                         say=(lambda s: None) if args.json else print,
                         team_figure=Path(out) / "team.png")
    except OSError as exc:
        raise CliError(f"{exc.filename or args.log}: cannot read or write "
                       f"({exc.strerror or exc})") from None
    if args.json:
        print(json.dumps(jsonable(summary), indent=2))
    else:
        est = summary["estimate"]
        for c in summary.get("per_car") or []:
            print(f"replay: car {c['car']}: {c['poses']} poses, {c['samples']} samples, "
                  f"{c['stops']} stops ({', '.join(c['decisions']) or '-'}), "
                  f"{c['travel_cm']:.0f} cm")
        err = summary.get("error_cm")
        print(f"replay: estimate ({est[0]:.2f}, {est[1]:.2f}) cm"
              + (f", error {err:.2f} cm" if err is not None else "")
              + f", {summary['stops']} stops; figures in {out}/"
              + (" (team.png: every car's track)" if summary.get("per_car") else ""))
    return 0


def _serve(args: argparse.Namespace) -> int:
    import signal
    import threading

    from groundstation.errors import UsageError as CliError
    from groundstation.view.replay import serve_replay

    if not 0 <= args.view <= 65535:
        raise CliError(f"--view {args.view}: a TCP port is 0..65535")
    stop = threading.Event()

    def _stop(signum: int, frame: Any) -> None:
        stop.set()

    old = signal.signal(signal.SIGTERM, _stop)
    old_int = signal.signal(signal.SIGINT, _stop)
    try:
        serve_replay(args.log, args.view, stop=stop, say=lambda s: print(s, flush=True))
    except OSError as exc:
        raise CliError(f"--view {args.view}: {exc.strerror or exc}") from None
    finally:
        signal.signal(signal.SIGTERM, old)
        signal.signal(signal.SIGINT, old_int)
    return 0
