"""calibration.floormap: the u <-> gray map round-trips and floor.toml validates."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from calibration.floormap import (
    FloorFileError,
    FloorMap,
    FloorSpec,
    choose_log_map,
    load_floor,
    write_floor,
)


@pytest.mark.parametrize("kind", ["log", "linear"])
def test_map_round_trip_and_slope(kind: str) -> None:
    m = FloorMap(kind, u_lo=0.01, u_hi=0.8)
    u = np.geomspace(0.011, 0.79, 50)
    g = m.gray_from_u(u)
    assert np.all(np.diff(g) > 0)
    np.testing.assert_allclose(m.u_from_gray(g), u, rtol=1e-12)
    eps = 1e-6
    num = (m.u_from_gray(g + eps) - m.u_from_gray(g - eps)) / (2 * eps)
    np.testing.assert_allclose(m.du_dgray(g), num, rtol=1e-6)
    assert m.gray_from_u(np.array([0.0, -1.0, 5.0])).tolist() == [0.0, 0.0, 255.0]


def test_choose_log_map_hits_anchor() -> None:
    rng = np.random.default_rng(0)
    u = rng.uniform(0.001, 0.5, 1000)
    m = choose_log_map(u, 0.4)
    assert float(m.gray_from_u(np.array(0.4))) == pytest.approx(185.0)
    assert np.mean(u < m.u_lo) == pytest.approx(0.05, abs=0.002)


def test_floor_toml_round_trip(tmp_path: Path) -> None:
    spec = FloorSpec(tmp_path / "floor.png", "x", (140.0, 120.0), (1400, 1200),
                     FloorMap("log", 0.002, 1.3))
    write_floor(tmp_path / "floor.toml", spec)
    back = load_floor(tmp_path / "floor.toml")
    assert back == spec
    assert 'image = "floor.png"' in (tmp_path / "floor.toml").read_text()


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ('format = 2\n', "format"),
        ('format = 1\nimage = "a.png"\narena = "a"\nsize = [1.0]\npixels = [1, 1]\n', "size"),
        ('format = 1\nimage = "a.png"\narena = "a"\nsize = [1.0, 1.0]\npixels = [1.5, 1]\n', "pixels"),
        ('format = 1\nimage = "a.png"\narena = "a"\nsize = [1.0, 1.0]\npixels = [1, 1]\n', "map"),
        ('format = 1\nimage = "a.png"\narena = "a"\nsize = [1.0, 1.0]\npixels = [1, 1]\n'
         '[map]\nkind = "cubic"\n', "map.kind"),
        ('format = 1\nimage = "a.png"\narena = "a"\nsize = [1.0, 1.0]\npixels = [1, 1]\n'
         '[map]\nkind = "log"\nu_lo = 0.0\nu_hi = 1.0\n', "map"),
    ],
)
def test_floor_toml_errors_name_file_and_field(tmp_path: Path, text: str, field: str) -> None:
    f = tmp_path / "floor.toml"
    f.write_text(text)
    with pytest.raises(FloorFileError) as ei:
        load_floor(f)
    assert str(f) in str(ei.value)
    assert f": {field}:" in str(ei.value)
