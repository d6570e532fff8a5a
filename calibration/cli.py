"""``calibrate``: measure and fit the ADC-vs-gray curve of a car's floor sensor."""

from __future__ import annotations

import argparse
import sys


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="calibrate",
        description="Measure and fit the floor sensor's ADC = f(gray) curve of one car.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    strip = sub.add_parser("strip", help="write a printable strip of labelled gray patches")
    strip.add_argument("--out", required=True, help="output PNG")
    strip.add_argument("--levels", default="0:255:8", help="START:STOP:STEP gray levels")
    col = sub.add_parser("collect", help="record ADC samples patch by patch from a live link")
    col.add_argument("--link", required=True, metavar="URL")
    col.add_argument("--camera", metavar="URL")
    col.add_argument("--out", required=True, help="samples CSV")
    fit = sub.add_parser("fit", help="fit the curve to collected samples")
    fit.add_argument("samples", help="samples CSV")
    fit.add_argument("--out", required=True, help="cal.toml to write")
    fit.add_argument("--json", action="store_true", help="print the residual report as JSON")
    ev = sub.add_parser("eval", help="evaluate the curve or its inverse, as JSON")
    ev.add_argument("cal", help="cal.toml")
    g = ev.add_mutually_exclusive_group(required=True)
    g.add_argument("--gray", type=float, nargs="+")
    g.add_argument("--adc", type=float, nargs="+")
    show = sub.add_parser("show", help="plot samples, curve, working range and sigma band")
    show.add_argument("cal", help="cal.toml")
    show.add_argument("--out", required=True, help="output PNG")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    print(f"calibrate {args.command}: not implemented yet", file=sys.stderr)
    return 2
