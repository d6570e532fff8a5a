"""``groundstation bench-discovery``: the discovery scorecard: arenas x seeds x algorithms."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any


def register(sub: Any) -> None:
    p = sub.add_parser("bench-discovery", help="the discovery scorecard: arenas x seeds x algorithms", description="The discovery scorecard: arenas x seeds x algorithms.")

    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--out", default="docs", help="folder for the table and figure")
    p.add_argument("--arenas", nargs="*", default=None, metavar="A.toml",
                   help="arenas (default: arenas/paper-like.toml and arenas/score-*.toml)")
    p.add_argument("--algorithms", nargs="*", default=["reciprocity", "gradient", "bayes"],
                   choices=["reciprocity", "gradient", "bayes"])
    p.add_argument("--engine", choices=["auto", "mission", "harness"], default="auto",
                   help="whole lockstep missions (`groundstation sim`, slow: about a minute "
                        "each) or the fast algorithm-level harness; auto: missions when the "
                        "mission code is installed")
    p.add_argument("--workers", type=int, default=1, metavar="N",
                   help="spread the runs over N processes on this machine (same table as the "
                        "serial run)")
    p.add_argument("--dask", default=None, metavar="ADDRESS",
                   help="spread the runs over the Dask cluster whose scheduler is at ADDRESS "
                        "(e.g. tcp://HOST:8786; needs the optional dask[distributed])")
    p.add_argument("--no-reverse", dest="reverse", action="store_false",
                   help="missions drive forwards only (PlannerSettings.reverse_fallback off): "
                        "the baseline of the reversing comparison")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from groundstation.errors import UsageError as CliError
    from groundstation.eval.figures_discovery import fig_scorecard, write_example_figures
    from groundstation.eval.scorecard import (
        mission_available,
        run_scorecard,
        scorecard_arenas,
        scorecard_markdown,
        summary_rows,
    )
    from groundstation.planning.arena import load_arena

    if args.workers < 1:
        raise CliError(f"--workers: must be >= 1, got {args.workers}")
    if args.dask is not None:
        if args.workers > 1:
            raise CliError("--dask: give either --dask or --workers, not both")
        try:
            import dask.distributed  # noqa: F401
        except ImportError as exc:
            raise CliError("--dask: needs the optional dependency dask[distributed] "
                           "(pip install 'dask[distributed]')") from exc
    if args.seeds < 1:
        raise CliError(f"--seeds {args.seeds}: must be >= 1")
    arenas = [Path(a) for a in args.arenas] if args.arenas else scorecard_arenas()
    if not arenas:
        raise CliError("no arenas found (run from the repository root or pass --arenas)")
    for a in arenas:    # every arena readable and with its source, before any mission runs
        if load_arena(a).source is None:
            raise CliError(f"{a}: source: missing (the scorecard needs the [source] table)")
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CliError(f"--out {out}: cannot create the folder ({exc.strerror})") from None
    engine = args.engine
    if engine == "auto":
        engine = "mission" if mission_available() else "harness"
    if engine == "harness":
        print("bench-discovery: running on the algorithm-level harness (not whole missions)",
              file=sys.stderr)
    try:
        rows = run_scorecard(arenas, args.seeds, args.algorithms, engine,
                             say=lambda m: print(m, file=sys.stderr, flush=True),
                             workers=args.workers, dask_address=args.dask,
                             reverse=args.reverse)
    except OSError as exc:
        if args.dask is None:
            raise
        raise CliError(f"--dask: cannot reach the scheduler at {args.dask}: {exc}") from exc
    summary = summary_rows(rows)
    md = "# Discovery scorecard\n\n" + scorecard_markdown(summary, engine, args.seeds) + "\n"
    (out / "discovery-scorecard.md").write_text(md, encoding="utf-8")
    (out / "discovery-scorecard.json").write_text(json.dumps({"engine": engine, "runs": rows},
                                                             indent=1), encoding="utf-8")
    fig_scorecard([s for s in summary if s["arena"] != "all"], out / "discovery-scorecard.png")
    figs = write_example_figures(arenas[0], out)
    print("figures: " + ", ".join(str(f) for f in figs), file=sys.stderr)
    print(md)
    print(f"wrote {out / 'discovery-scorecard.md'}, .json and .png", file=sys.stderr)
    return 0
