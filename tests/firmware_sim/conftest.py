"""Fixtures: a floor made here (any image with its floor.toml, made for the paper-like arena,
as the emulator refuses a floor made for another arena), the repository's arena."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from firmware_sim.config import write_floor

ROOT = Path(__file__).resolve().parents[2]
ARENA = ROOT / "arenas" / "paper-like.toml"


def make_floor_image(w: int = 1400, h: int = 1400) -> np.ndarray:
    """A smooth bright blob in the middle, dark at the edges, with a checker texture."""
    yy, xx = np.mgrid[0:h, 0:w]
    blob = np.exp(-((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / (2 * (0.3 * w) ** 2))
    tex = 8.0 * (((xx // 50) + (yy // 50)) % 2)
    return np.clip(40 + 190 * blob + tex, 0, 255).astype(np.uint8)


@pytest.fixture(scope="session")
def floor_toml(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("floor")
    return write_floor(d / "floor.toml", make_floor_image(), (140.0, 140.0), arena="paper-like")


@pytest.fixture(scope="session")
def uniform_floor_toml(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Left half gray 100, right half gray 230 (above the sensor's working range)."""
    d = tmp_path_factory.mktemp("ufloor")
    g = np.full((700, 700), 100, dtype=np.uint8)
    g[:, 350:] = 230
    return write_floor(d / "floor.toml", g, (140.0, 140.0), arena="paper-like")
