"""The data the ground station ships with: the arenas, ``testbed.toml`` and the fault
profiles, read through :mod:`importlib.resources` so that an installed wheel finds them as
well as a checkout does (the package's ``data/`` links to the repository's ``arenas/`` and
``config/``; the wheel carries copies).
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

__all__ = ["arena", "arena_names", "config_file", "resolve_arena", "testbed"]


def _data(*parts: str) -> Path:
    """A file or folder of the package's ``data/`` as a filesystem path (the package is
    installed unzipped, as pip does, so the path lasts)."""
    node = resources.files("groundstation").joinpath("data", *parts)
    return Path(str(node))


def testbed() -> Path:
    """The testbed's description (``config/testbed.toml``)."""
    return _data("config", "testbed.toml")


def config_file(name: str) -> Path:
    """A file of ``config/`` by name, e.g. ``faults-lossy.toml``."""
    return _data("config", name)


def arena_names() -> list[str]:
    """The arenas shipped with the package (file stems, sorted)."""
    folder = _data("arenas")
    return sorted(p.stem for p in folder.glob("*.toml"))


def arena(name: str) -> Path:
    """The shipped arena ``name`` (``paper-like`` or ``paper-like.toml``)."""
    return _data("arenas", name if name.endswith(".toml") else name + ".toml")


def resolve_arena(name_or_path: str | Path) -> Path:
    """An arena given on the command line: an existing file as it is, else the shipped arena
    of that name (``--arena paper-like``), else the path unchanged (so that the error that
    follows names it)."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    shipped = arena(p.name)
    if p.parent == Path(".") and shipped.is_file():
        return shipped
    return p
