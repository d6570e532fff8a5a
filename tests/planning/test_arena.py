"""Arena file validation, rasterization of non-convex obstacles, clearance, inflation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from groundstation.planning.arena import (
    ArenaError,
    Circle,
    Grid,
    Polygon,
    clearance,
    clearance_at,
    free_mask,
    inflate,
    load_arena,
)


def test_paper_like_loads_and_rasterizes_non_convex_shapes() -> None:
    a = load_arena("arenas/paper-like.toml")
    assert a.name == "paper-like" and a.size == (140.0, 140.0)
    assert len(a.obstacles) == 5 and isinstance(a.obstacles[3], Circle)
    assert a.source is not None and a.source.position == (70.21, 70.21)
    m = free_mask(a, 1.0)
    assert m.shape == (141, 141) and Grid.for_arena(a, 1.0).shape == (141, 141)
    assert not m[0].any() and not m[-1].any() and not m[:, 0].any() and not m[:, -1].any()
    # U-shape: inside its mouth (x 88..110, y 98..112) is free, its walls are not
    assert m[105, 100] and not m[94, 100] and not m[116, 100] and not m[105, 114]
    # L-shape: its notch (x 33..55, y 43..62) is free, its arms are not
    assert m[50, 45] and not m[39, 45] and not m[50, 29]
    # round post (105, 35) r 10
    assert not m[35, 105] and not m[35, 114] and m[35, 116]
    # node exactly on an obstacle's edge is not free (closed obstacle)
    assert not m[35, 40]


def test_clearance_is_exact_distance_and_inflation_uses_it() -> None:
    a = load_arena("arenas/paper-like.toml")
    c = clearance(a, 1.0)
    assert c[35, 120] == pytest.approx(5.0)  # 5 cm right of the post's rim
    assert c[70, 2] == pytest.approx(2.0)  # wall
    assert c[39, 45] == 0.0
    assert clearance_at(a, np.array([[94.0, 70.0]]))[0] == 0.0
    assert clearance_at(a, np.array([[100.0, 70.0]]))[0] == pytest.approx(2.0)
    m = free_mask(a, 1.0)
    mi = inflate(a, 1.0, 1.9)
    assert np.all(mi <= m)
    assert np.array_equal(mi, c > 1.9 + 1e-9)
    # either orientation gives the same raster
    b = Polygon(points=tuple(reversed(a.obstacles[0].points)))  # type: ignore[union-attr]
    from dataclasses import replace
    a2 = replace(a, obstacles=(b, *a.obstacles[1:]))
    assert np.array_equal(free_mask(a2, 1.0), m)


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ('size = [140.0, 140.0]\n', "name"),
        ('name = "x"\n', "size"),
        ('name = "x"\nsize = [140.0, -1.0]\n', "size"),
        ('name = "x"\nsize = [1.0, 1.0]\n[[obstacles]]\nkind = "blob"\n', "obstacles[0].kind"),
        ('name = "x"\nsize = [1.0, 1.0]\n[[obstacles]]\nkind = "circle"\ncenter = [0.5, 0.5]\n',
         "obstacles[0].radius"),
        ('name = "x"\nsize = [9.0, 9.0]\n[[obstacles]]\nkind = "polygon"\n'
         'points = [[0.0, 0.0], [1.0, 1.0], [1.0, 0.0], [0.0, 1.0]]\n', "obstacles[0].points"),
        ('name = "x"\nsize = [9.0, 9.0]\n[[obstacles]]\nkind = "polygon"\n'
         'points = [[0.0, 0.0], [1.0, "a"], [1.0, 0.0]]\n', "obstacles[0].points[1]"),
        ('name = "x"\nsize = [9.0, 9.0]\n[source]\nposition = [10.0, 1.0]\n', "source.position"),
    ],
)
def test_bad_arena_files_name_file_and_field(tmp_path: Path, body: str, field: str) -> None:
    f = tmp_path / "a.toml"
    f.write_text(body)
    with pytest.raises(ArenaError) as ei:
        load_arena(f)
    msg = str(ei.value)
    assert msg.startswith(f"{f}: {field}:")
    assert "\n" not in msg


def test_missing_file_and_bad_toml(tmp_path: Path) -> None:
    with pytest.raises(ArenaError, match="cannot read"):
        load_arena(tmp_path / "nope.toml")
    f = tmp_path / "b.toml"
    f.write_text("name = \n")
    with pytest.raises(ArenaError, match="not valid TOML"):
        load_arena(f)
