"""Bad input to the mission commands: one line naming the file or flag, exit status 2, and
nothing started."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
ARENA = str(ROOT / "arenas" / "paper-like.toml")


def gs(*args: str) -> subprocess.CompletedProcess[str]:
    exe = Path(sys.executable).parent / "groundstation"
    return subprocess.run([str(exe), *args], capture_output=True, text=True, timeout=120,
                          cwd=ROOT)


@pytest.mark.parametrize(("args", "needle"), [
    (["sim", "--arena", "nope.toml", "--source", "70,70", "--start", "15,15,45"], "nope.toml"),
    (["sim", "--arena", ARENA, "--source", "70", "--start", "15,15,45"], "--source"),
    (["sim", "--arena", ARENA, "--source", "30,40", "--start", "15,15,45"], "obstacle"),
    (["sim", "--arena", ARENA, "--source", "70,70", "--start", "15,15"], "--start"),
    (["sim", "--arena", ARENA, "--source", "70,70", "--start", "15,15,45", "--cars", "0"],
     "--cars"),
    (["sim", "--arena", ARENA, "--source", "70,70", "--start", "15,15,45", "--cars", "2",
      "--team-start", "30,40,0"], "--team-start"),
    (["demo", "--cars", "2", "--algorithm", "reciprocity"], "Bayesian posterior"),
    (["sim", "--arena", ARENA, "--source", "70,70", "--source", "100,40", "--start",
      "15,15,45", "--cars", "2"], "--source given 2 times"),
    (["sim", "--arena", ARENA, "--source", "70,70", "--start", "15,15,45", "--cars", "2",
      "--camera-jpeg"], "--camera-jpeg"),
    (["sim", "--arena", ARENA, "--source", "70,70", "--start", "15,15,45", "--faults",
      "missing-faults.toml"], "missing-faults.toml"),
    (["run", "--link", "loop://", "--camera", "0", "--arena", ARENA, "--calibration",
      "no-cal.toml", "--floor", "no-floor.toml"], "no-cal.toml"),
    (["replay", "no-such-log.mcap"], "no-such-log.mcap"),
    (["demo", "--speedup", "-1"], "--speedup"),
])
def test_bad_input_is_one_line_and_exit_2(args: list[str], needle: str) -> None:
    r = gs(*args)
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr
    assert needle in lines[0]


def test_replay_refuses_a_log_without_mission_metadata(tmp_path: Path) -> None:
    from groundstation.clock import VirtualClock
    from groundstation.io.log import LogWriter

    log = tmp_path / "other.mcap"
    with LogWriter(log, VirtualClock()) as w:
        w.log_text("hello")
    r = gs("replay", str(log))
    assert r.returncode == 2
    assert "no mission metadata" in r.stderr and str(log) in r.stderr
