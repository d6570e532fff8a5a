"""Acceptance, end to end: ``calibrate collect`` then ``calibrate fit`` against the emulator
(``firmware-sim``) over a real pty, with the calibration strip as the emulator's floor. The test
plays the user: on each PLACE prompt it puts the car on the patch through the emulator's
``POST /place`` (the user's hand) and presses Enter. The emulator's true curve, read from
firmware_sim only here to score the fit, stays hidden from calibration."""

from __future__ import annotations

import contextlib
import json
import queue
import re
import subprocess
import sys
import threading
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import IO

import numpy as np
import pytest

from calibration.calfile import load_calibration
from calibration.samples import read_samples
from calibration.strip import load_strip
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


@contextlib.contextmanager
def _emulator(tmp_path: Path, floor: Path, camera_fps: float) -> Iterator[tuple[str, str, str]]:
    """firmware-sim on a pty with ``floor``; yields (pty path, camera URL, HTTP base URL)."""
    arena = tmp_path / "arena.toml"
    arena.write_text('name = "calibration-strip"\nsize = [140.0, 140.0]\n')
    emu = subprocess.Popen(
        [str(BIN / "firmware-sim"), "--link", "pty", "--arena", str(arena), "--floor", str(floor),
         "--start", "70,10,0", "--speedup", str(SPEEDUP), "--camera-fps", str(camera_fps),
         "--seed", "3", "--car-id", "42"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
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
        yield pty, camera, camera.rsplit("/", 1)[0]
    finally:
        _stop(emu)


def _place(base: str, x: float, y: float, theta_deg: float = 0.0) -> None:
    req = urllib.request.Request(f"{base}/place?x={x}&y={y}&theta_deg={theta_deg}",
                                 method="POST")
    with urllib.request.urlopen(req, timeout=10) as resp:
        body = json.load(resp)
        assert resp.status == 200, body
        assert abs(body["x"] - x) < 1e-6 and abs(body["y"] - y) < 1e-6


def _strip(tmp_path: Path, levels: str) -> Path:
    assert subprocess.run([str(BIN / "calibrate"), "strip", "--out", str(tmp_path / "strip.png"),
                           "--levels", levels], capture_output=True, timeout=60).returncode == 0
    return tmp_path / "strip.toml"


@pytest.mark.slow
def test_collect_and_fit_recover_the_emulators_curve(tmp_path: Path) -> None:
    strip = _strip(tmp_path, "0:255:8")
    out = tmp_path / "samples.csv"
    placed = 0
    with _emulator(tmp_path, strip, camera_fps=1) as (pty, _, base):
        col = subprocess.Popen(
            [str(BIN / "calibrate"), "collect", "--link", pty, "--strip", str(strip),
             "--out", str(out), "--samples", "100", "--settle-ms", "100"],
            stdin=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1,
        )
        try:
            assert col.stdin is not None and col.stderr is not None
            col_err = _lines(col.stderr)
            while True:
                line = _next(col_err, "calibrate collect")
                if line.startswith("WROTE"):
                    break
                assert not line.startswith("calibrate: error"), line
                m = PLACE.match(line)
                if m:  # the user's hand, then Enter
                    _place(base, float(m.group(3)), float(m.group(4)))
                    col.stdin.write("\n")
                    col.stdin.flush()
                    placed += 1
            assert col.wait(timeout=30) == 0
        finally:
            _stop(col)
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
          f"(true {truth.knee_gray:g}) sigma_adc={cal.sigma_adc:.3f} (true {truth.noise_sigma:g})")
    assert rms < 2.0
    assert abs(cal.range_max_gray - truth.knee_gray) <= 5.0
    assert abs(cal.sigma_adc / truth.noise_sigma - 1.0) < 0.10


@pytest.mark.slow
def test_collect_with_the_camera_finds_the_patches(tmp_path: Path) -> None:
    strip_toml = _strip(tmp_path, "0:255:32")
    strip = load_strip(strip_toml)
    out = tmp_path / "samples.csv"
    order: list[int] = []
    with _emulator(tmp_path, strip_toml, camera_fps=10) as (pty, camera, base):
        col = subprocess.Popen(
            [str(BIN / "calibrate"), "collect", "--link", pty, "--strip", str(strip_toml),
             "--camera", camera, "--out", str(out), "--samples", "100", "--settle-ms", "100"],
            stdin=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, bufsize=1,
        )
        try:
            assert col.stderr is not None
            col_err = _lines(col.stderr)
            while True:
                line = _next(col_err, "calibrate collect --camera")
                if line.startswith("WROTE"):
                    break
                assert not line.startswith(("calibrate: error", "MOVED")), line
                if line.startswith("FIND"):  # the user's hand puts it on some unmeasured patch
                    left = [int(k) for k in re.findall(r"#(\d+)", line)]
                    k = left[len(left) // 2]
                    cx, cy = strip.patches[k].center
                    _place(base, cx + 1.5, cy - 1.0, theta_deg=37.0 * k)
                    order.append(k)
                elif line.startswith("ON"):
                    assert line.startswith(f"ON patch={order[-1]} ")
            assert col.wait(timeout=30) == 0
        finally:
            _stop(col)
    assert sorted(order) == list(range(9)) and order != sorted(order)
    s = read_samples(out)
    for p in strip.patches:
        sel = s.patch == p.index
        assert np.count_nonzero(sel) == 100 and set(s.gray[sel]) == {p.gray}
        # the readings are those of that patch: mean within 5 standard errors of the truth
        assert abs(float(np.mean(s.adc[sel])) - float(true_adc(p.gray))) < 5 * 12 / 10
