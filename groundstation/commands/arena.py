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
    r.add_argument("--source", required=True, metavar="X,Y")
    r.add_argument("--strength", type=float, default=1.0, metavar="C")
    r.add_argument("--out", required=True, metavar="floor.png")
    r.add_argument("--dpi", type=float, default=None, metavar="D")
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


def run(args: argparse.Namespace) -> int:
    from groundstation.errors import UsageError as CliError
    from groundstation.io.floorfile import write_floor_files
    from groundstation.planning.arena import ArenaError, is_free_point, load_arena
    from groundstation.planning.floor import FloorSettings, render_floor

    try:
        arena = load_arena(args.arena)
    except ArenaError as exc:
        raise CliError(str(exc)) from exc
    src = parse_point(args.source, "--source")
    if not is_free_point(arena, src):
        raise CliError(f"--source: ({src[0]:g}, {src[1]:g}) is outside the arena or inside an "
                       f"obstacle of {args.arena}")
    if not (args.strength > 0 and math.isfinite(args.strength)):
        raise CliError("--strength: must be finite and > 0")
    settings = FloorSettings()
    if args.dpi is not None:
        if not (args.dpi > 0 and math.isfinite(args.dpi)):
            raise CliError("--dpi: must be finite and > 0")
        settings = FloorSettings(px_per_cm=args.dpi / 2.54)
    if not str(args.out).lower().endswith(".png"):
        raise CliError(f"--out: must name a .png file, got {args.out!r}")
    image = render_floor(arena, src, args.strength, settings)
    toml_path = write_floor_files(args.out, image, arena.name)
    rows, cols = image.gray.shape
    print(f"wrote {args.out} ({cols} x {rows} px) and {toml_path}; map {image.map.kind} "
          f"u_lo={image.map.u_lo:.4g} u_hi={image.map.u_hi:.4g}", file=sys.stderr)
    return 0
