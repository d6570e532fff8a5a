"""``groundstation camera-latency`` against ``firmware-sim`` as its own process: the emulated
camera delays every frame by 60-120 ms (uniform, mean 90 ms) after its capture; the command
sees it from the car's motion alone (compared with the frames' own capture stamps in the same
run) and writes it into testbed.toml, which ``run`` reads."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib
import urllib.request
from pathlib import Path

import pytest

from groundstation.sim.emuproc import EmulatorProcess
from groundstation.vision.latency import RunTrace, analyze_run, write_latency_to_testbed
from groundstation.vision.testbed import load_testbed
from tests.e2e.harness import ARENA, Prepared, prepare

ROOT = Path(__file__).resolve().parents[2]


def test_analysis_of_a_synthetic_run_recovers_the_delay() -> None:
    """Frames of a car that starts at t = 1 s and stops at t = 2 s (10 cm/s, first-order lags
    150 ms up, 25 ms down) seen 90 ms late, every 33 ms: the stop is seen 90 + 25 ms after."""
    import math

    frames = []
    for k in range(120):
        tc = k / 30.0 + 0.004                  # capture
        if tc < 1.0:
            d = 0.0
        elif tc < 2.0:
            d = 10.0 * ((tc - 1.0) - 0.15 * (1 - math.exp(-(tc - 1.0) / 0.15)))
        else:
            v2 = 10.0 * (1 - math.exp(-1.0 / 0.15))
            d2 = 10.0 * (1.0 - 0.15 * (1 - math.exp(-1.0 / 0.15)))
            d = d2 + v2 * 0.025 * (1 - math.exp(-(tc - 2.0) / 0.025))
        frames.append((tc + 0.090, 20.0 + d, 30.0, 0.0))
    r = analyze_run(RunTrace(1.0, 2.0, frames))
    assert r is not None
    assert 1000 * r.stop_s == pytest.approx(115.0, abs=6.0)
    assert 1000 * r.start_s == pytest.approx(240.0, abs=25.0)
    assert r.speed_cm_s == pytest.approx(10.0, rel=0.05)


def test_write_keeps_the_rest_of_the_file(tmp_path: Path) -> None:
    p = tmp_path / "testbed.toml"
    p.write_text((ROOT / "config" / "testbed.toml").read_text())
    write_latency_to_testbed(p, 93.25)
    text = p.read_text()
    assert "# Measured placement" in text and text.count("[camera]") == 1
    assert tomllib.loads(text)["camera"]["latency_ms"] == 93.2 or \
        tomllib.loads(text)["camera"]["latency_ms"] == 93.3
    write_latency_to_testbed(p, 80.0)
    assert tomllib.loads(p.read_text())["camera"]["latency_ms"] == 80.0
    assert load_testbed(p).camera.latency_ms == 80.0


@pytest.fixture(scope="module")
def prep(tmp_path_factory: pytest.TempPathFactory) -> Prepared:
    return prepare(tmp_path_factory.mktemp("latency-prep"))


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_camera_latency_measures_the_emulators_delay(prep: Prepared, tmp_path: Path) -> None:
    tb = tmp_path / "testbed.toml"
    tb.write_text((ROOT / "config" / "testbed.toml").read_text())
    model = tmp_path / "camera.toml"
    model.write_text("latency_ms = [60.0, 120.0]\n")       # ideal otherwise: no lens
    exe = os.path.join(os.path.dirname(sys.executable), "groundstation")
    with open(tmp_path / "firmware-sim.err", "w") as err:
        emu = EmulatorProcess("zenoh", ["--arena", str(ARENA), "--floor", str(prep.floor),
                                        "--start", "50,70,0", "--camera-model", str(model),
                                        "--testbed", str(tb)]).start(stderr=err)
        try:
            # the Zenoh camera: one sample per frame, timed as it arrives (through FFmpeg an
            # MJPEG stream arrives in bursts)
            cam = f"zenoh://{emu.prefix}/camera?mode=peer&connect=tcp/127.0.0.1:{emu.port}"
            r = subprocess.run([exe, "camera-latency", "--link", emu.ground_link, "--camera",
                                cam, "--testbed", str(tb), "--brake-lag-ms", "25",
                                "--write", "--json"],
                               capture_output=True, text=True, timeout=240)
            with urllib.request.urlopen(emu.camera_url.replace("/stream.mjpg", "/truth"),
                                        timeout=10) as fh:
                truth = json.loads(fh.read())
        finally:
            emu.stop()
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(r.stdout)
    print(f"\ncamera-latency: {res}")
    # The reference, measured in the same run: the frames' own capture stamps (Zenoh wall_ns)
    # against their arrival: the emulator's 60-120 ms plus JPEG, Zenoh and decoding, and on
    # a loaded machine whatever its scheduler adds. The motion-based value must agree.
    assert res["stamped_ms"] is not None and 60.0 <= res["stamped_ms"] <= 250.0
    assert abs(res["latency_ms"] - res["stamped_ms"]) <= 40.0
    assert res["runs"] == 6 and all(s > 0 for s in res["speeds_cm_s"])
    assert load_testbed(tb).camera.latency_ms == pytest.approx(res["latency_ms"], abs=0.06)
    assert truth.get("collisions", 0) == 0
