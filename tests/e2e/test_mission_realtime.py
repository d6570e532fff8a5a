"""End to end: ``firmware-sim`` as its own real-time process (``--speedup``), the ground station
in this process over a real pty or Zenoh on 127.0.0.1, the camera through the emulator's MJPEG
stream and the real tracker. Each test runs a whole (short) mission and checks it against the
emulator's truth log."""

from __future__ import annotations

import itertools
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from groundstation.io.log import read_log
from groundstation.sim.emuproc import EmulatorProcess, free_port
from tests.e2e.harness import (
    ARENA,
    START,
    Prepared,
    check_frames_against_truth,
    emulator_args,
    error_cm,
    mission,
    prepare,
    truth_records,
)

pytestmark = [pytest.mark.slow, pytest.mark.timeout(400)]


@pytest.fixture(scope="module")
def prep(tmp_path_factory: pytest.TempPathFactory) -> Prepared:
    return prepare(tmp_path_factory.mktemp("e2e-prep"))


def run_case(prep: Prepared, tmp: Path, link: str, extra: list[str] | None = None
             ) -> tuple[dict[str, Any], Path, Path, list[str]]:
    truth = tmp / "truth.jsonl"
    log = tmp / "mission.mcap"
    lines: list[str] = []
    with open(tmp / "firmware-sim.err", "w") as err:
        emu = EmulatorProcess(link, emulator_args(prep, truth, extra=extra)).start(stderr=err)
        try:
            s = mission(prep, emu, log, lines=lines)
        finally:
            emu.stop()
            (tmp / "mission.txt").write_text("\n".join(lines) + "\n")
    return s, truth, log, lines


def run_case_ground_first(prep: Prepared, tmp: Path, extra: list[str],
                          during: Callable[[EmulatorProcess, threading.Event], None]
                          | None = None) -> tuple[dict[str, Any], Path, Path, list[str]]:
    """Zenoh, with the ground station started first (fixed ports; it connects when the
    emulator comes up), so that the emulator's clock, on which the fault windows are
    scheduled, starts when the ground station is ready."""
    truth = tmp / "truth.jsonl"
    log = tmp / "mission.mcap"
    lines: list[str] = []
    port, cam_port = free_port(), free_port()
    emu = EmulatorProcess("zenoh", emulator_args(prep, truth, extra=[
        "--camera-port", str(cam_port), *extra]), port=port)
    emu.ground_link = f"zenoh://{emu.prefix}?mode=peer&connect=tcp/127.0.0.1:{port}"
    emu.camera_url = f"http://127.0.0.1:{cam_port}/stream.mjpg"
    result: dict[str, Any] = {}
    th = threading.Thread(target=lambda: result.update(mission(prep, emu, log, lines=lines)),
                          daemon=True)
    th.start()
    done = threading.Event()
    helper: threading.Thread | None = None
    err = open(tmp / "firmware-sim.err", "w")  # noqa: SIM115
    try:
        deadline = time.monotonic() + 120
        while not any("waiting for the first pose" in ln for ln in lines):
            assert th.is_alive() and time.monotonic() < deadline, lines
            time.sleep(0.02)
        link, cam = emu.ground_link, emu.camera_url
        emu.start(stderr=err)
        assert (emu.ground_link, emu.camera_url) == (link, cam)
        if during is not None:
            helper = threading.Thread(target=during, args=(emu, done), daemon=True)
            helper.start()
        th.join(timeout=300)
        assert not th.is_alive()
    finally:
        done.set()
        if helper is not None:
            helper.join(timeout=30)
        emu.stop()
        err.close()
        (tmp / "mission.txt").write_text("\n".join(lines) + "\n")
    return result, truth, log, lines


def end_record(truth: Path) -> dict[str, Any]:
    ends = [r for r in truth_records(truth) if r.get("type") == "end"]
    assert ends, "the emulator wrote no end record"
    return ends[-1]


def assert_mission_ok(s: dict[str, Any], truth: Path, lines: list[str]) -> None:
    assert s["phase"] == "done", "\n".join(lines[-15:])
    assert error_cm(s) <= 6.0, (s["estimate"], "\n".join(lines[-15:]))
    assert end_record(truth)["collisions"] == 0


def positions(truth: Path) -> list[tuple[float, float, float]]:
    return [(r["t_ms"] / 1000.0, r["x"], r["y"]) for r in truth_records(truth)
            if r.get("type") == "adc"]


def moved(pos: list[tuple[float, float, float]], t0: float, t1: float) -> float:
    seg = [(x, y) for t, x, y in pos if t0 <= t <= t1]
    return sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in itertools.pairwise(seg))


def test_mission_over_a_real_pty(prep: Prepared, tmp_path: Path) -> None:
    s, truth, log, lines = run_case(prep, tmp_path, "pty")
    assert_mission_ok(s, truth, lines)
    logged, dropped, span = check_frames_against_truth(log, truth)
    assert dropped == 0 and logged == span > 100
    # the log of a real-time mission is enough to replay it (files embedded, arena without
    # its source), and the replayed strategy, fed the samples and stops the live one got in
    # the same order (the log's /mission/samples), comes to the same estimate (it once
    # dropped the last leg's samples: 3.9 cm apart; then placed them anew: 0-1.6 cm)
    from groundstation.mission.replay import read_metadata, replay

    md = read_metadata(log)
    assert md["mode"] == "run" and "[source]" not in md["arena_toml"]
    rep = replay(log, say=lambda _s: None)
    assert rep["stops"] == len([ln for ln in lines if "] stop " in ln])
    assert rep["samples_used"] == s["samples_used"]
    assert rep["estimate"] == pytest.approx(s["estimate"], abs=1e-6)


def test_mission_over_zenoh(prep: Prepared, tmp_path: Path) -> None:
    s, truth, log, lines = run_case(prep, tmp_path, "zenoh")
    assert_mission_ok(s, truth, lines)
    logged, dropped, span = check_frames_against_truth(log, truth)
    assert dropped == 0 and logged == span > 100


def test_30_percent_loss_with_100_ms_jitter(prep: Prepared, tmp_path: Path) -> None:
    s, truth, log, lines = run_case(prep, tmp_path, "zenoh",
                                    ["--loss", "0.3", "--jitter-ms", "100"])
    assert_mission_ok(s, truth, lines)
    _logged, dropped, span = check_frames_against_truth(log, truth)
    assert 0.2 < dropped / span < 0.4


def test_3_s_blackout_holds_the_car_and_the_mission_resumes(prep: Prepared,
                                                             tmp_path: Path) -> None:
    # the blackout is injected when the car is seen driving (POST /fault on the emulator),
    # not at a fixed time: on a loaded machine the mission may not have started by then
    injected: dict[str, Any] = {}

    def blackout_while_driving(emu: EmulatorProcess, stop: threading.Event) -> None:
        base = emu.camera_url.rsplit("/", 1)[0]
        while not stop.is_set():
            with urllib.request.urlopen(base + "/truth", timeout=5) as r:
                if abs(json.loads(r.read())["v"]) > 3.0:
                    break
            stop.wait(0.02)
        else:
            return
        req = urllib.request.Request(base + "/fault?blackout=3", method="POST")
        with urllib.request.urlopen(req, timeout=5) as r:
            injected.update(json.loads(r.read()))

    s, truth, log, lines = run_case_ground_first(prep, tmp_path, [],
                                                 during=blackout_while_driving)
    assert injected, "the car never drove: no blackout was injected"
    t0, t1 = injected["blackout"]
    assert t1 - t0 == pytest.approx(3.0)
    recs = truth_records(truth)
    assert [(r["t_ms"] / 1000.0, r["on"]) for r in recs if r.get("type") == "blackout"][:2] \
        == [(pytest.approx(t0, abs=0.011), True), (pytest.approx(t1, abs=0.011), False)]
    modes = [r for r in recs if r.get("type") == "mode"]
    before = [r["mode"] for r in modes if r["t_ms"] / 1000.0 < t0]
    assert before and before[-1] == "DRIVING", before
    # driving when the radio went quiet: the watchdog must stop it within 0.5 s
    failsafe = [r["t_ms"] / 1000.0 for r in modes
                if r.get("mode") == "FAILSAFE" and t0 <= r["t_ms"] / 1000.0 <= t1]
    assert failsafe, "the car never stopped during the blackout"
    assert failsafe[0] - t0 <= 0.55
    pos = positions(truth)
    assert moved(pos, t0 + 0.55 + 0.3, t1) < 0.5        # held (0.3 s to brake)
    driven_after = [r for r in recs if r.get("type") == "command" and r["t_ms"] / 1000 > t1
                    and r["speed"] != 0.0]
    assert driven_after, "the car never drove again after the blackout"
    assert_mission_ok(s, truth, lines)
    assert any("link degraded" in ln or "link lost" in ln for ln in lines)
    check_frames_against_truth(log, truth)


def test_tag_hidden_2_s_holds_and_resumes(prep: Prepared, tmp_path: Path) -> None:
    # 2 s occlusions every 8 s, so that some fall while the car drives whatever the
    # mission's pace on a loaded machine
    windows = [(6.0 + 8.0 * i, 8.0 + 8.0 * i) for i in range(6)]
    extra = [a for t0, t1 in windows for a in ("--occlude", f"{t0}:{t1}")]
    s, truth, _log, lines = run_case_ground_first(prep, tmp_path, extra)
    recs = truth_records(truth)
    cmds = [r for r in recs if r.get("type") == "command"]
    t_end = max(r["t_ms"] for r in recs) / 1000.0
    driving_hidden = 0
    for t0, t1 in windows:
        if t1 > t_end:
            break
        # every command the car executed once the tag had been unseen for > 0.3 s (+ latency)
        during = [r for r in cmds if t0 + 0.5 <= r["t_ms"] / 1000.0 <= t1]
        assert all(r["speed"] == 0.0 for r in during), (t0, during[:3])
        before = [r for r in cmds if t0 - 0.5 <= r["t_ms"] / 1000.0 < t0]
        after = [r for r in cmds if t1 < r["t_ms"] / 1000.0 and r["speed"] != 0.0]
        if any(r["speed"] != 0.0 for r in before) and after:
            driving_hidden += 1     # driving when the tag disappeared, driving again after
    assert driving_hidden >= 1, "no occlusion fell while the car was driving"
    assert any("stale-pose" in ln for ln in lines)
    assert_mission_ok(s, truth, lines)


def _last_pose(truth: Path) -> tuple[float, float, float]:
    last = [r for r in truth_records(truth) if r.get("type") in ("adc", "frame")][-1]
    return float(last["x"]), float(last["y"]), float(last["theta_deg"])


def test_emulator_killed_and_restarted_mid_mission(prep: Prepared, tmp_path: Path) -> None:
    port, cam_port = free_port(), free_port()
    lines: list[str] = []
    result: dict[str, Any] = {}
    truth1, truth2 = tmp_path / "truth1.jsonl", tmp_path / "truth2.jsonl"
    err = open(tmp_path / "firmware-sim.err", "w")  # noqa: SIM115
    emu = EmulatorProcess("zenoh", emulator_args(prep, truth1, extra=[
        "--camera-port", str(cam_port)]), port=port).start(stderr=err)
    emu2: EmulatorProcess | None = None

    def ground() -> None:
        result.update(mission(prep, emu, tmp_path / "mission.mcap", lines=lines))

    th = threading.Thread(target=ground, daemon=True)
    th.start()
    try:
        deadline = time.monotonic() + 120
        while not any("driving" in ln for ln in lines):
            assert th.is_alive() and time.monotonic() < deadline, lines
            time.sleep(0.05)
        emu.kill()                       # a crash: no goodbye, no end record
        x, y, thd = _last_pose(truth1)
        emu2 = EmulatorProcess("zenoh", emulator_args(prep, truth2, start=(x, y, thd), extra=[
            "--camera-port", str(cam_port), "--seed", "1"]), port=port).start(stderr=err)
        th.join(timeout=300)
        assert not th.is_alive()
    finally:
        if emu2 is not None:
            emu2.stop()
        emu.stop()
        err.close()
    assert any("peer_restarted" in ln or "link up" in ln for ln in lines[1:])
    assert result["phase"] == "done", "\n".join(lines[-15:])
    assert error_cm(result) <= 6.0
    assert end_record(truth2)["collisions"] == 0
    assert result["link"]["restarts"] >= 1


def test_ground_station_sigkill_leaves_a_readable_log(prep: Prepared, tmp_path: Path) -> None:
    truth = tmp_path / "truth.jsonl"
    log = tmp_path / "gs.mcap"
    with open(tmp_path / "firmware-sim.err", "w") as err:
        emu = EmulatorProcess("zenoh", emulator_args(prep, truth, speedup=1.0)).start(
            stderr=err)
        gs = None
        try:
            gs = subprocess.Popen(
                [os.path.join(os.path.dirname(sys.executable), "groundstation"), "run", "--link",
                 emu.ground_link, "--camera", emu.camera_url, "--arena", str(ARENA),
                 "--calibration", str(prep.cal), "--floor", str(prep.floor), "--log",
                 str(log), "--start", ",".join(str(v) for v in START)],
                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                env={**os.environ, "PYTHONUNBUFFERED": "1"})
            assert gs.stdout is not None
            seen: list[str] = []
            started = threading.Event()

            def reader() -> None:
                assert gs.stdout is not None
                for line in gs.stdout:
                    seen.append(line)
                    if "stop 1 at" in line:     # the first measurement is done
                        started.set()

            rt = threading.Thread(target=reader, daemon=True)
            rt.start()
            # synchronize on the mission's own progress
            assert started.wait(120), "".join(seen[-10:])
            assert gs.poll() is None, "".join(seen[-10:])
            t_kill = time.time_ns()
            gs.send_signal(signal.SIGKILL)
            gs.wait(timeout=30)
            rt.join(timeout=10)
            gs.stdout.close()
        finally:
            if gs is not None and gs.poll() is None:
                gs.kill()
            emu.stop()
    contents = read_log(log)
    assert not contents.complete        # cut off: no summary section
    stamps = [r.log_time_ns for r in contents.records]
    assert stamps, "nothing readable in the killed ground station's log"
    assert any(r.topic == "/link/rx" for r in contents.records)
    assert t_kill - max(stamps) <= 1_000_000_000, (t_kill - max(stamps)) / 1e9


def test_station_files_bayes_confirm_reaches_the_strategy(prep: Prepared, tmp_path: Path
                                                          ) -> None:
    """``[discovery] bayes_confirm`` goes from station.toml through ``build_brain`` into the
    Bayesian strategy's ``confirm_cm`` (the same brain the planning child builds); without
    the field the rule stays off."""
    from groundstation.mission.brain import BrainSpec
    from groundstation.mission.station import build_brain
    from groundstation.mission.stationfile import load_station

    station = tmp_path / "station.toml"
    start = (START[0], START[1], math.radians(START[2]))
    got = []
    for text in ("[discovery]\nalgorithm = 'bayes'\nbayes_confirm = 6.0\n",
                 "[discovery]\nalgorithm = 'bayes'\n"):
        station.write_text(text)
        settings = load_station(station).settings
        brain = build_brain(BrainSpec(str(ARENA), str(prep.floor), str(prep.cal), start,
                                      settings))
        assert brain.strategy.name == "bayes"
        got.append(brain.strategy.settings.confirm_cm)    # type: ignore[attr-defined]
    assert got == [6.0, 0.0]
