"""One module per ``groundstation`` subcommand (see :mod:`groundstation.cli`)."""

from __future__ import annotations

from pathlib import Path


def check_output_file(path: str | None, flag: str) -> None:
    """Refuse, before any work, an output file that cannot be written: its folder missing,
    or the path a folder (``-`` and None pass)."""
    from groundstation.errors import UsageError

    if path is None or path == "-":
        return
    p = Path(path)
    if p.is_dir():
        raise UsageError(f"{flag} {path}: is a folder, not a file")
    if not p.parent.is_dir():
        raise UsageError(f"{flag} {path}: the folder {p.parent} does not exist")
