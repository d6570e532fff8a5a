"""Camera frames in the lockstep exchange (``firmware-sim --lockstep`` as its own process, the
ground station's client): raw frames through the pipe, raw frames through the shared frame file
(MAP) and JPEG frames are the same rendered picture; the tracker (real OpenCV) finds the car on
a raw frame where the emulator says it is; a bad MAP is refused in one line, exit 2; the
no-camera speed baseline of ``simulate`` runs a whole mission without rendering a frame."""

from __future__ import annotations

import dataclasses
import math
import os
import tempfile
from pathlib import Path

import numpy as np
import pytest

from groundstation.mission.lockstep import DEFAULT_TESTBED, cached_floor, simulate
from groundstation.sim.lockstep import LockstepClient, LockstepError, Stepped, start_spare
from groundstation.vision.testbed import load_testbed
from groundstation.vision.tracker import TagTracker
from protocol.codec import Encoder
from protocol.messages import Command

ROOT = Path(__file__).resolve().parents[2]
ARENA = ROOT / "arenas" / "paper-like.toml"
SOURCE = (70.21, 70.21)

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]


@pytest.fixture(scope="module")
def floor(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return cached_floor(ARENA, SOURCE, 1.0, tmp_path_factory.mktemp("floors"))


def _session(floor: Path, mode: str) -> tuple[Stepped, list[Stepped]]:
    """Drive 1 s straight on, then ask for frames: (a frame after the drive,
    frames of the next three 1/30 s steps, then of three more steps of 33, 34, 33 ms;
    with mode "shared" those three read as views of the file's two slots, checked here to
    alternate and handed back as copies taken at once)."""
    args = ["--arena", str(ARENA), "--floor", str(floor), "--testbed", str(DEFAULT_TESTBED),
            "--start", "45,55,0", "--seed", "7"]
    enc = Encoder()
    with LockstepClient(args) as sim:
        if mode in ("shared", "shared1"):
            assert sim.map_frames(slots=1 if mode == "shared1" else 2)
        raw = mode != "jpeg"
        for cid in range(1, 11):
            sim.step(100, enc.encode(Command(0x5E55_1D01, cid, 0.0, 12.0), 0))
        first = sim.step(0, frame=True, truth=True, raw=raw)
        more = [sim.step(33, frame=True, truth=True, raw=raw) for _ in range(3)]
        pix = []
        for adv in (33, 34, 33):
            v = sim.step(adv, frame=True, raw=raw, view=True)
            p = v.image()
            assert p is not None
            pix.append(p)
            more.append(dataclasses.replace(v, pixels=p.copy()))      # copied at once
        if mode == "shared":
            a, b, c = pix
            assert not np.shares_memory(a, b) and np.shares_memory(a, c)   # slot 0, 1, 0
            assert not a.flags.writeable
    return first, more


def test_raw_shared_and_jpeg_frames_are_the_same_picture(floor: Path) -> None:
    by_mode = {m: _session(floor, m) for m in ("pipe", "shared", "shared1", "jpeg")}
    pipe, shared, jpeg = (by_mode[m][0] for m in ("pipe", "shared", "jpeg"))
    # every frame the same bytes through the pipe, the two-slot file (the emulator prefills
    # the next frame's background and noise in the other slot) and a one-slot file
    for i, st in enumerate(by_mode["pipe"][1]):
        want = st.image()
        assert want is not None
        for m in ("shared", "shared1"):
            got = by_mode[m][1][i].image()
            assert got is not None and np.array_equal(got, want), (m, i)
    assert pipe.raw_shape == (720, 1280) and len(pipe.jpeg) == 720 * 1280
    assert shared.pixels is not None and shared.jpeg == b""          # nothing in the pipe
    assert jpeg.raw_shape is None and 0 < len(jpeg.jpeg) < 720 * 1280 // 2
    a, b, c = pipe.image(), shared.image(), jpeg.image()
    assert a is not None and b is not None and c is not None
    assert np.array_equal(a, b)                  # the same bytes, only the way differs
    diff = np.abs(a.astype(np.int16) - c.astype(np.int16))
    assert 0 < float(diff.mean()) < 2.5 and int(diff.max()) < 40    # JPEG's loss only
    assert pipe.frame_t_ms == shared.frame_t_ms == jpeg.frame_t_ms == pipe.t_ms
    # the car drove: later frames differ from the first where the car is, not elsewhere
    later = by_mode["shared"][1][2].image()
    assert later is not None
    moved = np.abs(later.astype(np.int16) - b.astype(np.int16)) > 20
    assert 50 < int(moved.sum()) < 720 * 1280 // 50


def test_the_tracker_finds_the_car_on_raw_frames_where_the_emulator_says(floor: Path) -> None:
    first, more = _session(floor, "shared")
    tracker = TagTracker(load_testbed(DEFAULT_TESTBED))
    errs = []
    for st in (first, *more[:3]):
        img = st.image()
        assert img is not None and st.truth is not None
        res = tracker.process(img, st.t_ms / 1000.0)
        assert res.pose is not None, res.status
        errs.append(math.hypot(res.pose.x - st.truth["x"], res.pose.y - st.truth["y"]))
        dth = math.remainder(res.pose.theta - math.radians(st.truth["theta_deg"]), math.tau)
        assert abs(dth) < math.radians(0.5)
    assert max(errs) < 0.05, errs                              # cm
    assert tracker.counts.get("roi", 0) == 3                   # after the first, in the ROI


def test_a_map_of_a_file_too_small_is_refused_in_one_line(floor: Path) -> None:
    args = ["--arena", str(ARENA), "--floor", str(floor), "--start", "45,55,0"]
    fd, path = tempfile.mkstemp(suffix=".gray")
    os.write(fd, b"\0" * 1000)
    os.close(fd)
    try:
        with LockstepClient(args) as sim:
            from groundstation.sim.lockstep import MAP
            sim._write(MAP, path.encode())
            with pytest.raises(LockstepError, match=r"smaller than a 1280 x 720 frame"):
                sim._read()
            assert sim.proc.wait(timeout=30) == 2
    finally:
        os.unlink(path)


def test_the_no_camera_baseline_runs_a_mission_without_frames(floor: Path) -> None:
    r = simulate(arena=ARENA, source=SOURCE, start=(45.0, 55.0, 0.0), algorithm="bayes",
                 seed=1, say=lambda _m: None, camera=False, spare=True)
    assert r["phase"] == "done" and r["success"] is True and r["error_cm"] <= 6.0
    assert r["camera"]["frames"] == 0 and r["tracking_error_cm"]["n"] == 0
    assert r["tracker_lost_frames"] == 0
    assert 0 <= r["wall_planning_wait_s"] <= r["wall_lockstep_s"] <= r["wall_s"]
    assert r["emulator_spare"] is False
    # the spare that mission started (for the next one) runs the options a client hands it:
    # the same world as a process of its own; then none is left, and a bad option handed to
    # a new spare fails in one line as on the command line
    args = ["--arena", str(ARENA), "--floor", str(floor), "--testbed", str(DEFAULT_TESTBED),
            "--start", "45,55,0", "--seed", "7", "--no-camera"]
    with LockstepClient(args, use_spare=True) as sim:
        assert sim.spare and sim.info["camera"] is None and sim.info["start"][:2] == [45, 55]
        tr = sim.step(100, truth=True).truth
        assert tr is not None and tr["t_ms"] == 100 and tr["x"] == 45.0
    with LockstepClient(args, use_spare=True) as sim:
        assert not sim.spare
    start_spare()
    with pytest.raises(LockstepError, match=r"^firmware-sim: error: .*--seed"):
        LockstepClient([*args[:-3], "--seed", "x"], use_spare=True)
