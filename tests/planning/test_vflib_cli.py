"""Value-function library, the floor renderer and the plan / arena render CLIs."""

from __future__ import annotations

import io
import json
import math
from contextlib import redirect_stdout
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration.floormap import load_floor
from groundstation.cli import main
from groundstation.planning.arena import Arena, Circle, inflate, load_arena
from groundstation.planning.hj import HJSettings, solve_value_function
from groundstation.planning.paths import extract_path
from groundstation.planning.poisson import PoissonSolver, sample
from groundstation.planning.vflib import QUANT, ValueLibrary, build_library, lattice_points


def test_library_builds_saves_loads_and_snaps(tmp_path: Path) -> None:
    arena = Arena("small", (60.0, 60.0), (Circle((30.0, 30.0), 5.0),))
    h = 2.0
    free = inflate(arena, h, 1.0)
    st = HJSettings(rho=6.0, dtheta_deg=20.0)
    calls: list[tuple[int, int]] = []
    lib = build_library(free, h, st, spacing=12.7, progress=lambda d, t: calls.append((d, t)))
    pts = lattice_points(free, h, 12.7)
    assert len(lib.points) == len(pts) >= 10
    assert calls[0] == (0, len(pts)) and calls[-1] == (len(pts), len(pts))
    # spacing of about 12.7 cm between neighbours
    d = np.hypot(*(lib.points[1] - lib.points[0]))
    assert 10.0 <= d <= 14.0
    f = tmp_path / "lib.npz"
    lib.save(f)
    back = ValueLibrary.load(f)
    assert np.array_equal(back.phi_q, lib.phi_q) and back.settings == lib.settings
    # snapping picks the nearest lattice point; its values equal a fresh solve (to QUANT)
    target = (lib.points[3][0] + 1.3, lib.points[3][1] - 0.8)
    vf = back.snap(target)
    assert vf.target == (float(lib.points[3][0]), float(lib.points[3][1]))
    fresh = solve_value_function(free, h, vf.target, st)
    m = fresh.reached()
    assert np.array_equal(vf.reached(), m)
    assert np.abs(vf.phi - fresh.phi)[m].max() <= QUANT / 2 + 1e-9
    p = extract_path(vf, (10.0, 10.0, 0.5))
    assert p.reached
    with pytest.raises(ValueError, match="not a value-function library"):
        bad = tmp_path / "bad.npz"
        bad.write_bytes(b"nope")
        ValueLibrary.load(bad)


def _run(argv: list[str]) -> tuple[int, str]:
    buf = io.StringIO()
    with redirect_stdout(buf):
        rc = main(argv)
    return rc, buf.getvalue()


def test_arena_render_writes_an_invertible_floor(tmp_path: Path) -> None:
    out = tmp_path / "floor.png"
    rc, _ = _run(["arena", "render", "--arena", "arenas/paper-like.toml", "--source",
                  "70.21,70.21", "--out", str(out), "--dpi", "12.7"])
    assert rc == 0
    spec = load_floor(tmp_path / "floor.toml")
    assert spec.image == out and spec.arena == "paper-like" and spec.size == (140.0, 140.0)
    loaded = cv2.imread(str(out), cv2.IMREAD_GRAYSCALE)
    assert loaded is not None
    img: np.ndarray = np.asarray(loaded)
    assert img.shape == (700, 700) and spec.pixels == (700, 700)
    # gray -> u through the written map reproduces the Poisson solution where the map is
    # not clipped (to the 8-bit quantization: relative error <= du/dgray * 0.5 / u)
    arena = load_arena("arenas/paper-like.toml")
    from groundstation.planning.arena import free_mask
    s = PoissonSolver(free_mask(arena, 0.25), 0.25)
    u = s.solve((70.21, 70.21))
    rng = np.random.default_rng(0)
    rows, cols = rng.integers(0, 700, 400), rng.integers(0, 700, 400)
    x, y = (cols + 0.5) * 0.2, 140.0 - (rows + 0.5) * 0.2
    g = img[rows, cols].astype(float)
    ok = (g > 1) & (g < 185) & (arena_clear(arena, x, y) > 0.5)
    assert ok.sum() > 250
    u_true = sample(u, 0.25, np.stack([x, y], 1))[ok]
    u_back = spec.map.u_from_gray(g[ok])
    rel = np.abs(u_back - u_true) / u_true
    tol = spec.map.du_dgray(g[ok]) * 0.51 / u_back
    assert np.all(rel <= tol + 1e-3)
    # gray 185 lies about 5 cm from the source
    ring = np.array([[70.21 + 5 * math.cos(a), 70.21 + 5 * math.sin(a)] for a in np.linspace(0, 6, 24)])
    assert np.mean(spec.map.gray_from_u(sample(u, 0.25, ring))) == pytest.approx(185, abs=1.0)
    # obstacles as light-gray contours with black (u = 0) interiors; dark next to the walls
    assert img[525, 525] == 0  # centre of the round post (105, 35)
    assert img[0, 350] < img[350, 350] / 3
    assert int(np.count_nonzero(img == 200)) > 500


def arena_clear(arena: Arena, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    from groundstation.planning.arena import clearance_at
    return clearance_at(arena, np.stack([x, y], 1))


def test_arena_render_bad_input_exits_2_without_output(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "floor.png"
    assert main(["arena", "render", "--arena", "arenas/paper-like.toml", "--source", "105,35",
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "--source" in err and "\n" not in err
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nsize = [10.0]\n')
    assert main(["arena", "render", "--arena", str(bad), "--source", "5,5", "--out", str(out)]) == 2
    assert f"{bad}: size:" in capsys.readouterr().err
    assert not any(tmp_path.glob("*.png")) and not (tmp_path / "floor.toml").exists()


def test_plan_cli_json(capsys: pytest.CaptureFixture[str]) -> None:
    rc, text = _run(["plan", "--arena", "arenas/paper-like.toml", "--target", "70.21,70.21",
                     "--start", "15,15,45", "--start", "100,105,0", "--grid", "2,10", "--json"])
    assert rc == 0
    d = json.loads(text)
    assert d["solve_s"] > 0 and len(d["results"]) == 2
    r0, r1 = d["results"]
    assert r0["start"] == [15.0, 15.0, 45.0] and r0["reached"] is True
    assert r0["value"] == pytest.approx(r0["path_length"], rel=0.03)
    end = r0["path"][-1]
    assert math.hypot(end[0] - 70.21, end[1] - 70.21) <= 1.0
    assert r0["min_clearance"] > 0
    assert all(0 <= p[2] < 360 for p in r0["path"])
    # in the U's mouth facing its closed end: no way out forward
    assert r1["reached"] is False and r1["value"] is None
    for argv in (["--target", "105,35", "--start", "15,15,45"],
                 ["--target", "70,70", "--start", "150,15,45"],
                 ["--target", "70,70", "--start", "15,15"],
                 ["--target", "70,70", "--start", "15,15,45", "--scheme", "eno"]):
        assert main(["plan", "--arena", "arenas/paper-like.toml", *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("groundstation plan: error: --") and "\n" not in err
