"""Command line of the protocol package (``python -m protocol``)."""

from __future__ import annotations

import argparse
import sys


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m protocol",
        description="Inspect the car <-> ground station wire format: print example messages, "
        "encode JSON lines to framed bytes, decode framed bytes to JSON lines.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    sub.add_parser("examples", help="print one JSON line per message type")
    sub.add_parser("encode", help="JSON lines on stdin -> framed stream bytes on stdout")
    dec = sub.add_parser("decode", help="framed stream bytes -> one JSON line per valid frame")
    dec.add_argument("file", nargs="?", help="file of stream bytes (default: stdin)")
    dec.add_argument("--link", metavar="URL", help="read from a live link instead of a file")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    print(f"python -m protocol {args.command}: not implemented yet", file=sys.stderr)
    return 2
