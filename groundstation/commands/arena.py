"""``groundstation arena``: arena tools: render the printed floor."""

from __future__ import annotations

import argparse
import math
import sys
from typing import Any


def register(sub: Any) -> None:
    p = sub.add_parser("arena", help="arena tools: render the printed floor", description="Arena tools: render the printed floor.")

    asub = p.add_subparsers(dest="arena_command", required=True, metavar="ARENA_COMMAND")
    r = asub.add_parser("render", help="solve (1) and write the floor image and floor.toml")
    r.add_argument("--arena", required=True, metavar="A.toml")
    r.add_argument("--source", action="append", metavar="X,Y[,C]",
                   help="a source at (X, Y) cm of strength C (default --strength); repeat "
                        "for several sources: the floor prints the sum of their signals "
                        "(default: the arena file's [source] or [[sources]])")
    r.add_argument("--strength", type=float, default=1.0, metavar="C",
                   help="strength of the sources given without C (default 1)")
    r.add_argument("--out", required=True, metavar="floor.png")
    r.add_argument("--dpi", type=float, default=None, metavar="D",
                   help="resolution of floor.png, dots per inch (default 25.4: 10 px/cm); "
                        "written into the PNG (pHYs) so that printing at 100 %% is true size")
    r.add_argument("--print-kit", metavar="DIR", default=None,
                   help="also write the print kit here: floor.pdf at true size, floor tiles "
                        "for A4/A3/Letter with overlap and registration crosses, the corner "
                        "markers, the roof tag and the calibration strip (see docs/testbed.md)")
    r.add_argument("--testbed", metavar="T.toml", default=None,
                   help="markers and roof tag of the print kit (default: config/testbed.toml)")
    r.add_argument("--paper", default="a4,a3,letter", metavar="LIST",
                   help="papers to tile the print kit for (default a4,a3,letter)")
    p.set_defaults(run=run)


def parse_point(text: str, flag: str) -> tuple[float, float]:
    """'X,Y' -> (x, y); raises CliError naming the flag."""
    from groundstation.errors import UsageError as CliError

    parts = text.split(",")
    try:
        vals = [float(v) for v in parts]
    except ValueError:
        vals = []
    if len(vals) != 2 or not all(math.isfinite(v) for v in vals):
        raise CliError(f"{flag}: expected X,Y in cm, got {text!r}")
    return vals[0], vals[1]


def parse_source(text: str, flag: str, strength: float) -> tuple[float, float, float]:
    """'X,Y' or 'X,Y,C' -> (x, y, c) with c = ``strength`` when not given; raises CliError
    naming the flag."""
    from groundstation.errors import UsageError as CliError

    parts = text.split(",")
    try:
        vals = [float(v) for v in parts]
    except ValueError:
        vals = []
    if len(vals) not in (2, 3) or not all(math.isfinite(v) for v in vals):
        raise CliError(f"{flag}: expected X,Y or X,Y,C (cm, cm, strength), got {text!r}")
    c = vals[2] if len(vals) == 3 else strength
    if not c > 0:
        raise CliError(f"{flag} {text}: the strength must be > 0")
    return vals[0], vals[1], c


def run(args: argparse.Namespace) -> int:
    from groundstation.errors import UsageError as CliError
    from groundstation.io.floorfile import write_floor_files
    from groundstation.planning.arena import ArenaError, is_free_point, load_arena
    from groundstation.planning.floor import FloorSettings, render_floor

    try:
        arena = load_arena(args.arena)
    except ArenaError as exc:
        raise CliError(str(exc)) from exc
    if not (args.strength > 0 and math.isfinite(args.strength)):
        raise CliError("--strength: must be finite and > 0")
    if args.source:
        srcs = [parse_source(t, "--source", args.strength) for t in args.source]
    elif arena.sources:
        srcs = [(s.position[0], s.position[1], s.strength) for s in arena.sources]
    else:
        raise CliError(f"--source: missing, and {args.arena} has no [source] or [[sources]]")
    for src in srcs:
        if not is_free_point(arena, src[:2]):
            raise CliError(f"--source: ({src[0]:g}, {src[1]:g}) is outside the arena or inside "
                           f"an obstacle of {args.arena}")
    settings = FloorSettings()
    if args.dpi is not None:
        if not (args.dpi > 0 and math.isfinite(args.dpi)):
            raise CliError("--dpi: must be finite and > 0")
        settings = FloorSettings(px_per_cm=args.dpi / 2.54)
    if not str(args.out).lower().endswith(".png"):
        raise CliError(f"--out: must name a .png file, got {args.out!r}")
    papers = tuple(p.strip().lower() for p in str(args.paper).split(",") if p.strip())
    from groundstation.io.printkit import PAPERS, KitSettings, stamp_png, write_print_kit

    bad = [p for p in papers if p not in PAPERS]
    if bad or not papers:
        raise CliError(f"--paper: unknown paper {', '.join(bad) or '(none)'}; choose from "
                       f"{', '.join(PAPERS)}")
    testbed = None
    if args.print_kit is not None:
        from groundstation.vision.testbed import DEFAULT_TESTBED, load_testbed

        tb_path = args.testbed or str(DEFAULT_TESTBED)
        try:
            testbed = load_testbed(tb_path)
            testbed.aruco_dictionary_id  # noqa: B018  (validates the dictionary name)
        except OSError as exc:
            raise CliError(f"--testbed {tb_path}: cannot read ({exc.strerror})") from None
        except ValueError as exc:
            raise CliError(f"--testbed {tb_path}: {exc}") from None
    image = render_floor(arena, srcs[0][:2], srcs[0][2], settings, sources=srcs)
    toml_path = write_floor_files(args.out, image, arena.name)
    stamp_png(args.out, settings.px_per_cm)
    if testbed is not None:
        write_print_kit(args.print_kit, floor_gray=image.gray, floor_size=image.size,
                        px_per_cm=settings.px_per_cm, testbed=testbed,
                        settings=KitSettings(papers=papers), arena_name=arena.name)
        print(f"wrote the print kit to {args.print_kit} (kit.toml lists its files)",
              file=sys.stderr)
    rows, cols = image.gray.shape
    print(f"wrote {args.out} ({cols} x {rows} px) and {toml_path}; map {image.map.kind} "
          f"u_lo={image.map.u_lo:.4g} u_hi={image.map.u_hi:.4g}", file=sys.stderr)
    return 0
