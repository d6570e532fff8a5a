"""The car's firmware in C (C99): the sources, shipped as package data.

Nothing here runs C: ``firmware_sim.cbuild`` compiles these files into the shared library the
emulator loads (``firmware_sim.cfirmware``), and the Makefile cross-compiles them for the
boards. See docs/firmware.md.
"""

from __future__ import annotations

from pathlib import Path

CORE_SOURCES = ("sha256.c", "frame.c", "fw.c")
"""The portable core: what is flashed onto the car."""
HOST_SOURCES = ("host.c",)
"""Accessors for the host's shared library only."""
HEADERS = ("sha256.h", "frame.h", "fw.h", "hal.h", "ring.h")


def source_dir() -> Path:
    """The directory holding the C sources (inside the installed package)."""
    return Path(__file__).resolve().parent
