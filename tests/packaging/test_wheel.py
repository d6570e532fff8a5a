"""The built wheel works on its own: built from a copy of the checkout, installed into a fresh
virtualenv outside it, a whole mission run from another folder with the wheel's own arena,
testbed and emulator (``groundstation sim``: the same data, processes and figures as ``demo``,
in lockstep, so it is not paced by the wall clock) finds the source, and the live view's page
assets are in the wheel.

The wheel's dependencies are not downloaded: a ``.pth`` file in the new environment points at
the site-packages of the interpreter running the tests, which has them installed (the
project's own editable install there is a path hook that a ``.pth`` line does not load; the
test checks that the wheel's copy is what runs).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
IGNORE = shutil.ignore_patterns(".git", ".venv", "__pycache__", "build", "dist", "*.egg-info",
                                "report", "out", ".mypy_cache", ".ruff_cache", ".pytest_cache",
                                ".hypothesis", ".bench", "*.mcap")


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    return env


def _run(argv: list[str], cwd: Path, timeout: float) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(argv, cwd=cwd, env=_env(), capture_output=True, text=True,
                          timeout=timeout)
    assert proc.returncode == 0, f"{argv}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fresh virtualenv with the wheel installed; returns its ``bin`` folder."""
    base = tmp_path_factory.mktemp("wheel")
    src = base / "src"
    shutil.copytree(ROOT, src, symlinks=True, ignore=IGNORE)
    wheels = base / "wheels"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "-w", str(wheels),
          str(src)], cwd=base, timeout=600)
    (wheel,) = wheels.glob("*.whl")
    venv = base / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], cwd=base, timeout=120)
    py = venv / "bin" / "python"
    _run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "--quiet",
          str(wheel)], cwd=base, timeout=600)
    site = Path(_run([str(py), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                     cwd=base, timeout=60).stdout.strip())
    (site / "_shared_deps.pth").write_text(sysconfig.get_path("purelib") + "\n")
    return venv / "bin"


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_the_wheel_ships_its_data_and_runs_the_demo_elsewhere(installed: Path,
                                                              tmp_path: Path) -> None:
    py = installed / "python"
    where = _run([str(py), "-c", "import groundstation, groundstation.resources as r; "
                  "print(groundstation.__file__); print(r.testbed()); print(r.arena_names()); "
                  "print(r.arena('paper-like'))"],
                 cwd=tmp_path, timeout=60).stdout.splitlines()
    venv = installed.parent.resolve()
    assert Path(where[0]).resolve().is_relative_to(venv), where
    assert Path(where[1]).resolve().is_relative_to(venv) and Path(where[1]).is_file(), where
    assert "paper-like" in where[2] and "score-pocket" in where[2], where
    arena = Path(where[3])
    assert arena.resolve().is_relative_to(venv) and arena.is_file(), where
    # the live view's page, script and style (served locally, no CDN) ship with the wheel
    static = Path(where[0]).parent / "view" / "static"
    for name in ("index.html", "view.js", "view.css"):
        assert (static / name).stat().st_size > 0, name

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    out = tmp_path / "report"
    proc = subprocess.run([str(installed / "groundstation"), "sim", "--arena", str(arena),
                           "--source", "70.21,70.21", "--start", "15,15,45", "--quiet",
                           "--report", str(out), "--log", str(tmp_path / "mission.mcap"),
                           "--json", str(tmp_path / "result.json")],
                          cwd=elsewhere, env=_env(), capture_output=True, text=True,
                          timeout=900)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    summary = json.loads((tmp_path / "result.json").read_text())
    assert summary["phase"] == "done", summary
    assert summary["error_cm"] < 6.0 and summary["collisions"] == 0, summary
    assert 1 <= summary["stops"] <= 20 and summary["travel_cm"] > 10.0, summary
    for path in (out / "mission.png", out / "signal.png", tmp_path / "mission.mcap"):
        assert path.stat().st_size > 0, path
