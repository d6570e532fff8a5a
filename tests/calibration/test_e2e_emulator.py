"""Acceptance, end to end: ``calibrate collect`` then ``calibrate fit`` against the emulator
(``firmware-sim``) over a real pty, with the calibration strip as the emulator's floor. The test
plays the user: on each PLACE prompt it puts the car on the patch through the emulator's
``POST /place`` (the user's hand) and presses Enter. The emulator's true curve, read from
firmware_sim only here to score the fit, stays hidden from calibration."""

from __future__ import annotations

import json
import queue
import subprocess
import sys
import threading
import urllib.request
from pathlib import Path
from typing import IO

import numpy as np
import pytest

from calibration.calfile import load_calibration
from firmware_sim.sensor import SensorParams, true_adc
from tests.calibration.fakecar import PLACE

BIN = Path(sys.executable).parent
SPEEDUP = 20.0


def _lines(stream: IO[str]) -> queue.Queue[str | None]:
    q: queue.Queue[str | None] = queue.Queue()

    def pump() -> None:
        for line in stream:
            q.put(line.rstrip("\n"))
        q.put(None)

    threading.Thread(target=pump, daemon=True).start()
    return q


def _next(q: queue.Queue[str | None], what: str, timeout: float = 60.0) -> str:
    try:
        line = q.get(timeout=timeout)
    except queue.Empty:
        pytest.fail(f"no line from {what} within {timeout:g} s")
    if line is None:
        pytest.fail(f"{what} ended early")
    return line


def _stop(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.mark.slow
def test_collect_and_fit_recover_the_emulators_curve(tmp_path: Path) -> None:
    assert subprocess.run([str(BIN / "calibrate"), "strip", "--out", str(tmp_path / "strip.png")],
                          capture_output=True, timeout=60).returncode == 0
    arena = tmp_path / "arena.toml"
    arena.write_text('name = "calibration-strip"\nsize = [140.0, 140.0]\n')
    emu = subprocess.Popen(
        [str(BIN / "firmware-sim"), "--link", "pty", "--arena", str(arena),
         "--floor", str(tmp_path / "strip.toml"), "--start", "70,10,0", "--speedup", str(SPEEDUP),
         "--camera-fps", "1", "--seed", "3", "--car-id", "42"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    col: subprocess.Popen[str] | None = None
    try:
        assert emu.stdout is not None
        emu_out = _lines(emu.stdout)
        pty = camera = None
        while True:
            line = _next(emu_out, "firmware-sim")
            if line.startswith("PTY "):
                pty = line.split(" ", 1)[1]
            elif line.startswith("CAMERA "):
                camera = line.split(" ", 1)[1]
            elif line == "READY":
                break
        assert pty and camera
        base = camera.rsplit("/", 1)[0]
        out = tmp_path / "samples.csv"
        col = subprocess.Popen(
            [str(BIN / "calibrate"), "collect", "--link", pty, "--strip",
             str(tmp_path / "strip.toml"), "--out", str(out), "--samples", "100",
             "--settle-ms", "100"],
            stdin=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1,
        )
        assert col.stdin is not None and col.stderr is not None
        col_err = _lines(col.stderr)
        placed = 0
        while True:
            line = _next(col_err, "calibrate collect")
            if line.startswith("WROTE"):
                break
            assert not line.startswith("calibrate: error"), line
            m = PLACE.match(line)
            if m:
                req = urllib.request.Request(
                    f"{base}/place?x={m.group(3)}&y={m.group(4)}&theta_deg=0", method="POST")
                with urllib.request.urlopen(req, timeout=10) as resp:
                    truth = json.load(resp)
                    assert resp.status == 200, truth
                col.stdin.write("\n")
                col.stdin.flush()
                placed += 1
        assert col.wait(timeout=30) == 0
    finally:
        if col is not None:
            _stop(col)
        _stop(emu)
    assert placed == 33
    cal_path = tmp_path / "cal.toml"
    fit = subprocess.run([str(BIN / "calibrate"), "fit", str(out), "--out", str(cal_path),
                          "--json"], capture_output=True, text=True, timeout=60)
    assert fit.returncode == 0, fit.stderr
    report = json.loads(fit.stdout)
    cal = load_calibration(cal_path)
    truth = SensorParams()
    assert report["samples"] == 3300 and cal.car_id == "42"
    # 1) the curve inside the working range: within 2 ADC RMS of the emulator's true curve
    g = np.linspace(0.0, min(cal.range_max_gray, truth.knee_gray), 1000)
    rms = float(np.sqrt(np.mean((cal.adc_from_gray(g) - true_adc(g, truth)) ** 2)))
    # 2) the working range's end: within 5 gray levels of the true knee
    # 3) sigma: within 10 %
    print(f"\nE2E rms_in_range={rms:.3f} ADC range_max_gray={cal.range_max_gray:.2f} "
          f"(true {truth.knee_gray:g}) sigma_adc={cal.sigma_adc:.3f} (true {truth.noise_sigma:g}) "
          f"report={report}")
    assert rms < 2.0
    assert abs(cal.range_max_gray - truth.knee_gray) <= 5.0
    assert abs(cal.sigma_adc / truth.noise_sigma - 1.0) < 0.10
