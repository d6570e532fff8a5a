"""``groundstation check`` against ``firmware-sim`` as its own process (Zenoh on 127.0.0.1, the
emulator's MJPEG camera, the real tracker): it passes on a well set-up testbed, and each
failure (a marker covered, the tag missing, the link down, a signing mismatch, another car's
calibration, a camera file for another resolution) exits 1 naming it."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from groundstation.cli import main
from groundstation.sim.emuproc import EmulatorProcess, free_port
from tests.e2e.harness import ARENA, Prepared, emulator_args, prepare

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]


@pytest.fixture(scope="module")
def prep(tmp_path_factory: pytest.TempPathFactory) -> Prepared:
    return prepare(tmp_path_factory.mktemp("check-prep"))


def start_emulator(prep: Prepared, tmp: Path, extra: list[str] | None = None
                   ) -> EmulatorProcess:
    err = open(tmp / f"firmware-sim-{free_port()}.err", "w")  # noqa: SIM115
    return EmulatorProcess("zenoh", emulator_args(prep, tmp / "truth.jsonl", speedup=1.0,
                                                  extra=extra)).start(stderr=err)


@pytest.fixture(scope="module")
def emu(prep: Prepared, tmp_path_factory: pytest.TempPathFactory
        ) -> Iterator[EmulatorProcess]:
    e = start_emulator(prep, tmp_path_factory.mktemp("check-emu"))
    yield e
    e.stop()


def camera_file(path: Path, resolution: tuple[int, int]) -> Path:
    w, h = resolution
    path.write_text(f"format = 1\nresolution = [{w}, {h}]\n"
                    f"camera_matrix = [[760.0, 0.0, {w / 2}], [0.0, 760.0, {h / 2}], "
                    "[0.0, 0.0, 1.0]]\ndist_coeffs = [0.0, 0.0, 0.0, 0.0, 0.0]\n")
    return path


def check(capsys: pytest.CaptureFixture[str], prep: Prepared, tmp: Path, link: str,
          camera: str, *extra: str) -> tuple[int, dict[str, Any]]:
    capsys.readouterr()
    rc = main(["check", "--link", link, "--camera", camera, "--arena", str(ARENA),
               "--floor", str(prep.floor), "--calibration", str(prep.cal),
               "--warp", str(tmp / "warp.png"), "--json", *extra])
    out = json.loads(capsys.readouterr().out)
    return rc, out


def state(out: dict[str, Any], name: str) -> dict[str, Any]:
    return next(c for c in out["checks"] if c["name"] == name)


def test_check_passes_on_the_emulator(emu: EmulatorProcess, prep: Prepared, tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    import cv2

    rc, out = check(capsys, prep, tmp_path, emu.ground_link, emu.camera_url,
                    "--camera-calibration", str(camera_file(tmp_path / "cam.toml",
                                                            (1280, 720))))
    assert rc == 0, out
    assert out["ok"] is True and out["failed"] == []
    assert {c["name"] for c in out["checks"] if c["state"] == "pass"} == {
        "camera", "camera-calibration", "markers", "homography", "tag", "link", "signing",
        "status", "calibration", "warp"}
    assert state(out, "homography")["values"]["rms_mm"] < 3.0
    tag = state(out, "tag")["values"]
    assert abs(tag["x"] - 45.0) < 1.0 and abs(tag["y"] - 55.0) < 1.0   # the emulator's start
    link = state(out, "link")["values"]
    assert link["car_id"] == 1 and link["rtt_ms_median"] is not None and link["loss"] < 0.2
    assert state(out, "status")["values"]["battery_mv"] > 3500
    warp = cv2.imread(str(tmp_path / "warp.png"))
    assert warp is not None and warp.shape == (720, 1280, 3)
    assert state(out, "warp")["values"]["floor_pixels"] > 100_000    # the floor covers it


def test_a_covered_marker_fails_markers(prep: Prepared, tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    e = start_emulator(prep, tmp_path, ["--cover-marker", "2"])
    try:
        rc, out = check(capsys, prep, tmp_path, e.ground_link, e.camera_url)
    finally:
        e.stop()
    assert rc == 1
    assert "markers" in out["failed"] and "homography" in out["failed"]
    m = state(out, "markers")
    assert "marker 2 not seen" in m["detail"] and m["values"]["missing"] == [2]
    assert state(out, "link")["state"] == "pass"


def test_a_missing_tag_fails_tag(prep: Prepared, tmp_path: Path,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    e = start_emulator(prep, tmp_path, ["--occlude", "0:100000"])
    try:
        rc, out = check(capsys, prep, tmp_path, e.ground_link, e.camera_url)
    finally:
        e.stop()
    assert rc == 1 and out["failed"] == ["tag"], out
    assert "roof tag 10 not seen" in state(out, "tag")["detail"]


def test_link_down_fails_link(emu: EmulatorProcess, prep: Prepared, tmp_path: Path,
                              capsys: pytest.CaptureFixture[str]) -> None:
    dead = f"zenoh://testbed/car?mode=peer&connect=tcp/127.0.0.1:{free_port()}"
    rc, out = check(capsys, prep, tmp_path, dead, emu.camera_url)
    assert rc == 1
    assert "link" in out["failed"]
    assert "nothing valid from the car" in state(out, "link")["detail"]
    assert state(out, "markers")["state"] == "pass"      # the camera is fine


def test_signing_mismatch_fails_signing(prep: Prepared, tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    car_key, other_key = tmp_path / "car.key", tmp_path / "other.key"
    assert main(["keygen", "--out", str(car_key)]) == 0
    assert main(["keygen", "--out", str(other_key)]) == 0
    e = start_emulator(prep, tmp_path, ["--key", str(car_key)])
    try:
        rc, out = check(capsys, prep, tmp_path, e.ground_link, e.camera_url)
        rc2, out2 = check(capsys, prep, tmp_path, e.ground_link, e.camera_url,
                          "--key", str(other_key))
        rc3, out3 = check(capsys, prep, tmp_path, e.ground_link, e.camera_url,
                          "--key", str(car_key))
    finally:
        e.stop()
    assert rc == 1 and "signing" in out["failed"]
    assert "requires signed commands" in state(out, "signing")["detail"]
    assert rc2 == 1 and "signing" in out2["failed"]
    assert "another key" in state(out2, "signing")["detail"]
    assert rc3 == 0, out3                      # the right key passes
    assert state(out3, "signing")["values"]["car_signs"] is True


def test_another_cars_calibration_fails_calibration(prep: Prepared, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    e = start_emulator(prep, tmp_path, ["--car-id", "7"])
    try:
        rc, out = check(capsys, prep, tmp_path, e.ground_link, e.camera_url)
    finally:
        e.stop()
    assert rc == 1 and out["failed"] == ["calibration"], out
    assert "is of car 1, this is car 7" in state(out, "calibration")["detail"]


def test_a_camera_file_for_another_resolution_fails(emu: EmulatorProcess, prep: Prepared,
                                                     tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    rc, out = check(capsys, prep, tmp_path, emu.ground_link, emu.camera_url,
                    "--camera-calibration", str(camera_file(tmp_path / "cam.toml",
                                                            (1920, 1080))))
    assert rc == 1 and out["failed"] == ["camera-calibration"], out
    assert "for 1920x1080, the camera sends 1280x720" in \
        state(out, "camera-calibration")["detail"]
