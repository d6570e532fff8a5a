"""Fixtures shared with the emulator's unit tests: a floor made here and the repository's arena."""

from __future__ import annotations

from tests.firmware_sim.conftest import floor_toml, uniform_floor_toml

__all__ = ["floor_toml", "uniform_floor_toml"]
