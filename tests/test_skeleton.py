"""The skeleton: every CLI answers --help, and the layering contracts hold and can fail."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


@pytest.mark.parametrize(
    "argv",
    [
        ["groundstation", "--help"],
        ["groundstation", "demo", "--help"],
        ["groundstation", "run", "--help"],
        ["groundstation", "sim", "--help"],
        ["groundstation", "plan", "--help"],
        ["groundstation", "arena", "render", "--help"],
        ["groundstation", "replay", "--help"],
        ["groundstation", "bench-discovery", "--help"],
        ["firmware-sim", "--help"],
        ["calibrate", "--help"],
        ["calibrate", "strip", "--help"],
        ["calibrate", "collect", "--help"],
        ["calibrate", "fit", "--help"],
        ["calibrate", "eval", "--help"],
        ["calibrate", "show", "--help"],
    ],
)
def test_cli_help_exits_zero(argv: list[str]) -> None:
    proc = subprocess.run([str(BIN / argv[0]), *argv[1:]], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "usage:" in proc.stdout


def test_protocol_module_help() -> None:
    proc = subprocess.run([sys.executable, "-m", "protocol", "--help"], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    for word in ("examples", "encode", "decode"):
        assert word in proc.stdout


def test_unknown_subcommand_is_a_usage_error() -> None:
    proc = subprocess.run([str(BIN / "groundstation"), "fly-to-the-moon"], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2
    assert "invalid choice" in proc.stderr


def _lint_imports(tree: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(BIN / "lint-imports")], cwd=tree, capture_output=True, text=True,
                          timeout=300)


def test_layering_contracts_are_kept() -> None:
    proc = _lint_imports(ROOT)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "0 broken" in proc.stdout


@pytest.mark.parametrize(
    ("module", "forbidden_import", "contract"),
    [
        ("protocol/messages.py", "import groundstation", "protocol imports no other"),
        ("protocol/codec.py", "import protocol.transports", "sans-I/O core"),
        ("firmware_sim/__init__.py", "import groundstation", "never import each other"),
        ("groundstation/__init__.py", "import firmware_sim", "never import each other"),
        ("calibration/__init__.py", "import groundstation", "calibration uses protocol only"),
        ("groundstation/planning/hj.py", "import cv2", "planning package is pure"),
        ("groundstation/planning/poisson.py", "import protocol", "planning package is pure"),
        ("groundstation/planning/floor.py", "import matplotlib", "planning package is pure"),
        # upward imports, at module level and inside a function, break the layers contract
        ("groundstation/planning/hj.py", "import groundstation.mission", "groundstation's layers"),
        ("groundstation/planning/discovery/bayes/strategy.py",
         "def _f() -> None:\n    import groundstation.control.controller",
         "groundstation's layers"),
        ("groundstation/geometry.py", "import groundstation.planning.arena",
         "groundstation's layers"),
        ("groundstation/mission/executive.py", "import groundstation.eval.report",
         "groundstation's layers"),
        ("groundstation/io/link.py", "import groundstation.commands.run",
         "groundstation's layers"),
        # siblings of one layer are independent of each other
        ("groundstation/control/controller.py", "import groundstation.vision.tracker",
         "groundstation's layers"),
    ],
)
def test_a_forbidden_import_breaks_a_contract(
    tmp_path: Path, module: str, forbidden_import: str, contract: str
) -> None:
    tree = tmp_path / "tree"
    tree.mkdir()
    shutil.copy(ROOT / "pyproject.toml", tree)
    for pkg in ("protocol", "calibration", "firmware_sim", "groundstation"):
        shutil.copytree(ROOT / pkg, tree / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    target = tree / module
    target.write_text(target.read_text() + f"\n{forbidden_import}  # noqa\n")
    proc = _lint_imports(tree)
    assert proc.returncode != 0, proc.stdout
    assert "BROKEN" in proc.stdout
    # The report wraps long contract names; fold whitespace before matching name to verdict.
    report = " ".join(proc.stdout.split())
    assert re.search(re.escape(contract) + r"(?:(?!KEPT).){0,160}?BROKEN", report), proc.stdout
