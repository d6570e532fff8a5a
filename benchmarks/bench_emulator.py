"""Emulator speed: lockstep simulated seconds per wall second with and without the camera,
and the camera's render time per frame."""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from firmware_sim.config import write_floor
from firmware_sim.world import WorldSettings, make_world
from protocol.codec import Encoder, StreamDecoder
from protocol.messages import Command

ROOT = Path(__file__).resolve().parents[1]
ARENA = ROOT / "arenas" / "paper-like.toml"
RUNS = 3
SIM_S = 20


def _floor(folder: Path) -> Path:
    yy, xx = np.mgrid[0:1400, 0:1400]
    g = 40 + 190 * np.exp(-((xx - 700) ** 2 + (yy - 700) ** 2) / (2 * 420.0 ** 2))
    return write_floor(folder / "floor.toml", g.astype(np.uint8), (140.0, 140.0))


def _mission(floor: Path, fps: float, jpeg: bool) -> float:
    """Wall seconds for SIM_S simulated seconds: a command every 100 ms, the ground side
    decoding everything, a camera frame every 1/fps s (fps = 0: none)."""
    w = make_world(ARENA, floor, (15.0, 15.0, 45.0), WorldSettings(seed=1, camera=fps > 0,
                                                                    keep_truth=False))
    enc, dec = Encoder(), StreamDecoder()
    frame_every = 1000.0 / fps if fps > 0 else float("inf")
    next_frame = 0.0 if fps > 0 else float("inf")
    cid = 1
    t0 = time.perf_counter()
    while w.t_ms < SIM_S * 1000:
        if w.t_ms % 100 == 0:
            w.send_to_car(enc.encode(Command(1, cid, 0.03 * ((cid // 20) % 3 - 1), 10.0),
                                     w.t_ms))
            cid += 1
        w.step(int(min(100 - w.t_ms % 100, max(1.0, next_frame - w.t_ms))))
        dec.feed(w.read_from_car(), w.t_ms)
        if w.t_ms >= next_frame:
            if jpeg:
                w.frame_jpeg()
            else:
                w.frame()
            next_frame += frame_every
    wall = time.perf_counter() - t0
    w.close()
    return wall


def _median(f: object, n: int = RUNS) -> float:
    assert callable(f)
    return statistics.median(f() for _ in range(n))


def run() -> str:
    with tempfile.TemporaryDirectory() as d:
        floor = _floor(Path(d))
        no_cam = _median(lambda: _mission(floor, 0, False))
        cam = _median(lambda: _mission(floor, 30, False))
        cam_jpeg = _median(lambda: _mission(floor, 30, True))
        w = make_world(ARENA, floor, (70.0, 70.0, 0.0), WorldSettings(seed=1))
        cam_obj = w.camera
        assert cam_obj is not None
        poses = [(float(x), float(y), float(t)) for x, y, t in
                 np.random.default_rng(0).uniform([5, 5, -3], [135, 135, 3], (60, 3))]

        def render_all() -> float:
            t0 = time.perf_counter()
            for i, p in enumerate(poses):
                cam_obj.render(*p, i / 30)
            return (time.perf_counter() - t0) / len(poses)

        frame = cam_obj.render(*poses[0], 0.0)

        def jpeg_all() -> float:
            t0 = time.perf_counter()
            for _ in poses:
                cam_obj.encode_jpeg(frame)
            return (time.perf_counter() - t0) / len(poses)

        def build() -> float:
            t0 = time.perf_counter()
            make_world(ARENA, floor, (70.0, 70.0, 0.0), WorldSettings(seed=2))
            return time.perf_counter() - t0

        render = _median(render_all, 5)
        jpg = _median(jpeg_all, 5)
        setup = _median(build, 3)
    rows = [
        ("lockstep, no camera", f"{SIM_S} sim s", f"{SIM_S / no_cam:.0f} sim s / wall s",
         f"{(SIM_S / no_cam):.0f}x real time"),
        ("lockstep, camera 30 fps (raw frames)", f"{SIM_S} sim s, {SIM_S * 30} frames",
         f"{SIM_S / cam:.1f} sim s / wall s", f"{no_cam / cam:.2f} of no-camera speed"),
        ("lockstep, camera 30 fps + JPEG", f"{SIM_S} sim s, {SIM_S * 30} frames",
         f"{SIM_S / cam_jpeg:.1f} sim s / wall s", f"{no_cam / cam_jpeg:.2f} of no-camera speed"),
        ("render one frame", "1280 x 720 gray", f"{render * 1000:.2f} ms",
         f"{render / jpg:.2f} x one JPEG encode"),
        ("JPEG encode one frame (baseline)", "1280 x 720, q 90", f"{jpg * 1000:.2f} ms", "1.00"),
        ("build a World with camera", "1400 x 1400 floor", f"{setup * 1000:.0f} ms",
         f"{setup / render:.0f} x one render"),
    ]
    lines = ["## Emulator (firmware_sim)", "",
             "| what | size | median | ratio |", "|---|---|---|---|"]
    lines += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows]
    lines += ["", f"Medians of {RUNS} runs (render and JPEG: 5 runs of 60 frames). Without the "
              f"camera a lockstep mission runs {SIM_S / no_cam:.0f} times faster than real time. "
              "The static background (floor, corner markers, lighting, blur) is drawn once; a "
              f"frame redraws only the car's region and adds noise ({render * 1000:.1f} ms); "
              f"JPEG encoding costs {jpg * 1000:.1f} ms more. At 30 frames per simulated second "
              "the camera, not the physics or the firmware, sets the lockstep speed."]
    return "\n".join(lines)
