"""The live view's flags, shared by ``demo`` and ``run``."""

from __future__ import annotations

import argparse
from typing import Any


def add_view_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--view", type=int, default=0, metavar="PORT",
                   help="serve the live view on http://127.0.0.1:PORT/ (default 0: a free "
                        "port; the URL is printed)")
    p.add_argument("--no-view", action="store_true", help="no live view page")
    p.add_argument("--foxglove", type=int, default=8765, metavar="PORT",
                   help="Foxglove WebSocket server on ws://127.0.0.1:PORT (default 8765; a "
                        "free port when it is taken; 0: a free port)")
    p.add_argument("--no-foxglove", action="store_true", help="no Foxglove WebSocket server")


def view_options(args: argparse.Namespace, source: tuple[float, float] | None = None) -> Any:
    """The :class:`groundstation.view.ViewOptions` the flags ask for (None: no view)."""
    from groundstation.errors import UsageError as CliError
    from groundstation.view import ViewOptions

    for flag, port in (("--view", args.view), ("--foxglove", args.foxglove)):
        if not 0 <= port <= 65535:
            raise CliError(f"{flag} {port}: a TCP port is 0..65535")
    if args.no_view and args.no_foxglove:
        return None
    return ViewOptions(page=not args.no_view, port=args.view,
                       foxglove_port=None if args.no_foxglove else args.foxglove, source=source)
