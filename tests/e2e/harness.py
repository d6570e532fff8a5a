"""Shared pieces of the end-to-end tests: the printed floor and the emulated car's calibration
(made once per session, the way a user makes them), one real-time mission against
``firmware-sim`` as its own process, and the truth-log / MCAP-log bookkeeping."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from groundstation.io.log import read_log
from groundstation.mission.lockstep import DEFAULT_TESTBED, render_floor
from groundstation.mission.realtime import run_mission
from groundstation.mission.station import MissionSettings
from groundstation.sim.emucal import emulator_calibration
from groundstation.sim.emuproc import EmulatorProcess

ROOT = Path(__file__).resolve().parents[2]
ARENA = ROOT / "arenas" / "paper-like.toml"
SOURCE = (70.21, 70.21)
#: A start closer to the source than the paper's (15, 15): a short mission.
START = (45.0, 55.0, 0.0)
SPEEDUP = 2.0


@dataclass(frozen=True)
class Prepared:
    floor: Path
    cal: Path


def prepare(folder: Path) -> Prepared:
    floor = render_floor(ARENA, SOURCE, 1.0, folder / "floor")
    cal = emulator_calibration(folder / "cache", DEFAULT_TESTBED, say=lambda s: None)
    return Prepared(floor, cal)


def emulator_args(prep: Prepared, truth: Path, *, start: tuple[float, float, float] = START,
                  seed: int = 0, extra: list[str] | None = None,
                  speedup: float = SPEEDUP) -> list[str]:
    return ["--arena", str(ARENA), "--floor", str(prep.floor), "--start",
            f"{start[0]},{start[1]},{start[2]}", "--seed", str(seed), "--truth-log",
            str(truth), "--speedup", str(speedup), *(extra or [])]


def mission(prep: Prepared, emu: EmulatorProcess, log: Path, *, lines: list[str] | None = None,
            stop_event: Any = None, algorithm: str = "bayes",
            start: tuple[float, float, float] = START) -> dict[str, Any]:
    out = lines if lines is not None else []
    return dict(run_mission(
        link_url=emu.ground_link, camera_url=emu.camera_url, arena=ARENA, floor=prep.floor,
        calibration=prep.cal, testbed=DEFAULT_TESTBED,
        settings=MissionSettings(algorithm=algorithm, max_time=240.0), log_path=log,
        start=(start[0], start[1], math.radians(start[2])), say=out.append,
        speedup=SPEEDUP, stop_event=stop_event))


def error_cm(summary: dict[str, Any]) -> float:
    e = summary["estimate"]
    return math.hypot(e[0] - SOURCE[0], e[1] - SOURCE[1])


def truth_records(path: Path) -> list[dict[str, Any]]:
    out = []
    with open(path) as fh:
        for line in fh:
            line = line.strip()
            if line:
                out.append(json.loads(line))
    return out


def logged_rx_seqs(log: Path) -> list[int]:
    contents = read_log(log, topics=["/link/rx"])
    return [int(r.data["seq"]) for r in contents.topic("/link/rx")]


def check_frames_against_truth(log: Path, truth: Path) -> tuple[int, int, int]:
    """Every frame the car sent between the first and the last frame the ground station
    logged is in the log exactly once, unless the fault injector dropped it (then it is not).
    Returns (logged, dropped in that span, span length)."""
    seqs = logged_rx_seqs(log)
    assert seqs, "no received frame in the log"
    assert len(seqs) == len(set(seqs)), "a frame was logged twice"
    lo, hi = min(seqs), max(seqs)
    dropped = {int(r["seq"]) for r in truth_records(truth)
               if r.get("type") == "drop" and r.get("dir") == "up"
               and lo <= int(r["seq"]) <= hi}
    assert not dropped & set(seqs), "a frame the emulator dropped was logged"
    span = hi - lo + 1
    missing = set(range(lo, hi + 1)) - set(seqs) - dropped
    assert not missing, f"{len(missing)} frames sent and not dropped are missing from the log"
    assert len(seqs) + len(dropped) == span
    return len(seqs), len(dropped), span
