"""Emulator speed: lockstep simulated seconds per wall second with and without the camera,
the camera's render time per frame, and whole ``groundstation sim`` missions in lockstep with
and without the camera (raw frames, the default, and JPEG frames, as before).

The whole missions are the scorecard's paper-like mission (``arenas/paper-like.toml``, its
source, the scorecard's start (15, 15, 45 deg), Bayesian mode, seed 0) through
``groundstation.mission.simulate``: the emulator as its own ``firmware-sim --lockstep``
process, the ground station's tracker on every frame (30 fps). The no-camera baseline runs the
same mission with ``simulate(camera=False)``: the emulator without its camera and the executive
given the true pose each step (nothing rendered, nothing tracked). The three are interleaved,
``MISSION_RUNS`` times each, in the same run; medians. ``BENCH_MISSION_RUNS`` overrides."""

from __future__ import annotations

import math
import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from firmware_sim.config import write_floor
from firmware_sim.world import WorldSettings, make_world
from protocol.codec import Encoder, StreamDecoder
from protocol.messages import Command

ROOT = Path(__file__).resolve().parents[1]
ARENA = ROOT / "arenas" / "paper-like.toml"
RUNS = 3
SIM_S = 20
MISSION_RUNS = int(os.environ.get("BENCH_MISSION_RUNS", "2"))
#: (label, simulate keyword arguments)
MISSION_MODES: list[tuple[str, dict[str, bool]]] = [
    ("no camera (true poses; baseline)", {"camera": False}),
    ("camera 30 fps, raw frames (default)", {}),
    ("camera 30 fps, JPEG frames (`--camera-jpeg`: the frames as before)", {"jpeg_frames": True}),
    ("camera 30 fps, raw frames, the emulator a process of its own (no spare: a single "
     "mission's setup)", {"spare": False}),
]


def _floor(folder: Path) -> Path:
    yy, xx = np.mgrid[0:1400, 0:1400]
    g = 40 + 190 * np.exp(-((xx - 700) ** 2 + (yy - 700) ** 2) / (2 * 420.0 ** 2))
    # named for ARENA: firmware-sim (the start-to-READY rows) refuses a floor of another arena
    return write_floor(folder / "floor.toml", g.astype(np.uint8), (140.0, 140.0),
                       arena=ARENA.stem)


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


def _cpu() -> tuple[float, float]:
    """CPU s of this process (the ground station and its planning thread) and of its
    waited-for children (the emulator, waited for when the mission ends)."""
    t = os.times()
    return t.user + t.system, t.children_user + t.children_system


def _whole_missions(folder: Path) -> dict[str, list[dict[str, Any]]]:
    """The scorecard's paper-like mission in every mode of MISSION_MODES, interleaved."""
    from groundstation.eval.scorecard import arena_start
    from groundstation.mission.lockstep import simulate
    from groundstation.planning.arena import load_arena

    a = load_arena(ARENA)
    assert a.source is not None
    src = (float(a.source.position[0]), float(a.source.position[1]))
    x, y, th = arena_start(ARENA)
    out: dict[str, list[dict[str, Any]]] = {label: [] for label, _ in MISSION_MODES}
    # two missions first, not measured: the first fills the caches (floor, calibration,
    # numba), the second starts the spare emulator the first measured mission takes (as
    # every mission of a scorecard after its first does; the last mode goes without)
    for _ in range(2):
        simulate(arena=ARENA, source=src, start=(x, y, math.degrees(th)), algorithm="bayes",
                 cache=folder / "cache", say=lambda _m: None, camera=False, spare=True)
    for _ in range(MISSION_RUNS):
        for label, kw in MISSION_MODES:
            (g0, e0), t0 = _cpu(), time.perf_counter()
            r = simulate(arena=ARENA, source=src, start=(x, y, math.degrees(th)),
                         algorithm="bayes", cache=folder / "cache", say=lambda _m: None,
                         camera=kw.get("camera", True),
                         jpeg_frames=kw.get("jpeg_frames", False),
                         spare=kw.get("spare", True))
            r["bench_wall_s"] = time.perf_counter() - t0
            g1, e1 = _cpu()
            r["bench_cpu_gs_s"], r["bench_cpu_emu_s"] = g1 - g0, e1 - e0
            r["bench_cpu_s"] = r["bench_cpu_gs_s"] + r["bench_cpu_emu_s"]
            out[label].append(r)
    return out


def _startups(floor: Path, n: int = 5) -> tuple[float, float]:
    """Median wall s from starting ``firmware-sim --lockstep`` (with its camera) to its
    READY: a process of its own, and a spare started 1 s before (imports done), interleaved."""
    from groundstation.resources import testbed
    from groundstation.sim.lockstep import LockstepClient, start_spare

    args = ["--arena", str(ARENA), "--floor", str(floor), "--testbed", str(testbed()),
            "--start", "15,15,45"]
    own: list[float] = []
    spare: list[float] = []
    for _ in range(n):
        for out, use in ((own, False), (spare, True)):
            if use:
                start_spare()
                time.sleep(1.0)
            t0 = time.perf_counter()
            with LockstepClient(args, use_spare=use) as sim:
                out.append(time.perf_counter() - t0)
                assert sim.spare == use
    return statistics.median(own), statistics.median(spare)


def _mission_table(runs: dict[str, list[dict[str, Any]]]) -> tuple[list[str], list[str]]:
    """(rows of the whole-mission table, the growth-table row)."""
    med = statistics.median
    base_label = MISSION_MODES[0][0]
    speed = {label: med(r["virtual_s"] / r["bench_wall_s"] for r in rs)
             for label, rs in runs.items()}
    loop = {label: med(r["virtual_s"] / max(r["wall_lockstep_s"] - r["wall_planning_wait_s"],
                                            1e-9) for r in rs)
            for label, rs in runs.items()}
    cpu = {label: med(r["virtual_s"] / r["bench_cpu_s"] for r in rs)
           for label, rs in runs.items()}
    rows = []
    for label, rs in runs.items():
        r0 = rs[0]
        te = r0["tracking_error_cm"]
        track = ("-" if not te["n"] else
                 f"{10 * med(r['tracking_error_cm']['median'] for r in rs):.2f} / "
                 f"{10 * med(r['tracking_error_cm']['p95'] for r in rs):.2f} mm")
        rows.append(
            f"| {label} | {r0['virtual_s']:.1f} s | "
            f"{med(r['bench_wall_s'] for r in rs):.1f} s "
            f"(planning {med(r['wall_planning_wait_s'] for r in rs):.1f} s) | "
            f"{speed[label]:.2f}x | {speed[label] / speed[base_label]:.2f} | "
            f"{loop[label]:.1f}x | {loop[label] / loop[base_label]:.2f} | "
            f"{med(r['bench_cpu_s'] for r in rs):.1f} s ({cpu[label]:.2f} sim s / CPU s; "
            f"{cpu[label] / cpu[base_label]:.2f}) | "
            f"{med(r['bench_cpu_gs_s'] / r['virtual_s'] for r in rs):.3f} / "
            f"{med(r['bench_cpu_emu_s'] / r['virtual_s'] for r in rs):.3f} | {track} | "
            f"{med(r['error_cm'] for r in rs):.2f} cm, {r0['stops']} stops, "
            f"{'success' if all(r['success'] for r in rs) else 'FAILED'} |")
    cam, cold = MISSION_MODES[1][0], MISSION_MODES[3][0]
    growth = [f"| lockstep speed, whole paper-like mission ({runs[cam][0]['virtual_s']:.0f} "
              f"sim s, 30 fps) | without camera {speed[base_label]:.2f}x, with camera "
              f"{speed[cam]:.2f}x real time (ratio {speed[cam] / speed[base_label]:.2f}); "
              f"lockstep alone (planning waits taken out) {loop[base_label]:.1f}x and "
              f"{loop[cam]:.1f}x (ratio {loop[cam] / loop[base_label]:.2f}); per CPU second "
              f"(both processes, planning included) {cpu[base_label]:.2f} and "
              f"{cpu[cam]:.2f} sim s (ratio {cpu[cam] / cpu[base_label]:.2f}); with the "
              f"camera and the emulator a process of its own (a single mission) "
              f"{speed[cold]:.2f}x |"]
    return rows, growth


def run() -> str:
    with tempfile.TemporaryDirectory() as d:
        missions = _whole_missions(Path(d))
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
        slots = [np.zeros_like(frame), np.zeros_like(frame)]

        def prefill_all() -> float:
            t0 = time.perf_counter()
            for i in range(len(poses)):
                cam_obj.prefill(slots[i % 2], i / 30)
            return (time.perf_counter() - t0) / len(poses)

        def prefilled_all() -> float:
            """The car's region into a slot prefilled for the frame's time (what the
            lockstep server does while the ground station waits)."""
            total = 0.0
            for i, p in enumerate(poses):
                cam_obj.prefill(slots[i % 2], i / 30)
                t0 = time.perf_counter()
                cam_obj.render(*p, i / 30, out=slots[i % 2])
                total += time.perf_counter() - t0
            return total / len(poses)

        def still_all() -> float:
            """A car standing still (every frame at the pose of the one before, as during a
            stop's dwell): its region is kept from the frame before, the gain and the pixel
            noise are the frame's own."""
            total = 0.0
            for i in range(len(poses)):
                cam_obj.prefill(slots[i % 2], i / 30)
                t0 = time.perf_counter()
                cam_obj.render(*poses[0], i / 30, out=slots[i % 2])
                total += time.perf_counter() - t0
            return total / len(poses)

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
        prefill = _median(prefill_all, 5)
        prefilled = _median(prefilled_all, 5)
        still = _median(still_all, 5)
        jpg = _median(jpeg_all, 5)
        setup = _median(build, 3)
        own, spare = _startups(floor)
    rows = [
        ("lockstep, no camera", f"{SIM_S} sim s", f"{SIM_S / no_cam:.0f} sim s / wall s",
         f"{(SIM_S / no_cam):.0f}x real time"),
        ("lockstep, camera 30 fps (raw frames)", f"{SIM_S} sim s, {SIM_S * 30} frames",
         f"{SIM_S / cam:.1f} sim s / wall s", f"{no_cam / cam:.2f} of no-camera speed"),
        ("lockstep, camera 30 fps + JPEG", f"{SIM_S} sim s, {SIM_S * 30} frames",
         f"{SIM_S / cam_jpeg:.1f} sim s / wall s", f"{no_cam / cam_jpeg:.2f} of no-camera speed"),
        ("render one frame", "1280 x 720 gray", f"{render * 1000:.2f} ms",
         f"{render / jpg:.2f} x one JPEG encode"),
        ("render into a slot prefilled for its time (the car's region only: what a "
         "lockstep STEP waits for)", "1280 x 720 gray", f"{prefilled * 1000:.2f} ms",
         f"{prefilled / render:.2f} x one render"),
        ("the same, the car standing still (its region kept from the frame before: only "
         "the gain and the noise are new)", "1280 x 720 gray", f"{still * 1000:.2f} ms",
         f"{still / prefilled:.2f} x a moving car's"),
        ("prefill a slot (background, lighting, noise of the next frame; while the ground "
         "station tracks)", "1280 x 720 gray", f"{prefill * 1000:.2f} ms",
         f"{prefill / render:.2f} x one render"),
        ("JPEG encode one frame (baseline)", "1280 x 720, q 90", f"{jpg * 1000:.2f} ms", "1.00"),
        ("build a World with camera", "1400 x 1400 floor", f"{setup * 1000:.0f} ms",
         f"{setup / render:.0f} x one render"),
        ("start `firmware-sim --lockstep` with its camera to READY: a process of its own "
         "(baseline)", "1400 x 1400 floor", f"{own * 1000:.0f} ms", "1.00"),
        ("the same from a spare started 1 s before (imports done: the World only)",
         "1400 x 1400 floor", f"{spare * 1000:.0f} ms", f"{spare / own:.2f}"),
    ]
    lines = ["## Emulator (firmware_sim)", "",
             "| what | size | median | ratio |", "|---|---|---|---|"]
    lines += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows]
    lines += ["", f"Medians of {RUNS} runs (render and JPEG: 5 runs of 60 frames). Without the "
              f"camera a lockstep mission runs {SIM_S / no_cam:.0f} times faster than real time. "
              "The static background (floor, corner markers, lighting, blur) is drawn once; a "
              f"frame redraws only the car's region and adds noise ({render * 1000:.1f} ms); "
              f"JPEG encoding costs {jpg * 1000:.1f} ms more. At 30 frames per simulated second "
              "the camera, not the physics or the firmware, sets the lockstep speed of the "
              "World alone. In a whole mission the frames go raw (no JPEG) through a file "
              "both processes map, with two frame slots: while the ground station tracks the "
              "frame in one, the emulator prefills the other with the next frame's "
              "background, lighting and noise, so that a STEP waits only for the car's "
              "region; the ground station reads the slot without a copy, the tracker "
              "searches a region around the predicted tag, and the planning worker's jobs "
              "run beside the next step (the loop waits for them just before the tick); "
              f"whole missions: {MISSION_RUNS} runs of each mode, interleaved, medians; "
              "'planning waits out' divides the simulated time by the lockstep loop's wall "
              "time minus the time it waited for the planning worker (HJ solves, Bayesian "
              "decisions and updates), which costs no simulated time. The first three "
              "modes run with `simulate(spare=True)`: each mission starts the next one's "
              "emulator during its first wait for a decision or a plan (a spare: its imports "
              "done, it waits for its options), so that a mission's setup waits only for the "
              "World; the last mode starts its own, as `groundstation sim` does. A car standing "
              "still is drawn once: its frames are the background, gain and noise of their "
              "time over the car's region kept from the frame before (the same bytes)."]
    m_rows, growth = _mission_table(missions)
    lines += ["", "Whole missions in lockstep (`groundstation sim`: the scorecard's paper-like "
              "mission, Bayesian mode, seed 0; wall time from the call to the result, "
              "setup included):", "",
              "| mission | simulated | wall (of which waiting for planning) | sim s / wall s "
              "| ratio to no camera | lockstep alone, planning waits out | ratio | CPU, both "
              "processes (ratio) | CPU s per sim s: ground station (planning thread "
              "included) / emulator | tracking error median / p95 | estimate |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    lines += m_rows
    lines += ["", "### Growth table: lockstep speed with and without the camera", "",
              "| what | measured |", "|---|---|", *growth]
    return "\n".join(lines)


if __name__ == "__main__":
    print(run())
