"""``groundstation bench-discovery --workers N`` and ``--dask ADDRESS``: the same table as the
serial run for the same seeds, with one progress line per run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[2]
ARENA = str(ROOT / "arenas" / "paper-like.toml")
ARGS = ["bench-discovery", "--engine", "harness", "--seeds", "4", "--arenas", ARENA,
        "--algorithms", "reciprocity"]
# (the bound of these tests only: a loaded 2-core machine runs the serial table in ~3 min)
pytestmark = pytest.mark.timeout(1500)


def gs(*args: str, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    exe = Path(sys.executable).parent / "groundstation"
    return subprocess.run([str(exe), *args], capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT)


def _runs(folder: Path) -> list[dict[str, Any]]:
    rows = json.loads((folder / "discovery-scorecard.json").read_text())["runs"]
    for r in rows:
        r.pop("wall_s")
    return rows


@pytest.fixture(scope="module")
def serial(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("serial")
    r = gs(*ARGS, "--out", str(out))
    assert r.returncode == 0, r.stderr
    return out


def _progress(stderr: str) -> list[str]:
    return [ln for ln in stderr.splitlines() if ln.startswith("[") and "/4]" in ln]


def test_workers_give_the_serial_table(serial: Path, tmp_path: Path) -> None:
    r = gs(*ARGS, "--workers", "2", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    assert len(_progress(r.stderr)) == 4
    assert _runs(tmp_path) == _runs(serial)
    assert ((tmp_path / "discovery-scorecard.md").read_text()
            == (serial / "discovery-scorecard.md").read_text())


def test_dask_local_cluster_gives_the_serial_table(serial: Path, tmp_path: Path) -> None:
    distributed = pytest.importorskip("dask.distributed", reason="optional: dask[distributed]")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        r = gs(*ARGS, "--dask", cluster.scheduler_address, "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    assert len(_progress(r.stderr)) == 4
    assert _runs(tmp_path) == _runs(serial)
    assert ((tmp_path / "discovery-scorecard.md").read_text()
            == (serial / "discovery-scorecard.md").read_text())


@pytest.mark.parametrize(("args", "needle"), [
    (["--workers", "0"], "--workers"),
    (["--workers", "2", "--dask", "tcp://127.0.0.1:9"], "--dask"),
])
def test_bad_parallel_flags_are_one_line_and_exit_2(args: list[str], needle: str,
                                                    tmp_path: Path) -> None:
    r = gs(*ARGS, *args, "--out", str(tmp_path / "out"), timeout=120)
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr
    assert needle in lines[0]
    assert not (tmp_path / "out").exists()
