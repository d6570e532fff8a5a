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
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from groundstation.errors import UsageError
    from groundstation.eval.figures_discovery import fig_scorecard, write_example_figures
    from groundstation.eval.scorecard import (
        mission_available,
        run_scorecard,
        scorecard_arenas,
        scorecard_markdown,
        summary_rows,
    )
    from groundstation.planning.arena import load_arena

    if args.seeds < 1:
        raise UsageError(f"--seeds {args.seeds}: must be >= 1")
    arenas = [Path(a) for a in args.arenas] if args.arenas else scorecard_arenas()
    if not arenas:
        raise UsageError("no arenas found (run from the repository root or pass --arenas)")
    for a in arenas:    # every arena readable and with its source, before any mission runs
        if load_arena(a).source is None:
            raise UsageError(f"{a}: source: missing (the scorecard needs the [source] table)")
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"--out {out}: cannot create the folder ({exc.strerror})") from None
    engine = args.engine
    if engine == "auto":
        engine = "mission" if mission_available() else "harness"
    if engine == "harness":
        print("bench-discovery: running on the algorithm-level harness (not whole missions)",
              file=sys.stderr)
    rows = run_scorecard(arenas, args.seeds, args.algorithms, engine,
                         say=lambda m: print(m, file=sys.stderr, flush=True))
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
