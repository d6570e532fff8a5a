"""Acceptance: the mission with a camera as imperfect as a webcam, calibrated the way a user
would do it.

``firmware-sim --camera-model webcam``: barrel distortion k1 = -0.25, k2 = 0.08 (and a little
decentering), 25 ms rolling shutter, 8 ms exposure (motion blur), auto-exposure drift, JPEG at
80, 60-120 ms from exposure to the ground station with jitter, 5 % of the frames dropped, the
camera hanging beside the floor's centre (testbed.toml nadir [52, 80]) looking at it.

The lens file is made end to end on the emulated frames: ``calibrate camera collect`` reads
the emulator's live ChArUco stream and keeps the still, well-spread views, ``calibrate camera
fit`` writes ``camera.toml``. Then the paper-like mission (bayes) runs with that file, once
in lockstep (``groundstation sim``) and once in real time (the emulator as its own process
over Zenoh, frames stamped at capture): it must end within 5 cm with no collision.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from groundstation.mission.lockstep import simulate
from groundstation.mission.realtime import run_mission
from groundstation.mission.station import MissionSettings
from groundstation.sim.emuproc import EmulatorProcess
from tests.e2e.harness import ARENA, SOURCE, START, Prepared, error_cm, prepare, truth_records

pytestmark = [pytest.mark.slow, pytest.mark.timeout(400)]
ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def prep(tmp_path_factory: pytest.TempPathFactory) -> Prepared:
    return prepare(tmp_path_factory.mktemp("webcam-prep"))


@pytest.fixture(scope="module")
def testbed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    text = (ROOT / "config" / "testbed.toml").read_text()
    assert "nadir = [70.0, 70.0]" in text
    p = tmp_path_factory.mktemp("webcam-tb") / "testbed.toml"
    p.write_text(text.replace("nadir = [70.0, 70.0]", "nadir = [52.0, 80.0]"))
    return p


@pytest.fixture(scope="module")
def lens(prep: Prepared, testbed: Path, tmp_path_factory: pytest.TempPathFactory
         ) -> tuple[Path, dict[str, Any]]:
    d = tmp_path_factory.mktemp("webcam-lens")
    exe = Path(sys.executable).parent / "calibrate"
    with open(d / "firmware-sim.err", "w") as err:
        emu = EmulatorProcess("pty", ["--arena", str(ARENA), "--floor", str(prep.floor),
                                      "--start", "45,55,0", "--camera-model", "webcam",
                                      "--testbed", str(testbed)]).start(stderr=err)
        try:
            url = emu.camera_url + "?scene=charuco&hold=5"
            col = subprocess.run([str(exe), "camera", "collect", "--camera", url, "--out",
                                  str(d / "views"), "--views", "20", "--timeout", "200",
                                  "--testbed", str(testbed)],
                                 capture_output=True, text=True, timeout=260)
        finally:
            emu.stop()
    assert col.returncode == 0, col.stderr[-2000:]
    assert "COVERAGE" in col.stderr and col.stderr.count("VIEW ") == 20
    fit = subprocess.run([str(exe), "camera", "fit", str(d / "views"), "--out",
                          str(d / "camera.toml"), "--json", "--testbed", str(testbed)],
                         capture_output=True, text=True, timeout=120)
    assert fit.returncode == 0, fit.stderr[-2000:]
    return d / "camera.toml", json.loads(fit.stdout)


def test_lens_calibrated_end_to_end_on_the_emulators_live_stream(
        lens: tuple[Path, dict[str, Any]]) -> None:
    _, rep = lens
    print(f"\nwebcam lens from the live stream: RMS {rep['rms_px']:.3f} px over "
          f"{rep['views_used']} views, dist {[round(v, 4) for v in rep['dist_coeffs']]}")
    assert rep["views_used"] >= 15 and rep["rms_px"] <= 0.5
    k1, k2 = rep["dist_coeffs"][:2]
    assert abs(k1 + 0.25) < 0.015 and abs(k2 - 0.08) < 0.03


def test_lockstep_mission_with_the_webcam(prep: Prepared, testbed: Path,
                                          lens: tuple[Path, dict[str, Any]],
                                          tmp_path: Path) -> None:
    res = simulate(arena=ARENA, source=SOURCE, start=START, algorithm="bayes", seed=3,
                   testbed=testbed, camera_calibration=lens[0], work=tmp_path,
                   cache=prep.cal.parent.parent, say=lambda s: None,
                   emulator_args=["--camera-model", "webcam"])
    cam = res["camera"]
    print(f"\nlockstep, webcam: error {res['error_cm']:.2f} cm, {res['stops']} stops, "
          f"collisions {res['collisions']}, camera {cam}")
    assert res["phase"] == "done" and res["error_cm"] <= 5.0
    assert res["collisions"] == 0
    assert 60.0 <= cam["latency_ms_median"] <= 120.0      # the stamps were used
    assert cam["missing"] > 0                              # frames were dropped


def test_realtime_mission_with_the_webcam(prep: Prepared, testbed: Path,
                                          lens: tuple[Path, dict[str, Any]],
                                          tmp_path: Path) -> None:
    truth = tmp_path / "truth.jsonl"
    lines: list[str] = []
    with open(tmp_path / "firmware-sim.err", "w") as err:
        emu = EmulatorProcess("zenoh", [
            "--arena", str(ARENA), "--floor", str(prep.floor), "--start",
            f"{START[0]},{START[1]},{START[2]}", "--seed", "2", "--truth-log", str(truth),
            "--camera-model", "webcam", "--testbed", str(testbed)]).start(stderr=err)
        try:
            cam_url = (f"zenoh://{emu.prefix}/camera?mode=peer&connect=tcp/127.0.0.1:"
                       f"{emu.port}")
            s = dict(run_mission(
                link_url=emu.ground_link, camera_url=cam_url, arena=ARENA, floor=prep.floor,
                calibration=prep.cal, testbed=testbed, camera_calibration=lens[0],
                settings=MissionSettings(algorithm="bayes", max_time=240.0),
                log_path=tmp_path / "mission.mcap",
                start=(START[0], START[1], math.radians(START[2])), say=lines.append))
        finally:
            emu.stop()
            (tmp_path / "mission.txt").write_text("\n".join(lines) + "\n")
    end = [r for r in truth_records(truth) if r.get("type") == "end"]
    cam = s["camera"]
    print(f"\nreal time, webcam: error {error_cm(s):.2f} cm, {s['stops']} stops, collisions "
          f"{end[-1]['collisions'] if end else '?'}, camera {cam}")
    assert s["phase"] == "done", "\n".join(lines[-15:])
    assert error_cm(s) <= 5.0
    assert end and end[-1]["collisions"] == 0
    # Zenoh capture stamps: the emulator's 60-120 ms plus transport and, on a loaded machine,
    # scheduling (177 ms at load average 43 on 2 cores); never the 45 ms assumed without them
    assert 60.0 <= cam["latency_ms_median"] <= 400.0
    assert cam["missing"] > 0
    from groundstation.io.log import read_log

    frames = read_log(tmp_path / "mission.mcap", topics=["/tracker/frame"]).topic(
        "/tracker/frame")
    assert len(frames) > 100
