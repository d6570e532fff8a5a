"""The shipped data through importlib.resources: arenas, testbed.toml, fault profiles."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from groundstation import resources
from groundstation.planning.arena import load_arena

ROOT = Path(__file__).resolve().parents[1]


def test_the_shipped_files_are_the_repositorys() -> None:
    assert resources.testbed().read_bytes() == (ROOT / "config" / "testbed.toml").read_bytes()
    assert resources.config_file("faults-lossy.toml").read_bytes() == \
        (ROOT / "config" / "faults-lossy.toml").read_bytes()
    names = resources.arena_names()
    assert names == sorted(p.stem for p in (ROOT / "arenas").glob("*.toml"))
    for name in names:
        assert load_arena(resources.arena(name)).name


def test_resolve_arena_takes_a_file_or_a_shipped_name(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert resources.resolve_arena("paper-like") == resources.arena("paper-like")
    assert resources.resolve_arena("maze.toml") == resources.arena("maze")
    mine = tmp_path / "paper-like.toml"          # a file of that name wins
    mine.write_text((ROOT / "arenas" / "maze.toml").read_text())
    assert resources.resolve_arena("paper-like.toml") == Path("paper-like.toml")
    os.remove(mine)
    # neither a file nor a shipped name: unchanged, so the error names what was given
    assert resources.resolve_arena("nope.toml") == Path("nope.toml")
    assert resources.resolve_arena("sub/paper-like.toml") == Path("sub/paper-like.toml")
